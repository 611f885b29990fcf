"""Dielectric Fresnel terms: exact reflectance, transmittance, moments and the diffuse reflectance.

Convention: ``eta`` is the relative index n_t / n_i seen by the light. For light arriving from the
outside (index 1) onto a medium of index ``eta`` that is just the medium's index; for light inside
the medium heading out, pass ``1 / eta`` (total internal reflection then appears where
``eta < 1``). ``cos_theta_i`` is the cosine between the incident direction (pointing away from the
surface, towards where the light comes from) and the surface normal on the incident side, in
``[0, 1]``.

The *diffuse* quantities (``fresnel_moment``, ``fresnel_diffuse_reflectance``,
``boundary_factor_A``) follow the dipole literature: ``eta = n_medium / n_outside`` and
"internal" means light inside the medium hitting the boundary.

References:
    Born and Wolf, Principles of Optics, sec. 1.5 (Fresnel equations).
    Jensen, Marschner, Levoy, Hanrahan 2001, "A Practical Model for Subsurface Light Transport",
    eq. 5 (the F_dr polynomial) and the boundary factor A.
    d'Eon and Irving 2011, "A quantized-diffusion model for rendering translucent materials"
    (polynomial fits of the Fresnel moments, as in pbrt-v3/v4 ``FresnelMoment1/2``).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

from torchsss._checks import (
    broadcast,
    check_choice,
    check_positive,
    check_range,
    common_float,
)

__all__ = [
    "fresnel_reflectance_unchecked",
    "fresnel_reflectance",
    "fresnel_transmittance",
    "fresnel_moment",
    "fresnel_diffuse_reflectance",
    "boundary_factor_A",
    "FresnelTransmittance",
    "BoundaryFactorA",
]

_METHODS = ("polynomial", "exact")
# where the F_dr polynomial is a fit (Jensen 2001 fitted eta > 1; it exceeds 1 from eta ~ 3.9 and
# goes negative below ~0.85, giving A <= 0); use method="exact" outside it
_POLY_RANGE = (1.0, 3.0)


def fresnel_reflectance_unchecked(cos_i: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Exact unpolarized Fresnel reflectance without argument checks (for callers that have
    validated or broadcast their inputs, e.g. inside a traced BSSRDF); no NaN for any input."""
    # Snell: sin^2(theta_t) = (1 - cos^2(theta_i)) / eta^2
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    arg = 1.0 - sin2_t
    # a transmitted wave exists; at grazing incidence with eta > 1 the formulas give F_r = 1 with
    # the right one-sided derivative, so cos_i = 0 stays on this branch
    ok = arg > 0
    # double-where keeps sqrt and the divisions away from 0 in the branch that is not taken
    cos_t = torch.sqrt(torch.where(ok, arg, torch.ones_like(arg)))
    ci = torch.where(ok, cos_i, torch.ones_like(cos_i))
    # amplitudes r_par = (eta c_i - c_t)/(eta c_i + c_t), r_perp = (c_i - eta c_t)/(c_i + eta c_t)
    r_par = (eta * ci - cos_t) / (eta * ci + cos_t)
    r_perp = (ci - eta * cos_t) / (ci + eta * cos_t)
    f = 0.5 * (r_par * r_par + r_perp * r_perp)
    # total internal reflection (arg <= 0) and grazing incidence (cos_i = 0) reflect everything
    return torch.where(ok, f, torch.ones_like(f))


def _prepare(fn: str, cos_theta_i, eta) -> tuple[torch.Tensor, torch.Tensor]:
    t = common_float(fn, cos_theta_i=cos_theta_i, eta=eta)
    c, e = t["cos_theta_i"], t["eta"]
    broadcast(fn, cos_theta_i=c, eta=e)
    check_range(fn, "cos_theta_i", c, 0.0, 1.0)
    check_positive(fn, "eta", e)
    return c, e


def fresnel_reflectance(cos_theta_i, eta) -> torch.Tensor:
    """Exact unpolarized dielectric Fresnel reflectance F_r.

    Args:
        cos_theta_i: cosine of the angle of incidence, in ``[0, 1]``, any shape.
        eta: relative index n_t / n_i (``> 0``), broadcasting with ``cos_theta_i``.

    Returns:
        F_r in ``[0, 1]``, the broadcast shape; 1 under total internal reflection (``eta < 1``
        beyond the critical angle) and at grazing incidence; ((eta - 1)/(eta + 1))^2 at normal
        incidence.
    """
    c, e = _prepare("fresnel_reflectance", cos_theta_i, eta)
    return fresnel_reflectance_unchecked(c, e)


def fresnel_transmittance(cos_theta_i, eta) -> torch.Tensor:
    """Exact unpolarized dielectric Fresnel transmittance F_t = 1 - F_r (same arguments)."""
    c, e = _prepare("fresnel_transmittance", cos_theta_i, eta)
    return 1.0 - fresnel_reflectance_unchecked(c, e)


# --------------------------------------------------------------------------------------------
# Fresnel moments C_i = int_0^1 F_r(mu) mu^i dmu (internal: light inside the medium)
# --------------------------------------------------------------------------------------------

_N_QUAD = 64


@functools.lru_cache(maxsize=8)
def _gauss_legendre_01(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def _quad_nodes(like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x, w = _gauss_legendre_01(_N_QUAD)
    return (
        torch.as_tensor(x, dtype=like.dtype, device=like.device),
        torch.as_tensor(w, dtype=like.dtype, device=like.device),
    )


def _moment_dense_side(eta: torch.Tensor, i: int) -> torch.Tensor:
    """C_i for light in the denser medium, eta = n_dense / n_thin >= 1 (TIR below mu_c).

    Split at the critical cosine mu_c = sqrt(1 - 1/eta^2): below it F_r = 1 and
    int_0^mu_c mu^i dmu = mu_c^(i+1)/(i+1). Above it, substitute the cosine mu_t of the refracted
    ray in the thin medium, mu = sqrt(1 - (1 - mu_t^2)/eta^2), dmu = mu_t dmu_t / (eta^2 mu), and
    use F_r(mu; 1/eta) = F_r(mu_t; eta) (the Fresnel factor is symmetric in the two angles):
        int_mu_c^1 F_r mu^i dmu = (1/eta^2) int_0^1 F_r(mu_t; eta) mu^(i-1) mu_t dmu_t,
    a smooth integrand that Gauss-Legendre integrates to rounding.
    """
    x, w = _quad_nodes(eta)
    e = eta.unsqueeze(-1)
    mu_c2 = 1.0 - 1.0 / (eta * eta)
    pos = mu_c2 > 0
    # (double where: mu_c^(i+1) has an infinite derivative at eta = 1 for i = 0)
    tir = torch.where(pos, torch.where(pos, mu_c2, 1.0) ** ((i + 1) / 2.0), 0.0) / (i + 1)
    mu = torch.sqrt(1.0 - (1.0 - x * x) / (e * e))
    integrand = fresnel_reflectance_unchecked(x, e) * mu ** (i - 1) * x
    return tir + (integrand * w).sum(-1) / (eta * eta)


def _moment_thin_side(eta_dense: torch.Tensor, i: int) -> torch.Tensor:
    """C_i for light in the thinner medium (no TIR): int_0^1 F_r(mu; eta_dense) mu^i dmu."""
    x, w = _quad_nodes(eta_dense)
    e = eta_dense.unsqueeze(-1)
    return (fresnel_reflectance_unchecked(x, e) * x**i * w).sum(-1)


def _moment_exact(eta: torch.Tensor, i: int, internal: bool) -> torch.Tensor:
    # light inside a medium with eta > 1 sits on the dense side; from outside, on the thin side
    eta_hi = torch.where(eta >= 1, eta, 1.0 / eta)  # the dense/thin ratio, >= 1
    dense = _moment_dense_side(eta_hi, i)
    thin = _moment_thin_side(eta_hi, i)
    on_dense_side = (eta >= 1) if internal else (eta < 1)
    return torch.where(on_dense_side, dense, thin)


def _moment_polynomial(eta: torch.Tensor, i: int) -> torch.Tensor:
    """d'Eon and Irving 2011 fits of C_1, C_2 (pbrt-v3 ``FresnelMoment1/2``; eta = n_in/n_out)."""
    e = eta
    if i == 1:
        lo = 0.45966 - 1.73965 * e + 3.37668 * e**2 - 3.904945 * e**3 + 2.49277 * e**4
        lo = lo - 0.68441 * e**5
        hi = -4.61686 + 11.1136 * e - 10.4646 * e**2 + 5.11455 * e**3 - 1.27198 * e**4
        hi = hi + 0.12746 * e**5
    else:
        lo = 0.27614 - 0.87350 * e + 1.12077 * e**2 - 0.65095 * e**3 + 0.07883 * e**4
        lo = lo + 0.04860 * e**5
        hi = -547.033 + 45.3087 / e**3 - 218.725 / e**2 + 458.843 / e + 404.557 * e
        hi = hi - 189.519 * e**2 + 54.9327 * e**3 - 9.00603 * e**4 + 0.63942 * e**5
    return torch.where(e < 1, lo, hi)


def fresnel_moment(eta, i: int = 1, method: str = "exact", internal: bool = True) -> torch.Tensor:
    """Fresnel moment C_i = int_0^1 F_r(mu) mu^i dmu.

    Args:
        eta: n_medium / n_outside (``> 0``), any shape.
        i: the moment's order (``>= 0``; the polynomial fits exist for 1 and 2 only).
        method: ``"exact"`` (Gauss-Legendre quadrature, split at the critical angle,
            differentiable in ``eta``) or ``"polynomial"`` (d'Eon and Irving 2011 fits).
        internal: light inside the medium heading out (the dipole's boundary; default), or light
            from outside (``internal=False``; the polynomial is then evaluated at ``1/eta``).

    Returns:
        C_i, the shape of ``eta``. 2 C_1 is the hemispherical diffuse reflectance.
    """
    fn = "fresnel_moment"
    check_choice(fn, "method", method, _METHODS)
    if not isinstance(i, int) or i < 0:
        raise ValueError(f"{fn}(): i must be a non-negative integer; got {i!r}")
    e = common_float(fn, eta=eta)["eta"]
    check_positive(fn, "eta", e)
    if method == "polynomial":
        if i not in (1, 2):
            raise ValueError(f"{fn}(): i must be 1 or 2 with method='polynomial'; got {i}")
        return _moment_polynomial(e if internal else 1.0 / e, i)
    return _moment_exact(e, i, internal)


def fresnel_diffuse_reflectance(eta, method: str = "polynomial") -> torch.Tensor:
    """Internal diffuse Fresnel reflectance F_dr (light inside the medium, cosine-weighted).

    ``"polynomial"``: F_dr = -1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta (Jensen et al. 2001,
    eq. 5; accurate to about 5e-4 for eta in [1.1, 2], 0.0016 at eta = 1).
    ``"exact"``: F_dr = 2 C_1 = 2 int_0^1 F_r(mu) mu dmu by quadrature (0 at eta = 1).
    The polynomial is accepted for 1 <= eta <= 3 only (outside its fit it leaves [0, 1)).

    Args:
        eta: n_medium / n_outside (``> 0``), any shape.
        method: ``"polynomial"`` (default, the dipole of Jensen 2001) or ``"exact"``.

    Returns:
        F_dr, the shape of ``eta``; differentiable in ``eta`` with either method.
    """
    fn = "fresnel_diffuse_reflectance"
    check_choice(fn, "method", method, _METHODS)
    e = common_float(fn, eta=eta)["eta"]
    check_positive(fn, "eta", e)
    if method == "polynomial":
        check_range(fn + "(method='polynomial')", "eta", e, *_POLY_RANGE)
        # F_dr(eta) = -1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta   (Jensen 2001, eq. 5)
        return -1.440 / (e * e) + 0.710 / e + 0.668 + 0.0636 * e
    return 2.0 * _moment_exact(e, 1, internal=True)


def boundary_factor_A(eta, method: str = "polynomial") -> torch.Tensor:
    """Internal-reflection boundary factor A = (1 + F_dr)/(1 - F_dr) (Jensen 2001).

    Args:
        eta: n_medium / n_outside (``> 0``).
        method: how F_dr is computed, see ``fresnel_diffuse_reflectance``.
    """
    f_dr = fresnel_diffuse_reflectance(eta, method=method)
    return (1.0 + f_dr) / (1.0 - f_dr)


# --------------------------------------------------------------------------------------------
# Module twins with a learnable index of refraction
# --------------------------------------------------------------------------------------------


class _LearnableEta(nn.Module):
    """Holds eta > 0 as log(eta - 0) so it stays positive under gradient descent."""

    def __init__(self, eta=1.3, learnable: bool = True):
        super().__init__()
        e = common_float(type(self).__name__, eta=eta)["eta"]
        check_positive(type(self).__name__, "eta", e)
        log_eta = torch.log(e.clone())
        if learnable:
            self.log_eta = nn.Parameter(log_eta)
        else:
            self.register_buffer("log_eta", log_eta)

    @property
    def eta(self) -> torch.Tensor:
        return self.log_eta.exp()

    def extra_repr(self) -> str:
        vals = [round(float(v), 5) for v in self.eta.detach().flatten()[:8]]
        return f"eta={vals if len(vals) > 1 else vals[0]} (relative index)"


class FresnelTransmittance(_LearnableEta):
    """Module twin of ``fresnel_transmittance`` holding a learnable ``eta``; ``forward(cos)``."""

    def forward(self, cos_theta_i: torch.Tensor) -> torch.Tensor:
        return fresnel_transmittance(cos_theta_i, self.eta)


class BoundaryFactorA(_LearnableEta):
    """Module twin of ``boundary_factor_A`` holding a learnable ``eta``; ``forward()`` returns A."""

    def __init__(self, eta=1.3, method: str = "polynomial", learnable: bool = True):
        super().__init__(eta, learnable)
        check_choice("BoundaryFactorA", "method", method, _METHODS)
        self.method = method

    def forward(self) -> torch.Tensor:
        return boundary_factor_A(self.eta, method=self.method)

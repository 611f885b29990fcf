"""The BSSRDF of Jensen et al. 2001: diffuse term S_d and single-scattering term S^(1).

S(x_i, w_i; x_o, w_o) = S^(1) + S_d, with
    S_d = (1/pi) F_t(eta, w_i) R_d(|x_i - x_o|) F_t(eta, w_o)            [mm^-2 sr^-1]

Directions point away from the surface (towards the light for ``w_i``, towards the viewer for
``w_o``); normals point out of the medium. A direction below the surface (w . n <= 0) carries no
light and gives 0.

S^(1) of a half-space is concentrated where the refracted incident and exitant rays meet, so as a
function of two surface points it is a distribution. What a renderer needs of it is its integral
over the entry point for a uniformly lit half-space, a BRDF (Hanrahan and Krueger 1993, the form
Jensen 2001 eq. 7 reduces to for a half-space):

    f^(1)(w_i, w_o) = alpha F_t(eta, w_i) F_t(eta, w_o) p(w_i' . w_o')
                      / (eta^2 (|cos theta_i'| + |cos theta_o'|))

with alpha = sigma_s/sigma_t the single-scattering albedo, w_i', w_o' the refracted propagation
directions inside the medium, p the Henyey-Greenstein phase function (normalized over the
sphere, sr^-1) and the 1/eta^2 the change of radiance across the interface. Its hemispherical
integral at normal incidence is (alpha/2) int_{mu_c}^1 mu/(1+mu) dmu for g = 0 (the exact single
scattering of a half-space).

References:
    Jensen, Marschner, Levoy, Hanrahan 2001, eqs. 4-7 and the diffusion term.
    Hanrahan and Krueger 1993, "Reflection from layered surfaces due to subsurface scattering".
"""

from __future__ import annotations

import torch
from torch import nn

from torchsss._checks import (
    TorchSSSValueError,
    check_choice,
    check_nonneg,
    check_positive,
    check_range,
    common_float,
)
from torchsss.physics.dipole import (
    MODELS,
    SIGMA_A_FLOOR,
    BetterDipoleRd,
    DipoleRd,
    profile_function,
)
from torchsss.physics.optics import fresnel_reflectance_unchecked

__all__ = ["diffuse_bssrdf", "DiffuseBSSRDF", "henyey_greenstein", "single_scattering_brdf",
           "JensenBSSRDF"]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _check_vec3(fn: str, **vecs: torch.Tensor) -> None:
    for k, v in vecs.items():
        if v.shape[-1:] != (3,):
            raise TorchSSSValueError(f"{fn}(): {k} must have shape (..., 3); got {tuple(v.shape)}")


def henyey_greenstein(cos_theta: torch.Tensor, g) -> torch.Tensor:
    """Henyey-Greenstein phase function p(cos theta) = (1 - g^2)/(4 pi (1 + g^2 - 2 g cos)^1.5).

    Args:
        cos_theta: cosine of the scattering angle (between propagation directions), in [-1, 1].
        g: anisotropy in (-1, 1).
    Returns:
        p [sr^-1], normalized so that its integral over the sphere is 1.
    """
    g = torch.as_tensor(g, dtype=cos_theta.dtype, device=cos_theta.device)
    check_range("henyey_greenstein", "g", g, -0.999999, 0.999999)
    return (1.0 - g * g) / (4.0 * torch.pi * (1.0 + g * g - 2.0 * g * cos_theta) ** 1.5)


def _refract_cos(cos_outside: torch.Tensor, eta) -> tuple[torch.Tensor, torch.Tensor]:
    """|cos theta'| inside a medium of relative index eta, and where a refracted ray exists.

    Snell: cos theta' = sqrt(1 - (1 - cos^2)/eta^2). Where the argument is <= 0 (grazing light at
    eta = 1, or beyond the critical angle for eta < 1) nothing is transmitted; the double where
    keeps the square root's gradient finite there.
    """
    arg = 1.0 - (1.0 - cos_outside**2) / (eta * eta)
    ok = arg > 0
    return torch.sqrt(torch.where(ok, arg, torch.ones_like(arg))), ok


def _refracted_direction(w: torch.Tensor, n: torch.Tensor, eta, cos_t: torch.Tensor):
    """Propagation direction inside the medium of light arriving along -w (w points outwards)."""
    c = _dot(w, n).unsqueeze(-1)
    eta_t = torch.as_tensor(eta, dtype=w.dtype, device=w.device)
    # tangential part scales by 1/eta; the normal part points into the medium (-n)
    return -w / eta_t + (c / eta_t - cos_t.unsqueeze(-1)) * n


def single_scattering_brdf(w_i, w_o, n, sigma_a, sigma_s, g, eta) -> torch.Tensor:
    """Single-scattering BRDF f^(1)(w_i, w_o) of a homogeneous half-space [sr^-1].

    Args:
        w_i, w_o: unit directions towards the light and the viewer, ``(..., 3)``.
        n: outward unit normal, ``(..., 3)``.
        sigma_a, sigma_s: absorption and (unreduced) scattering coefficients [mm^-1], ``(C,)``
            or broadcasting with the leading shape plus a channel axis.
        g: Henyey-Greenstein anisotropy.
        eta: relative index of the medium.
    Returns:
        ``(..., C)``; 0 where either direction is below the surface.
    """
    fn = "single_scattering_brdf"
    w_i, w_o, n = (torch.as_tensor(x) for x in (w_i, w_o, n))
    _check_vec3(fn, w_i=w_i, w_o=w_o, n=n)
    sigma_a = torch.as_tensor(sigma_a, dtype=w_i.dtype, device=w_i.device)
    sigma_s = torch.as_tensor(sigma_s, dtype=w_i.dtype, device=w_i.device)
    check_nonneg(fn, "sigma_a", sigma_a)
    check_nonneg(fn, "sigma_s", sigma_s)
    check_positive(fn, "sigma_a + sigma_s", sigma_a + sigma_s)
    eta = torch.as_tensor(eta, dtype=w_i.dtype, device=w_i.device)
    check_positive(fn, "eta", eta)
    cos_i = _dot(w_i, n).clamp(0.0, 1.0)
    cos_o = _dot(w_o, n).clamp(0.0, 1.0)
    mu_i, ok_i = _refract_cos(cos_i, eta)
    mu_o, ok_o = _refract_cos(cos_o, eta)
    # refracted propagation directions; the scattering angle is between in- and out-going
    # propagation: incoming travels along t_i, outgoing along -t_o (towards the surface)
    t_i = _refracted_direction(w_i, n, eta, mu_i)
    t_o = _refracted_direction(w_o, n, eta, mu_o)
    cos_phase = (-_dot(t_i, t_o)).clamp(-1.0, 1.0)
    fr = fresnel_reflectance_unchecked
    ft = (1.0 - fr(cos_i, eta)) * (1.0 - fr(cos_o, eta))
    p = henyey_greenstein(cos_phase, g)
    # f = alpha F_t F_t p / (eta^2 (mu_i' + mu_o'))
    geom = (ft * p / (eta * eta * (mu_i + mu_o))).unsqueeze(-1)
    alpha = sigma_s / (sigma_a + sigma_s)
    visible = (ok_i & ok_o & (cos_i > 0) & (cos_o > 0)).unsqueeze(-1)
    return torch.where(visible, alpha * geom, torch.zeros_like(alpha * geom))


def diffuse_bssrdf(x_i, n_i, w_i, x_o, n_o, w_o, sigma_a, sigma_s_prime, eta,
                   model: str = "dipole") -> torch.Tensor:
    """S_d = (1/pi) F_t(eta, w_i) R_d(|x_i - x_o|) F_t(eta, w_o) [mm^-2 sr^-1].

    Args:
        x_i, x_o: entry and exit points ``(..., 3)`` [mm].
        n_i, n_o: outward unit normals ``(..., 3)``; w_i, w_o: unit directions ``(..., 3)``
            towards the light and the viewer.
        sigma_a, sigma_s_prime: ``(C,)`` [mm^-1]; eta: relative index.
        model: ``"dipole"`` or ``"better-dipole"``.
    Returns:
        ``(..., C)``; 0 where a direction is below its surface.
    """
    fn = "diffuse_bssrdf"
    check_choice(fn, "model", model, MODELS)
    return _diffuse(fn, x_i, n_i, w_i, x_o, n_o, w_o,
                    lambda r, e: profile_function(model)(r.unsqueeze(-1), sigma_a, sigma_s_prime,
                                                         e),
                    torch.as_tensor(eta, dtype=torch.as_tensor(x_i).dtype))


def _diffuse(fn, x_i, n_i, w_i, x_o, n_o, w_o, profile, eta) -> torch.Tensor:
    _check_vec3(fn, x_i=x_i, n_i=n_i, w_i=w_i, x_o=x_o, n_o=n_o, w_o=w_o)
    r = torch.linalg.vector_norm(x_i - x_o, dim=-1)
    cos_i = _dot(w_i, n_i).clamp(0.0, 1.0).unsqueeze(-1)
    cos_o = _dot(w_o, n_o).clamp(0.0, 1.0).unsqueeze(-1)
    # F_t at entry and exit; nothing crosses a surface from below it
    ft_i = (1.0 - fresnel_reflectance_unchecked(cos_i, eta)) * (cos_i > 0)
    ft_o = (1.0 - fresnel_reflectance_unchecked(cos_o, eta)) * (cos_o > 0)
    return ft_i * profile(r, eta) * ft_o / torch.pi


class DiffuseBSSRDF(nn.Module):
    """Module twin of ``diffuse_bssrdf`` holding a learnable profile.

    Args:
        profile: a ``DipoleRd`` or ``BetterDipoleRd`` (holding per-channel sigma_a, sigma_s',
            eta; learnable), or any module mapping distances ``(...)`` [mm] to ``(..., C)``
            [mm^-2] with an ``eta`` attribute.

    ``forward(x_i, n_i, w_i, x_o, n_o, w_o)``: points ``(..., 3)`` [mm], outward unit normals and
    unit directions ``(..., 3)``; returns ``(..., C)`` [mm^-2 sr^-1]. Directions below their
    surface give 0.
    """

    def __init__(self, profile: nn.Module):
        super().__init__()
        self.profile = profile

    @classmethod
    def from_parameters(cls, sigma_a, sigma_s_prime, eta=1.3, model: str = "dipole"):
        """Build on a fresh ``DipoleRd`` (``model="dipole"``) or ``BetterDipoleRd``."""
        check_choice("DiffuseBSSRDF.from_parameters", "model", model, MODELS)
        prof = DipoleRd if model == "dipole" else BetterDipoleRd
        return cls(prof(sigma_a, sigma_s_prime, eta))

    def forward(self, x_i, n_i, w_i, x_o, n_o, w_o) -> torch.Tensor:
        return _diffuse("DiffuseBSSRDF", x_i, n_i, w_i, x_o, n_o, w_o,
                        lambda r, e: self.profile(r), self.profile.eta)


class JensenBSSRDF(nn.Module):
    """S = S^(1) + S_d of Jensen 2001 for a homogeneous half-space, on one set of parameters.

    Holds learnable ``sigma_a`` and ``sigma_s`` (unreduced, ``(C,)`` mm^-1, log-parametrized),
    a fixed Henyey-Greenstein ``g`` and a learnable ``eta``. The diffusion term uses
    sigma_s' = sigma_s (1 - g), the single-scattering term sigma_s and g, so both always describe
    the same medium. ``forward`` / ``diffuse(...)`` give S_d; ``single_scattering(w_i, w_o, n)``
    gives the BRDF ``single_scattering_brdf`` (S^(1) integrated over the entry point). The dtype
    follows ``sigma_a``.
    """

    def __init__(self, sigma_a, sigma_s, g=0.0, eta=1.3, model: str = "dipole"):
        super().__init__()
        fn = "JensenBSSRDF"
        check_choice(fn, "model", model, MODELS)
        t = common_float(fn, sigma_a=sigma_a, sigma_s=sigma_s, eta=eta)
        check_nonneg(fn, "sigma_a", t["sigma_a"])
        check_positive(fn, "sigma_s", t["sigma_s"])
        check_positive(fn, "eta", t["eta"])
        check_range(fn, "g", torch.as_tensor(float(g)), -0.999, 0.999)
        self.g = float(g)
        self.model = model
        self.log_sigma_a = nn.Parameter(torch.log(t["sigma_a"].clamp_min(SIGMA_A_FLOOR)))
        self.log_sigma_s = nn.Parameter(torch.log(t["sigma_s"]))
        self.log_eta = nn.Parameter(torch.log(t["eta"]))

    @property
    def sigma_a(self) -> torch.Tensor:
        return self.log_sigma_a.exp()

    @property
    def sigma_s(self) -> torch.Tensor:
        return self.log_sigma_s.exp()

    @property
    def sigma_s_prime(self) -> torch.Tensor:
        return self.sigma_s * (1.0 - self.g)

    @property
    def eta(self) -> torch.Tensor:
        return self.log_eta.exp()

    def diffuse(self, x_i, n_i, w_i, x_o, n_o, w_o) -> torch.Tensor:
        return diffuse_bssrdf(x_i, n_i, w_i, x_o, n_o, w_o, self.sigma_a, self.sigma_s_prime,
                              self.eta, self.model)

    def single_scattering(self, w_i, w_o, n) -> torch.Tensor:
        return single_scattering_brdf(w_i, w_o, n, self.sigma_a, self.sigma_s, self.g, self.eta)

    def forward(self, x_i, n_i, w_i, x_o, n_o, w_o) -> torch.Tensor:
        """S_d only (S^(1) is a distribution in x_i; add ``single_scattering`` as a BRDF)."""
        return self.diffuse(x_i, n_i, w_i, x_o, n_o, w_o)

    def extra_repr(self) -> str:
        def fmt(x):
            return "[" + ", ".join(f"{v:.4g}" for v in x.detach().flatten().tolist()) + "]"

        return (f"sigma_a={fmt(self.sigma_a)} mm^-1, sigma_s={fmt(self.sigma_s)} mm^-1, "
                f"g={self.g}, eta={fmt(self.eta)}, model={self.model!r}")

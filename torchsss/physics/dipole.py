"""Diffusion profiles R_d(r) of a homogeneous half-space, their totals and inverses.

Units: r in mm, sigma_a and sigma_s_prime in mm^-1, R_d(r) in mm^-2 per unit flux entering the
medium (normal incidence). Every function is elementwise and broadcasts over any leading shape,
so one call evaluates per-channel and per-texel parameters.

References:
    Jensen, Marschner, Levoy, Hanrahan 2001, "A Practical Model for Subsurface Light Transport"
    (the classical dipole, in the corrected form of Donner and Jensen 2005).
    Jensen and Buhler 2002, "A Rapid Hierarchical Rendering Technique for Translucent Materials",
    eq. 15 (the closed-form total diffuse reflectance).
    d'Eon 2012, "A Better Dipole" (Grosjean's diffusion coefficient, moment boundary condition).
    pbrt-v2 ``SubsurfaceFromDiffuse`` (albedo and diffuse mean free path to coefficients).
"""

from __future__ import annotations

import torch
from torch import nn

from torchsss._checks import (
    TorchSSSValueError,
    broadcast,
    check_choice,
    check_nonneg,
    check_positive,
    check_range,
    common_float,
)
from torchsss.physics.optics import boundary_factor_A, fresnel_moment

__all__ = [
    "dipole_rd",
    "better_dipole_rd",
    "dipole_rd_annulus",
    "total_diffuse_reflectance",
    "alpha_prime_from_reflectance",
    "coefficients_from_albedo",
    "DipoleRd",
    "BetterDipoleRd",
    "MODELS",
]

MODELS = ("dipole", "better-dipole")
# Modules store log(sigma_a); sigma_a = 0 (Spectralon) starts at this floor [mm^-1] instead, so that
# gradient descent can still move it (from log(tiny) = -87 no optimizer step would). 1e-6 mm^-1 is a
# diffuse mean free path of metres for any sigma_s': no absorption on an object's scale.
SIGMA_A_FLOOR = 1e-6
_FRESNEL_METHODS = ("polynomial", "exact")


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt(x + tiny): finite value and gradient at x = 0 (sigma_a = 0, Spectralon).

    The offset is the dtype's smallest normal number, so sigma_tr changes by about 1e-19 (float32)
    or 1e-154 (float64): far below rounding of any physical value.
    """
    return torch.sqrt(x + torch.finfo(x.dtype).tiny)


_SMALL = 1e-2  # below this sigma_tr * d the exponentials are evaluated by their series


def _one_plus_x_exp(x: torch.Tensor) -> torch.Tensor:
    """(1 + x) e^{-x}, with its series 1 - x^2/2 + x^3/3 - x^4/8 + x^5/30 - x^6/144 for x < 0.01.

    The direct form's derivative -x e^{-x} is computed by autograd as e^{-x} - (1 + x) e^{-x},
    which cancels to exactly 0 when x ~ 1e-154 (sigma_a = 0); the series keeps it exact, so
    gradients with respect to sigma_a stay right at sigma_a = 0.
    """
    if not (torch.is_grad_enabled() and x.requires_grad):
        # values alone: the direct form is accurate for every x >= 0
        return (1.0 + x) * torch.exp(-x)
    small = x < _SMALL
    xs = torch.where(small, x, torch.zeros_like(x))
    xe = torch.where(small, torch.ones_like(x), x)
    series = 1.0 + xs * xs * (-0.5 + xs * (1.0 / 3.0 + xs * (-0.125 + xs * (1.0 / 30.0
                                                                           - xs / 144.0))))
    return torch.where(small, series, (1.0 + xe) * torch.exp(-xe))


def _exp_over_d_diff(s: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """e^{-s a}/a - e^{-s b}/b for 0 < a <= b (b may be inf), accurate in value and gradient.

    For s b < 0.01 the series (1/a - 1/b) + sum_{n>=2} (-s)^n (a^(n-1) - b^(n-1))/n! is used:
    its linear term cancels exactly, which autograd cannot see in the direct form.
    """
    if not (torch.is_grad_enabled() and s.requires_grad):
        return torch.exp(-s * a) / a - torch.exp(-s * b) / b
    finite = torch.isfinite(b)
    bf = torch.where(finite, b, a + 1.0)
    small = finite & (s * bf < _SMALL)
    s_se = torch.where(small, s, torch.zeros_like(s))
    s_ex = torch.where(small, torch.ones_like(s), s)
    series = 1.0 / a - 1.0 / bf
    fact = 1.0
    for n in range(2, 8):
        fact *= n
        series = series + (-s_se) ** n * (a ** (n - 1) - bf ** (n - 1)) / fact
    far = torch.where(finite, torch.exp(-s_ex * bf) / bf, torch.zeros_like(bf))
    return torch.where(small, series, torch.exp(-s_ex * a) / a - far)


def _params(fn: str, r, sigma_a, sigma_s_prime, eta):
    t = common_float(fn, r=r, sigma_a=sigma_a, sigma_s_prime=sigma_s_prime, eta=eta)
    broadcast(fn, **t)
    check_nonneg(fn, "r", t["r"])
    check_nonneg(fn, "sigma_a", t["sigma_a"])
    check_nonneg(fn, "sigma_s_prime", t["sigma_s_prime"])
    check_positive(fn, "sigma_a + sigma_s_prime", t["sigma_a"] + t["sigma_s_prime"])
    check_positive(fn, "eta", t["eta"])
    return t["r"], t["sigma_a"], t["sigma_s_prime"], t["eta"]


class _Geometry:
    """The sources of a dipole: sigma_tr, z_r, z_v and, for the better dipole, D and C_phi, C_E."""

    def __init__(self, sigma_a, sigma_s_prime, eta, model: str, fresnel: str):
        # sigma_t' = sigma_a + sigma_s' (reduced extinction); alpha' = sigma_s'/sigma_t'
        sigma_t_prime = sigma_a + sigma_s_prime
        self.alpha_prime = sigma_s_prime / sigma_t_prime
        # real source one reduced mean free path deep: z_r = 1 / sigma_t'
        self.z_r = 1.0 / sigma_t_prime
        if model == "dipole":
            # classical D = 1/(3 sigma_t'); sigma_tr = sqrt(3 sigma_a sigma_t')
            self.D = 1.0 / (3.0 * sigma_t_prime)
            self.sigma_tr = _safe_sqrt(3.0 * sigma_a * sigma_t_prime)
            # A = (1 + F_dr)/(1 - F_dr)
            A = boundary_factor_A(eta, method=fresnel)
        else:
            # Grosjean: D = (2 sigma_a + sigma_s')/(3 sigma_t'^2); sigma_tr = sqrt(sigma_a / D)
            self.D = (2.0 * sigma_a + sigma_s_prime) / (3.0 * sigma_t_prime**2)
            self.sigma_tr = _safe_sqrt(sigma_a / self.D)
            # A = (1 + 3 C_2)/(1 - 2 C_1), C_phi = (1 - 2 C_1)/4, C_E = (1 - 3 C_2)/2
            c1 = fresnel_moment(eta, 1, method=fresnel)
            c2 = fresnel_moment(eta, 2, method=fresnel)
            A = (1.0 + 3.0 * c2) / (1.0 - 2.0 * c1)
            self.C_phi = (1.0 - 2.0 * c1) / 4.0
            self.C_E = (1.0 - 3.0 * c2) / 2.0
        # virtual source mirrored about the extrapolated boundary z_b = 2 A D: z_v = z_r + 4 A D
        self.z_v = self.z_r + 4.0 * A * self.D


def _check_model(fn: str, model: str, fresnel: str) -> None:
    check_choice(fn, "model", model, MODELS)
    check_choice(fn, "fresnel", fresnel, _FRESNEL_METHODS)


def _rd(r, geo: _Geometry, model: str) -> torch.Tensor:
    s = geo.sigma_tr
    # distances to the real and virtual sources: d = sqrt(r^2 + z^2)
    d_r = torch.sqrt(r * r + geo.z_r**2)
    d_v = torch.sqrt(r * r + geo.z_v**2)
    # flux term z (1 + sigma_tr d) e^{-sigma_tr d} / d^3 of each source
    flux = (geo.z_r * _one_plus_x_exp(s * d_r) / d_r**3
            + geo.z_v * _one_plus_x_exp(s * d_v) / d_v**3)
    if model == "dipole":
        # R_d(r) = alpha'/(4 pi) [ ... ]   (Jensen 2001, corrected)
        return geo.alpha_prime / (4.0 * torch.pi) * flux
    # R(r) = alpha'^2/(4 pi) [ (C_phi/D)(e_r/d_r - e_v/d_v) + C_E flux ]   (d'Eon 2012)
    fluence = _exp_over_d_diff(s, d_r, d_v)
    return geo.alpha_prime**2 / (4.0 * torch.pi) * (geo.C_phi / geo.D * fluence + geo.C_E * flux)


def dipole_rd(r, sigma_a, sigma_s_prime, eta, fresnel: str = "polynomial") -> torch.Tensor:
    """Classical dipole diffuse reflectance R_d(r) (Jensen et al. 2001, corrected form).

    R_d(r) = alpha'/(4 pi) [ z_r (1 + sigma_tr d_r) e^{-sigma_tr d_r} / d_r^3
                             + z_v (1 + sigma_tr d_v) e^{-sigma_tr d_v} / d_v^3 ]

    Args:
        r: distance between entry and exit points [mm], ``>= 0``, any shape.
        sigma_a: absorption coefficient [mm^-1], ``>= 0``, broadcasting with ``r``.
        sigma_s_prime: reduced scattering coefficient [mm^-1], ``>= 0``.
        eta: relative index n_medium / n_outside, ``> 0``.
        fresnel: how F_dr in A is computed: ``"polynomial"`` (the paper) or ``"exact"``.

    Returns:
        R_d(r) [mm^-2 per unit flux entering], the broadcast shape; finite for r = 0,
        sigma_a = 0 and large r (where it underflows to 0).
    """
    fn = "dipole_rd"
    _check_model(fn, "dipole", fresnel)
    r, sa, sp, eta = _params(fn, r, sigma_a, sigma_s_prime, eta)
    return _rd(r, _Geometry(sa, sp, eta, "dipole", fresnel), "dipole")


def better_dipole_rd(r, sigma_a, sigma_s_prime, eta, fresnel: str = "polynomial") -> torch.Tensor:
    """The better dipole of d'Eon 2012 (same arguments and units as ``dipole_rd``).

    R(r) = alpha'^2/(4 pi) [ (C_phi/D)(e^{-sigma_tr d_r}/d_r - e^{-sigma_tr d_v}/d_v)
                             + C_E (z_r (1 + sigma_tr d_r) e^{-sigma_tr d_r}/d_r^3 + z_v (...)) ]
    with Grosjean's D = (2 sigma_a + sigma_s')/(3 sigma_t'^2), sigma_tr = sqrt(sigma_a/D),
    A = (1 + 3 C_2)/(1 - 2 C_1), z_v = z_r + 4 A D, C_phi = (1 - 2 C_1)/4, C_E = (1 - 3 C_2)/2, and
    C_1, C_2 the internal Fresnel moments (``fresnel="polynomial"``: d'Eon and Irving's fits, as
    pbrt and appleseed use; ``"exact"``: quadrature).
    """
    fn = "better_dipole_rd"
    _check_model(fn, "better-dipole", fresnel)
    r, sa, sp, eta = _params(fn, r, sigma_a, sigma_s_prime, eta)
    return _rd(r, _Geometry(sa, sp, eta, "better-dipole", fresnel), "better-dipole")


def _fluence_annulus(s, r_lo, r_hi, z_r, z_v):
    """int_{r_lo}^{r_hi} 2 pi r (e^{-s d_r}/d_r - e^{-s d_v}/d_v) dr for the better dipole.

    The antiderivative is 2 pi G(r), G = (e^{-s d_v} - e^{-s d_r})/s. For s d << 1 (in
    particular sigma_a = 0, where s = sigma_tr -> 0) G is expanded in powers of s:
    G = sum_n (-1)^n s^(n-1) (d_v^n - d_r^n)/n!. The n = 2 term, s (z_v^2 - z_r^2)/2, does not
    depend on r and cancels exactly between the two limits; dropping it analytically keeps the
    gradient with respect to sigma_a finite and accurate at sigma_a = 0.
    """
    def d(r, z):
        return torch.sqrt(r * r + z * z)

    finite = torch.isfinite(r_hi)
    r_hi_f = torch.where(finite, r_hi, r_lo + 1.0)
    small = finite & (s * d(r_hi_f, z_v) < 0.05)
    # exact branch, evaluated at a harmless s where the series is used (double where)
    s_ex = torch.where(small, torch.ones_like(s), s)

    def G(r):
        dr, dv = d(r, z_r), d(r, z_v)
        delta = (z_v * z_v - z_r * z_r) / (dv + dr)  # d_v - d_r, free of cancellation
        return torch.exp(-s_ex * dr) * torch.expm1(-s_ex * delta) / s_ex

    exact = torch.where(finite, G(r_hi_f) - G(r_lo), -G(r_lo))
    # series branch (finite r_hi only)
    s_se = torch.where(small, s, torch.zeros_like(s))
    series = torch.zeros_like(exact)
    fact = 1.0
    for n in range(1, 11):
        fact *= n
        if n == 2:
            continue
        dn = (d(r_hi_f, z_v) ** n - d(r_hi_f, z_r) ** n) - (d(r_lo, z_v) ** n - d(r_lo, z_r) ** n)
        series = series + (-1) ** n * s_se ** (n - 1) / fact * dn
    return 2.0 * torch.pi * torch.where(small, series, exact)


def dipole_rd_annulus(
    r_lo, r_hi, sigma_a, sigma_s_prime, eta, model: str = "dipole", fresnel: str = "polynomial"
) -> torch.Tensor:
    """Exact average of R_d(r) over the annulus r_lo <= r < r_hi [mm^-2].

    Uses the antiderivatives int 2 pi r z (1 + s d) e^{-s d}/d^3 dr = -2 pi z e^{-s d}/d and
    int 2 pi r e^{-s d}/d dr = -2 pi e^{-s d}/s, divided by the annulus area pi (r_hi^2 - r_lo^2).
    This is what a binned profile (Monte Carlo tallies, a measured profile) must be compared with:
    R_d is steep near r = 0, so its value at the bin centre is not the bin's average.

    Args:
        r_lo, r_hi: inner and outer radii [mm], ``0 <= r_lo < r_hi`` (``r_hi`` may be ``inf``).
        sigma_a, sigma_s_prime, eta: as in ``dipole_rd``.
        model: ``"dipole"`` or ``"better-dipole"``.
    """
    fn = "dipole_rd_annulus"
    _check_model(fn, model, fresnel)
    t = common_float(
        fn, r_lo=r_lo, r_hi=r_hi, sigma_a=sigma_a, sigma_s_prime=sigma_s_prime, eta=eta
    )
    broadcast(fn, **t)
    r_lo, r_hi = t["r_lo"], t["r_hi"]
    check_nonneg(fn, "r_lo", r_lo)
    if not bool(torch.all(r_hi > r_lo)):
        bad = r_hi <= r_lo
        lo_bad, hi_bad = r_lo.expand_as(bad)[bad].tolist(), r_hi.expand_as(bad)[bad].tolist()
        pairs = list(zip(lo_bad[:3], hi_bad[:3], strict=True))
        raise TorchSSSValueError(f"{fn}(): r_hi must be > r_lo; got (r_lo, r_hi) = {pairs}")
    _, sa, sp, eta = _params(fn, r_lo, t["sigma_a"], t["sigma_s_prime"], t["eta"])
    geo = _Geometry(sa, sp, eta, model, fresnel)
    s = geo.sigma_tr

    def d(r, z):
        return torch.sqrt(r * r + z * z)

    def flux_part(z):  # int_lo^hi 2 pi r z (1 + s d) e^{-s d} / d^3 dr
        return 2.0 * torch.pi * z * _exp_over_d_diff(s, d(r_lo, z), d(r_hi, z))

    flux = flux_part(geo.z_r) + flux_part(geo.z_v)
    if model == "dipole":
        integral = geo.alpha_prime / (4.0 * torch.pi) * flux
    else:
        fluence = _fluence_annulus(s, r_lo, r_hi, geo.z_r, geo.z_v)
        integral = geo.alpha_prime**2 / (4.0 * torch.pi) * (
            geo.C_phi / geo.D * fluence + geo.C_E * flux
        )
    area = torch.pi * (r_hi * r_hi - r_lo * r_lo)
    return integral / area


# --------------------------------------------------------------------------------------------
# Totals and their inverse
# --------------------------------------------------------------------------------------------


def _total_dipole(alpha_prime: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    # R_d = (alpha'/2)(1 + e^{-(4/3) A sqrt(3(1 - alpha'))}) e^{-sqrt(3(1 - alpha'))}
    s = _safe_sqrt(3.0 * (1.0 - alpha_prime))
    return 0.5 * alpha_prime * (1.0 + torch.exp(-4.0 / 3.0 * A * s)) * torch.exp(-s)


def _total_dipole_dalpha(alpha_prime: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """dR_d/dalpha' of the classical closed form; +inf at alpha' = 1 (returned as inf)."""
    s = torch.sqrt(3.0 * (1.0 - alpha_prime))
    k = 4.0 / 3.0 * A
    g = (1.0 + torch.exp(-k * s)) * torch.exp(-s)
    dg_ds = -torch.exp(-s) - (1.0 + k) * torch.exp(-(1.0 + k) * s)
    # ds/dalpha' = -3/(2 s)
    safe_s = torch.where(s > 0, s, torch.ones_like(s))
    chain = 0.5 * alpha_prime * dg_ds * (-1.5 / safe_s)
    return torch.where(s > 0, 0.5 * g + chain, torch.full_like(s, float("inf")))


def _total_better(alpha_prime: torch.Tensor, eta, fresnel: str) -> torch.Tensor:
    # Hery 2012 closed form of the better dipole with sigma_t' = 1:
    # mu_tr D = sqrt((1 - a)(2 - a)/3), sigma_tr z_r = sqrt(3(1 - a)/(2 - a))
    a = alpha_prime
    c1 = fresnel_moment(eta, 1, method=fresnel)
    c2 = fresnel_moment(eta, 2, method=fresnel)
    A = (1.0 + 3.0 * c2) / (1.0 - 2.0 * c1)
    C_phi = (1.0 - 2.0 * c1) / 4.0
    C_E = (1.0 - 3.0 * c2) / 2.0
    muD = _safe_sqrt((1.0 - a) * (2.0 - a) / 3.0)
    sz = _safe_sqrt(3.0 * (1.0 - a) / (2.0 - a))
    e4 = torch.exp(-4.0 * A * muD)
    # (1 - e^{-4 A muD}) / muD -> 4 A as muD -> 0
    ratio = -torch.expm1(-4.0 * A * muD) / muD
    return 0.5 * a * a * torch.exp(-sz) * (C_E * (1.0 + e4) + C_phi * ratio)


def total_diffuse_reflectance(
    alpha_prime, eta, model: str = "dipole", fresnel: str = "polynomial"
) -> torch.Tensor:
    """Total diffuse reflectance int_0^inf 2 pi r R_d(r) dr as a function of alpha'.

    ``model="dipole"``: R = (alpha'/2)(1 + e^{-(4/3) A sqrt(3(1-alpha'))}) e^{-sqrt(3(1-alpha'))}
    (Jensen and Buhler 2002, eq. 15). ``"better-dipole"``: Hery 2012's closed form.

    Args:
        alpha_prime: reduced albedo sigma_s'/sigma_t' in ``[0, 1]``.
        eta: n_medium / n_outside (``> 0``).
    Returns:
        R in ``[0, 1]`` (0 at alpha' = 0, 1 at alpha' = 1), the broadcast shape.
    """
    fn = "total_diffuse_reflectance"
    _check_model(fn, model, fresnel)
    t = common_float(fn, alpha_prime=alpha_prime, eta=eta)
    broadcast(fn, **t)
    a, e = t["alpha_prime"], t["eta"]
    check_range(fn, "alpha_prime", a, 0.0, 1.0)
    check_positive(fn, "eta", e)
    if model == "dipole":
        return _total_dipole(a, boundary_factor_A(e, method=fresnel))
    return _total_better(a, e, fresnel)


def alpha_prime_from_reflectance(R, eta, fresnel: str = "polynomial") -> torch.Tensor:
    """Invert the classical dipole's total diffuse reflectance: alpha' with R_d(alpha') = R.

    The closed form is monotone in alpha', so 64 bisection steps in float64 bracket the root to
    rounding; one Newton step then polishes it. The result is differentiable in ``R`` and ``eta``
    through the implicit function theorem (dalpha'/dR = 1 / R_d'(alpha'),
    dalpha'/deta = -(dR_d/deta) / R_d'(alpha')), not through the bisection steps: the returned
    value is alpha'* - (R_d(alpha'*) - R)/R_d'(alpha'*) with alpha'* detached.

    Args:
        R: total diffuse reflectance in ``[0, 1]``, any shape.
        eta: n_medium / n_outside (``> 0``), broadcasting with ``R``.
    Returns:
        alpha' in ``[0, 1]``, accurate to 1e-10 in float64.
    """
    fn = "alpha_prime_from_reflectance"
    check_choice(fn, "fresnel", fresnel, _FRESNEL_METHODS)
    t = common_float(fn, R=R, eta=eta)
    broadcast(fn, **t)
    R, eta = t["R"], t["eta"]
    check_range(fn, "R", R, 0.0, 1.0)
    check_positive(fn, "eta", eta)
    shape = torch.broadcast_shapes(R.shape, eta.shape)
    with torch.no_grad():
        R64 = R.detach().to(torch.float64).expand(shape)
        A64 = boundary_factor_A(eta.detach().to(torch.float64), method=fresnel).expand(shape)
        lo = torch.zeros(shape, dtype=torch.float64, device=R.device)
        hi = torch.ones_like(lo)
        for _ in range(64):
            mid = 0.5 * (lo + hi)
            above = _total_dipole(mid, A64) > R64
            hi = torch.where(above, mid, hi)
            lo = torch.where(above, lo, mid)
        a_star = 0.5 * (lo + hi)
    a_star = a_star.to(R.dtype)
    # implicit-function step: value alpha'*, gradients of the exact root
    A = boundary_factor_A(eta, method=fresnel)
    slope = _total_dipole_dalpha(a_star, A.detach())
    inv_slope = torch.where(torch.isfinite(slope) & (slope > 0), 1.0 / slope, 0.0)
    residual = _total_dipole(a_star, A) - R
    return torch.clamp(a_star - residual * inv_slope, 0.0, 1.0)


def coefficients_from_albedo(albedo, mfp, eta, fresnel: str = "polynomial"):
    """sigma_a, sigma_s' from a diffuse albedo and a diffuse mean free path (pbrt-v2).

    The *diffuse mean free path* is l_d = 1/sigma_tr [mm], the 1/e decay length of R_d(r) far from
    the source (pbrt-v2 ``SubsurfaceFromDiffuse``'s ``meanPathLength``; not the mean free path
    1/sigma_t between scattering events). With alpha' from ``alpha_prime_from_reflectance``:
    sigma_t' = sigma_tr / sqrt(3 (1 - alpha')), sigma_s' = alpha' sigma_t',
    sigma_a = sigma_t' - sigma_s'.

    Args:
        albedo: the total diffuse reflectance R in ``[0, 1)``.
        mfp: diffuse mean free path l_d [mm], ``> 0``.
        eta: n_medium / n_outside.
    Returns:
        ``(sigma_a, sigma_s_prime)`` [mm^-1], the broadcast shape.
    """
    fn = "coefficients_from_albedo"
    t = common_float(fn, albedo=albedo, mfp=mfp, eta=eta)
    broadcast(fn, **t)
    check_range(fn, "albedo", t["albedo"], 0.0, 1.0)
    if bool((t["albedo"] >= 1).any()):
        raise TorchSSSValueError(
            f"{fn}(): albedo must be < 1 (albedo 1 means no absorption and an infinite "
            f"sigma_t' for a finite diffuse mean free path); got {t['albedo'].max().item()}"
        )
    check_positive(fn, "mfp", t["mfp"])
    # in float64 whatever the input: near albedo 1, 1 - alpha' is ~1e-10 and rounds to 0 in float32
    dtype = t["albedo"].dtype
    albedo, mfp, eta = (t[k].to(torch.float64) for k in ("albedo", "mfp", "eta"))
    a = alpha_prime_from_reflectance(albedo, eta, fresnel=fresnel)
    sigma_tr = 1.0 / mfp
    sigma_t_prime = sigma_tr / torch.sqrt(3.0 * (1.0 - a))
    sigma_s_prime = a * sigma_t_prime
    # sigma_a = sigma_t' (1 - alpha'), written without the cancellation of sigma_t' - sigma_s'
    sigma_a = sigma_t_prime * (1.0 - a)
    return sigma_a.to(dtype), sigma_s_prime.to(dtype)


# --------------------------------------------------------------------------------------------
# Module twins
# --------------------------------------------------------------------------------------------


class _ProfileModule(nn.Module):
    _fn = staticmethod(dipole_rd)

    def __init__(self, sigma_a, sigma_s_prime, eta=1.3, fresnel: str = "polynomial",
                 learn_eta: bool = True):
        super().__init__()
        name = type(self).__name__
        t = common_float(name, sigma_a=sigma_a, sigma_s_prime=sigma_s_prime, eta=eta)
        broadcast(name, **t)
        # log space keeps them positive under gradient descent; sigma_a = 0 is clamped to tiny
        check_nonneg(name, "sigma_a", t["sigma_a"])
        check_positive(name, "sigma_s_prime", t["sigma_s_prime"])
        check_positive(name, "eta", t["eta"])
        check_choice(name, "fresnel", fresnel, _FRESNEL_METHODS)
        self.log_sigma_a = nn.Parameter(torch.log(t["sigma_a"].clamp_min(SIGMA_A_FLOOR)))
        self.log_sigma_s_prime = nn.Parameter(torch.log(t["sigma_s_prime"]))
        log_eta = torch.log(t["eta"])
        if learn_eta:
            self.log_eta = nn.Parameter(log_eta)
        else:
            self.register_buffer("log_eta", log_eta)
        self.fresnel = fresnel

    @property
    def sigma_a(self) -> torch.Tensor:
        """Absorption coefficient [mm^-1], per channel."""
        return self.log_sigma_a.exp()

    @property
    def sigma_s_prime(self) -> torch.Tensor:
        """Reduced scattering coefficient [mm^-1], per channel."""
        return self.log_sigma_s_prime.exp()

    @property
    def eta(self) -> torch.Tensor:
        return self.log_eta.exp()

    def forward(self, r: torch.Tensor) -> torch.Tensor:
        """R_d at distances ``r`` [mm] of any shape ``(...)``: returns ``(..., C)`` [mm^-2]."""
        return type(self)._fn(
            r.unsqueeze(-1), self.sigma_a, self.sigma_s_prime, self.eta, fresnel=self.fresnel
        )

    def extra_repr(self) -> str:
        def fmt(x):
            return "[" + ", ".join(f"{v:.4g}" for v in x.detach().flatten().tolist()) + "]"

        return (
            f"sigma_a={fmt(self.sigma_a)} mm^-1, sigma_s_prime={fmt(self.sigma_s_prime)} mm^-1, "
            f"eta={fmt(self.eta)}, fresnel={self.fresnel!r}"
        )


class DipoleRd(_ProfileModule):
    """Classical dipole R_d(r) with learnable per-channel sigma_a, sigma_s' and eta.

    Parameters are stored as logarithms (``log_sigma_a``, ``log_sigma_s_prime``, ``log_eta``) and
    exposed in mm^-1 by the properties ``sigma_a``, ``sigma_s_prime``, ``eta``. ``forward(r)``
    maps distances ``(...)`` [mm] to ``(..., C)`` [mm^-2], C the number of channels.
    """

    _fn = staticmethod(dipole_rd)


class BetterDipoleRd(_ProfileModule):
    """Module twin of ``better_dipole_rd`` (see ``DipoleRd`` for the parametrization)."""

    _fn = staticmethod(better_dipole_rd)


def profile_function(model: str):
    """The R_d(r) function of a model name in ``MODELS``."""
    check_choice("profile_function", "model", model, MODELS)
    return dipole_rd if model == "dipole" else better_dipole_rd

"""Fit sigma_a and sigma_s' of a profile model to a binned radial reflectance profile.

The profile is what ``torchsss mc`` writes (or a measurement in the same format): annulus edges
``r_edges`` [mm], annulus averages ``Rd`` [mm^-2] and their standard errors ``Rd_stderr``. The
model is compared through its own annulus averages, never through its value at the bin centre.

Models (``MODELS``):

=================  ==========================================================================
``mc``             (default) real transport: the Monte Carlo table of
                   :mod:`torchsss.physics.mc_profile` (robin times a tabulated correction,
                   over reduced albedo, HG anisotropy ``g`` and ``eta``); ``g`` given, or
                   fitted as a third parameter; every bin is used (``r_min="auto"`` cuts
                   nothing), and the table's accuracy ``TABLE_REL_ERR`` is added to each bin's
                   relative error in quadrature; annulus averages by :func:`mc_rd_annulus`
``robin``          the exact half-space solution of the diffusion equation with the
                   Robin boundary, :func:`torchsss.physics.robin.robin_rd`; annulus averages by
                   :func:`robin_rd_annulus` (Gauss-Legendre in ``r``, see below)
``dipole``         the classical dipole (Jensen et al. 2001), exact annulus averages
                   (``dipole.dipole_rd_annulus``)
``better-dipole``  d'Eon 2012, exact annulus averages (``dipole.dipole_rd_annulus``)
=================  ==========================================================================

Robin annulus average of bin ``[r_lo, r_hi)``: Gauss-Legendre quadrature in ``r`` with the weight
``2 pi r``, with the dipole's exact average as control variate (the ratio robin / dipole is smooth
and O(1), so the quadrature error of the two sums cancels to first order)::

    <R_robin> = <R_dipole>_exact * sum_k w_k r_k R_robin(r_k) / sum_k w_k r_k R_dipole(r_k)    (1)

Near-source bins. No diffusion profile describes real transport near the entry point: within
about one transport mean free path ``1 / sigma_t'`` (``sigma_t' = sigma_a + sigma_s'``) single
scattering and the near-ballistic part dominate (the innermost Monte Carlo bins are 10-20x the
diffusion value). Bins whose inner edge lies below ``r_min`` [mm] are left out.
``r_min="auto"`` (the default) sets ``r_min = AUTO_R_MIN_MFP[model] / sigma_t'`` of the *fitted*
medium: fit with every bin, set the cut from that fit (snapped up to a bin edge), refit from a
fresh start, until the set of bins no longer changes (at most ``AUTO_ROUNDS = 4`` fits); it never
leaves out more than half of the usable bins.

Accuracy on real transport (``scripts/bench_profile_fit.py``: Monte Carlo half-spaces, g 0 / 0.5
/ 0.9, eta 1 / 1.4, reduced albedo 0.98 / 0.91, sigma_s' = sigma_s (1 - g) = 1 /mm, r to 10 mm).
The cut trades the near-field error against a degeneracy of the far field: beyond ~1 mean free
path the diffusion profiles fit the Monte Carlo shape (chi2/dof ~ 1) with the wrong pair of
coefficients (``r_min = 2 / sigma_t'``: robin sigma_a -98 to +157 %, sigma_s' -75 to +270 %, 8 of
12 with chi2/dof < 3, i.e. without a warning), while every bin pulls sigma_s' up by 9-198 %. The
auto cuts (0.25 mean free paths for robin and the dipole, 0.35 for the better dipole) minimize the
worst case measured: robin sigma_a -2 to +32 %, sigma_s' -13 to +28 %; better dipole sigma_a -5
to +40 %, sigma_s' -3 to +15 % (within 5 % / 3 % in 2 of 12 media). None reaches 5 % / 3 % in
general: that needs a transport-accurate model near the source, not a cut: ``mc`` is that model.
On the same 12 media with 2e6 / 1e6 / 4e5 photons (g 0 / 0.5 / 0.9) and ``g`` fitted, ``mc``
over every bin lands within 0.7 % in sigma_a and 0.4 % in sigma_s' (chi2/dof 0.5-1.0; with 4x
fewer photons 1.1 % / 0.9 %), while robin with its cut is 35 % / 26 % off at worst.

The fit is weighted least squares in log space: with ``theta = (ln sigma_a, ln sigma_s')`` it
minimizes ``chi2 = sum_i ((ln M_i(theta) - ln Rd_i) / (Rd_stderr_i / Rd_i))^2`` over the bins with
``Rd > 0`` and ``r_lo >= r_min`` (the relative standard error is the standard error of
``ln Rd``), starting from the best point of a coarse log grid and polished by L-BFGS (strong Wolfe
line search) in float64. Uncertainties come from the Hessian at the optimum:
``cov(theta) = (H / 2)^-1`` with ``H = d^2 chi2 / d theta^2``, mapped to the parameters by
``sd(sigma) = sigma sd(ln sigma)``.

Model misfit. When ``chi2 / dof > CHI2_WARN = 3`` the model does not describe the data (for a
correct model ``chi2 / dof = 1 +- sqrt(2 / dof)``, i.e. 1 +- 0.14 for 100 bins, and Monte Carlo
standard errors from 32 batches scatter by ~25 %: 3 is far outside both, while a misfit of twice
the noise per bin, chi2/dof ~ 4-5, is caught), and ``ProfileFit.warning`` says so in one line: the
chi-square, the radius inside which half of it lies, and a larger ``r_min`` to try (the smallest
of ``{1, 2, 3, 4, 6, 8} / sigma_t'`` beyond the cut used whose refit has ``chi2 / dof <= 3``, else
the best of them). A cut that makes chi2 acceptable does not make the parameters right (above).
The uncertainties are statistical uncertainties of the best-fitting model, not of the material;
``scaled=True`` multiplies them by ``sqrt(chi2 / dof)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError, check_edges
from torchsss.physics.mc_profile import TABLE_REL_ERR, mc_rd_annulus
from torchsss.physics.robin import robin_rd_annulus

__all__ = [
    "ProfileFit",
    "ProfileFileError",
    "fit_profile",
    "load_profile",
    "robin_rd_annulus",
    "mc_rd_annulus",
    "MODELS",
    "AUTO_R_MIN_MFP",
    "CHI2_WARN",
]

MODELS = ("mc", "robin", "dipole", "better-dipole")
# mc with g unknown: g fitted over this scan (its least chi-square), then golden-section search
G_SCAN = np.linspace(0.0, 0.9, 7)
G_TOL = 0.01
G_STEP_SD = 0.03  # the step of the chi-square's curvature in g (its uncertainty)
# auto r_min: bins inside this many transport mean free paths 1 / sigma_t' of the fit are left out
# (scripts/bench_profile_fit.py: per model, the cut with the smallest worst-case error on 12 MC
# media; 0.5, 1 and 2 mean free paths do worse, 2 by up to +157 % in sigma_a, +270 % in sigma_s')
AUTO_R_MIN_MFP = {"mc": 0.0, "robin": 0.25, "dipole": 0.25, "better-dipole": 0.35}
AUTO_ROUNDS = 4
# chi2 / dof above which the fit carries a warning
CHI2_WARN = 3.0
# |ln sigma| bound inside the objective [ln mm^-1]
THETA_MAX = 40.0
# r_min candidates of the warning's suggestion [transport mean free paths]
_SUGGEST_MFP = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)


class ProfileFileError(ValueError):
    """A profile file that cannot be fitted; the message is one line naming the problem."""


@dataclass(frozen=True)
class ProfileFit:
    """Result of :func:`fit_profile` for one channel (arrays of shape ``(C,)`` for several).

    Attributes:
        sigma_a, sigma_s_prime: fitted coefficients [mm^-1].
        sigma_a_stderr, sigma_s_prime_stderr: their standard errors from the Hessian [mm^-1].
        correlation: correlation of ln sigma_a and ln sigma_s' at the optimum.
        chi2: weighted sum of squared log residuals; dof: bins used minus 2.
        residual_rms: RMS of the relative residuals ``M_i / Rd_i - 1`` over the bins used.
        eta, model: what was fitted with. n_bins: bins used (``Rd > 0``, ``r_lo >= r_min``).
        converged: L-BFGS reached its tolerance.
        r_min: bins with inner edge below this were left out [mm] (0: none; with
            ``r_min="auto"`` the value the iteration settled on, snapped to a bin edge).
        warning: ``None``, or one line saying that the model does not describe the data
            (``chi2 / dof > CHI2_WARN``) and which ``r_min`` to try (object array for channels).
        g: mc: the HG anisotropy used (given, or fitted when ``g_fitted``); NaN for the
            diffusion models, which do not depend on it. g_stderr: a fitted g's standard error
            (the profile chi-square's curvature; NaN at the table's border g = 0 or 0.9, or
            when g is given); with g fitted the coefficients' standard errors include g's.
    """

    sigma_a: float | np.ndarray
    sigma_s_prime: float | np.ndarray
    sigma_a_stderr: float | np.ndarray
    sigma_s_prime_stderr: float | np.ndarray
    correlation: float | np.ndarray
    chi2: float | np.ndarray
    dof: int | np.ndarray
    residual_rms: float | np.ndarray
    eta: float
    model: str
    n_bins: int | np.ndarray
    converged: bool | np.ndarray
    r_min: float | np.ndarray = 0.0
    warning: str | None | np.ndarray = None
    g: float | np.ndarray = math.nan
    g_fitted: bool | np.ndarray = False
    g_stderr: float | np.ndarray = math.nan

    @property
    def reduced_chi2(self):
        return np.asarray(self.chi2) / np.maximum(np.asarray(self.dof), 1)

    def as_dict(self) -> dict:
        def conv(v):
            # strict JSON has no NaN: a value that is not defined (g of a diffusion model, the
            # correlation of a singular fit) becomes None
            a = np.asarray(v)
            if a.dtype.kind == "f":
                a = np.where(np.isfinite(a), a, None) if not np.isfinite(a).all() else a
            return a.item() if a.ndim == 0 else a.tolist()

        out = {k: conv(getattr(self, k)) for k in self.__dataclass_fields__}
        out["reduced_chi2"] = conv(self.reduced_chi2)
        out["units"] = {"sigma_a": "mm^-1", "sigma_s_prime": "mm^-1", "r_min": "mm"}
        return out


# --------------------------------------------------------------------------------------------
# Annulus averages of the models


def _model_fn(model: str, coarse: bool = False, g: float = 0.0):
    """``f(r_lo, r_hi, sigma_a, sigma_s_prime, eta)``: the model's annulus averages; ``coarse``
    (for the starting grid only) takes 2 quadrature nodes per bin for robin and mc; ``g`` is
    mc's anisotropy."""
    from torchsss.physics.dipole import dipole_rd_annulus

    if model == "mc":
        nodes = 2 if coarse else 8

        def h(r_lo, r_hi, sigma_a, sigma_s_prime, eta):
            return mc_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, g, nodes=nodes)

        return h
    if model == "robin":
        nodes = 2 if coarse else 8

        def g(r_lo, r_hi, sigma_a, sigma_s_prime, eta):
            return robin_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, nodes=nodes)

        return g

    def f(r_lo, r_hi, sigma_a, sigma_s_prime, eta):
        return dipole_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, model=model)

    return f


# --------------------------------------------------------------------------------------------
# The fit


def _start_grid(lo, hi, y, s, eta_t, model, g=0.0):
    """Coarse log grid of ``theta`` (scaled by the profile's extent) and the squared normalized
    residual of every bin at every grid point: ``(G, 2)``, ``(G, n)``. The start of a fit over
    any subset of these bins is the grid point with the least sum over that subset."""
    f64 = torch.float64
    r_scale = float(max(hi[-1].item(), 1e-6))
    la = torch.linspace(math.log(1e-5), math.log(1e2), 36, dtype=f64) - math.log(r_scale / 10)
    ls = torch.linspace(math.log(1e-2), math.log(1e3), 36, dtype=f64) - math.log(r_scale / 10)
    grid = torch.stack(torch.meshgrid(la, ls, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        m = _model_fn(model, coarse=True, g=g)(lo, hi, torch.exp(grid[:, 0:1]),
                                          torch.exp(grid[:, 1:2]), eta_t)
        z2 = ((torch.log(torch.clamp(m, min=1e-300)) - y) / s) ** 2
    z2 = torch.where(torch.isfinite(z2), z2, torch.full_like(z2, math.inf))
    return grid, z2


def _fit_bins(lo, hi, y, s, eta_t, model, max_iter, scaled, theta0, g=0.0):
    """Weighted least squares in log space over the given bins (float64 tensors), from
    ``theta0 = (ln sigma_a, ln sigma_s')``."""
    n = lo.numel()
    f = _model_fn(model, g=g)

    def chi2_of(theta, f=f):
        # a line search may probe far out: keep exp(theta) finite (chi2 is huge there anyway)
        theta = torch.clamp(theta, -THETA_MAX, THETA_MAX)
        m = f(lo, hi, torch.exp(theta[..., 0:1]), torch.exp(theta[..., 1:2]), eta_t)
        res = (torch.log(torch.clamp(m, min=1e-300)) - y) / s
        return (res * res).sum(-1)

    f64 = torch.float64
    theta = theta0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=max_iter, tolerance_grad=1e-10,
                            tolerance_change=1e-14, history_size=20,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        v = chi2_of(theta)
        v.backward()
        return v

    opt.step(closure)
    state = opt.state[opt._params[0]]
    n_iter = int(state.get("n_iter", 0))
    th = theta.detach()
    H = torch.autograd.functional.hessian(chi2_of, th)
    chi2 = float(chi2_of(th))
    g = torch.autograd.functional.jacobian(chi2_of, th)
    converged = bool(n_iter < max_iter or float(g.abs().max()) < 1e-6)
    dof = n - 2
    try:
        cov = torch.linalg.inv(0.5 * H)
        var = torch.diagonal(cov).clamp(min=0)
        if scaled and dof > 0:
            cov = cov * max(chi2 / dof, 1.0)
            var = torch.diagonal(cov).clamp(min=0)
        sd = torch.sqrt(var)
        corr = float(cov[0, 1] / (sd[0] * sd[1])) if float(sd[0] * sd[1]) > 0 else math.nan
    except RuntimeError:  # singular Hessian: parameters not identifiable from this profile
        sd = torch.full((2,), math.inf, dtype=f64)
        corr = math.nan
    p = torch.exp(th)
    with torch.no_grad():
        m = f(lo, hi, p[0:1], p[1:2], eta_t)
    rel = m / torch.exp(y) - 1.0
    z = (torch.log(torch.clamp(m, min=1e-300)) - y) / s
    out = dict(
        sigma_a=float(p[0]), sigma_s_prime=float(p[1]), sigma_a_stderr=float(p[0] * sd[0]),
        sigma_s_prime_stderr=float(p[1] * sd[1]), correlation=corr, chi2=chi2, dof=dof,
        residual_rms=float(torch.sqrt(torch.mean(rel * rel))), n_bins=n, converged=converged,
    )
    return out, (z * z).numpy()


def _cut_at(r_lo, pos, r):
    """The smallest inner edge ``>= r`` among the usable bins (``None`` if there is none)."""
    cand = r_lo[pos & (r_lo >= r - 1e-12 * max(r, 1.0))]
    return float(cand.min()) if cand.size else None


def _fit_one_g(r_lo, r_hi, rd, se, eta, model, max_iter, scaled, init, r_min, g):
    """:func:`_fit_one` at the given ``g``, or, for ``mc`` with ``g = None``, with ``g`` fitted
    too: the least chi-square over ``G_SCAN``, refined by golden-section search in the scan
    step around it (to ``G_TOL``); ``dof`` then counts ``g`` as a third parameter."""
    if model != "mc" or g is not None:
        out = _fit_one(r_lo, r_hi, rd, se, eta, model, max_iter, scaled, init, r_min,
                       0.0 if g is None else float(g))
        out["g"], out["g_fitted"] = (math.nan if model != "mc" else float(g)), False
        return out
    memo: dict = {}

    def chi2_at(gv: float) -> float:
        gv = round(float(gv), 6)
        if gv not in memo:
            # a warm start from the nearest g fitted so far (the coefficients move little with
            # g); the first fit starts from the grid search (or ``init``)
            near = min(memo, key=lambda k: abs(k - gv)) if memo else None
            start = init if near is None else (memo[near]["sigma_a"],
                                               memo[near]["sigma_s_prime"])
            memo[gv] = _fit_one(r_lo, r_hi, rd, se, eta, model, max_iter, scaled, start, r_min,
                                gv, warn=False)
        return memo[gv]["chi2"]

    scan = [chi2_at(gv) for gv in G_SCAN]
    i = int(np.argmin(scan))
    step = float(G_SCAN[1] - G_SCAN[0])
    a, b = max(float(G_SCAN[0]), G_SCAN[i] - step), min(float(G_SCAN[-1]), G_SCAN[i] + step)
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    while b - a > G_TOL:
        if chi2_at(c) < chi2_at(d):
            b, d = d, c
            c = b - ratio * (b - a)
        else:
            a, c = c, d
            d = a + ratio * (b - a)
    g_best = min(memo, key=lambda k: memo[k]["chi2"])
    out = _fit_one(r_lo, r_hi, rd, se, eta, model, max_iter, scaled,
                   (memo[g_best]["sigma_a"], memo[g_best]["sigma_s_prime"]), r_min, g_best)
    out["dof"] = out["n_bins"] - 3
    out["g"], out["g_fitted"] = float(g_best), True
    # g's uncertainty from the curvature of the profile chi-square (the coefficients refitted at
    # g +- G_STEP_SD): sd(g) = sqrt(2 / chi2''); the coefficients' errors then carry g's through
    # their slopes d sigma / d g, added in quadrature to the errors at fixed g
    lo_g = max(float(G_SCAN[0]), g_best - G_STEP_SD)
    hi_g = min(float(G_SCAN[-1]), g_best + G_STEP_SD)
    if hi_g - g_best > 1e-9 and g_best - lo_g > 1e-9:
        c_lo, c_hi = chi2_at(lo_g), chi2_at(hi_g)
        f_lo, f_hi = memo[round(lo_g, 6)], memo[round(hi_g, 6)]
        h1, h2 = g_best - lo_g, hi_g - g_best
        curv = 2.0 * (h1 * (c_hi - out["chi2"]) + h2 * (c_lo - out["chi2"])) / (h1 * h2 * (h1 + h2))
        sd_g = math.sqrt(2.0 / curv) if curv > 0 else math.inf
        out["g_stderr"] = sd_g
        for k in ("sigma_a", "sigma_s_prime"):
            slope = (f_hi[k] - f_lo[k]) / (hi_g - lo_g)
            out[f"{k}_stderr"] = math.hypot(out[f"{k}_stderr"], slope * sd_g)
    else:  # the least chi-square sits at the table's border (g = 0 or 0.9)
        out["g_stderr"] = math.nan
    return out


def _fit_one(r_lo, r_hi, rd, se, eta, model, max_iter, scaled, init, r_min, g=0.0, warn=True):
    fn = "fit_profile"
    pos = (rd > 0) & (se > 0)
    n_pos = int(pos.sum())
    if n_pos < 3:
        raise TorchSSSValueError(f"{fn}(): Rd must have at least 3 bins with Rd > 0 and "
                                 f"Rd_stderr > 0; got {n_pos}")
    f64 = torch.float64
    eta_t = torch.tensor(float(eta), dtype=f64)

    def data(use):
        y = torch.log(torch.as_tensor(rd[use], dtype=f64))
        s = torch.as_tensor(se[use] / rd[use], dtype=f64)  # sd of ln Rd
        if model == "mc":  # the table's own accuracy, in quadrature (module docstring)
            s = torch.sqrt(s * s + TABLE_REL_ERR ** 2)
        return (torch.as_tensor(r_lo[use], dtype=f64), torch.as_tensor(r_hi[use], dtype=f64),
                y, s)

    grid = []  # the start grid over all usable bins, computed once, on first need

    def fit_cut(cut, theta0):
        use = pos & (r_lo >= cut) if cut > 0 else pos
        if theta0 is None:
            if not grid:
                grid.extend(_start_grid(*data(pos), eta_t, model, g))
            c = grid[1][:, torch.as_tensor(use[pos])].sum(-1)
            theta0 = grid[0][int(torch.argmin(c))].clone()
        out, z2 = _fit_bins(*data(use), eta_t, model, max_iter, scaled, theta0, g)
        out["r_min"] = float(cut)
        return out, z2, r_hi[use]

    theta0 = None if init is None else torch.log(torch.as_tensor(init, dtype=f64))
    if r_min != "auto":
        cut = float(r_min or 0.0)
        n_use = int((pos & (r_lo >= cut)).sum())
        if n_use < 3:
            top = np.sort(r_lo[pos])[-3]
            raise TorchSSSValueError(f"{fn}(): r_min must leave at least 3 bins with Rd > 0 "
                                     f"(r_min <= {top:g} mm here); got {cut:g}")
        out, z2, r_out = fit_cut(cut, theta0)
    else:
        # auto: r_min = AUTO_R_MIN_MFP[model] / sigma_t' of the fit, refitted until the bins settle;
        # never more than half of the usable bins left out
        cap = float(np.sort(r_lo[pos])[n_pos - max(3, (n_pos + 1) // 2)])
        cut = 0.0
        out, z2, r_out = fit_cut(cut, theta0)
        for _ in range(AUTO_ROUNDS - 1):
            want = AUTO_R_MIN_MFP[model] / (out["sigma_a"] + out["sigma_s_prime"])
            snapped = _cut_at(r_lo, pos, want)
            new = cap if snapped is None else min(snapped, cap)
            if new == cut:
                break
            cut = new
            # a fresh start each round: the all-bins fit can sit in the degenerate valley
            # (sigma_a -> 0, sigma_s' large) that a warm start would not leave
            out, z2, r_out = fit_cut(cut, theta0)
    out["warning"] = _misfit_warning(out, z2, r_out, r_lo, pos, fit_cut, model) if warn else None
    return out


def _misfit_warning(out, z2, r_out, r_lo, pos, fit_cut, model):
    """One line when ``chi2 / dof > CHI2_WARN``, else ``None`` (see the module docstring)."""
    dof = max(out["dof"], 1)
    red = out["chi2"] / dof
    if not (red > CHI2_WARN):
        return None
    # the radius inside which half of the chi-square lies
    cum = np.cumsum(z2)
    r_half = float(r_out[int(np.searchsorted(cum, 0.5 * cum[-1]))])
    sigma_t = out["sigma_a"] + out["sigma_s_prime"]
    n_keep = min(int(pos.sum()), max(5, int(pos.sum()) // 4))  # a suggestion keeps >= 5 bins
    top = float(np.sort(r_lo[pos])[-n_keep])
    tried = []
    for c in _SUGGEST_MFP:
        cut = _cut_at(r_lo, pos, c / sigma_t)
        if cut is None or cut <= out["r_min"] or cut > top or any(t[0] == cut for t in tried):
            continue
        o = fit_cut(cut, None)[0]  # what `--r-min cut` would give: a fresh start
        tried.append((cut, o["chi2"] / max(o["dof"], 1)))
        if tried[-1][1] <= CHI2_WARN:
            break
    head = (f"{model} fit: chi2/dof = {red:.4g} (> {CHI2_WARN:g}, {out['n_bins']} bins from "
            f"r = {out['r_min']:.3g} mm): the model does not describe the profile; half of "
            f"chi2 lies inside r = {r_half:.3g} mm")
    if not tried:
        return head
    good = [t for t in tried if t[1] <= CHI2_WARN]
    cut, red2 = good[0] if good else min(tried, key=lambda t: t[1])
    return (f"{head}; try --r-min {cut:.6g} (r_min={cut:.6g} mm: chi2/dof {red2:.3g}; a larger "
            f"cut can still bias sigma_a up and sigma_s' down)")


def fit_profile(r_edges, Rd, Rd_stderr, eta: float, model: str = "mc", *,
                r_min: float | str | None = "auto", max_iter: int = 200, scaled: bool = False,
                init=None, g: float | None = None) -> ProfileFit:
    """Fit ``sigma_a`` and ``sigma_s_prime`` to a binned radial profile (see module docstring).

    Args:
        r_edges: ``(B+1,)`` strictly increasing annulus edges [mm], ``r_edges[0] >= 0``.
        Rd: ``(B,)`` or ``(C, B)`` annulus averages [mm^-2] (one fit per channel).
        Rd_stderr: same shape, standard errors [mm^-2]; bins with ``Rd <= 0`` or
            ``Rd_stderr <= 0`` are left out.
        eta: index of the medium (outside 1).
        model: ``"mc"`` (default: real transport, for measured profiles), ``"robin"``,
            ``"dipole"`` or ``"better-dipole"``.
        r_min: leave out the bins whose inner edge is below ``r_min`` [mm]; ``"auto"`` (default)
            ``AUTO_R_MIN_MFP[model] / sigma_t'`` of the fit (every bin for mc; 0.25 transport
            mean free paths for robin), iterated; ``None`` or 0 keeps every bin.
        max_iter: L-BFGS iterations.
        scaled: multiply the uncertainties by ``sqrt(max(chi2 / dof, 1))``.
        init: optional starting ``(sigma_a, sigma_s_prime)`` instead of the grid search.
        g: mc only: the medium's HG anisotropy in ``[0, 0.9]`` (the table's range); ``None``
            (default) fits it with the coefficients (``ProfileFit.g``, ``g_fitted``).

    Returns:
        :class:`ProfileFit` with floats, or ``(C,)`` arrays for a ``(C, B)`` profile
        (``warning`` an object array of ``str`` or ``None``).
    """
    fn = "fit_profile"
    if model not in MODELS:
        raise TorchSSSValueError(f"{fn}(): model must be one of {list(MODELS)}; got {model!r}")
    e, rd, se = _validate(f"{fn}(): ", r_edges, Rd, Rd_stderr, TorchSSSValueError)
    try:
        eta = float(eta)
    except (TypeError, ValueError):
        raise TorchSSSValueError(f"{fn}(): eta must be a real number; got {eta!r}") from None
    if not (math.isfinite(eta) and eta > 0):
        raise TorchSSSValueError(f"{fn}(): eta must be finite and > 0; got {eta}")
    r_min = _check_r_min(fn, r_min)
    if g is not None:
        try:
            g = float(g)
        except (TypeError, ValueError):
            raise TorchSSSValueError(f"{fn}(): g must be a number in [0, 0.9]; got {g!r}") from None
        if not (0.0 <= g <= 0.9):
            raise TorchSSSValueError(f"{fn}(): g must lie in [0, 0.9] (the mc table's range); "
                                     f"got {g:g}")
    squeeze = rd.ndim == 1
    rd2, se2 = np.atleast_2d(rd), np.atleast_2d(se)
    rows = [_fit_one_g(e[:-1], e[1:], rd2[c], se2[c], eta, model, max_iter, scaled, init, r_min,
                       g) for c in range(rd2.shape[0])]
    if squeeze:
        vals = rows[0]
    else:
        vals = {k: np.asarray([r[k] for r in rows], dtype=object if k == "warning" else None)
                for k in rows[0]}
    return ProfileFit(eta=eta, model=model, **vals)


def _check_r_min(fn, r_min):
    if r_min is None or (isinstance(r_min, str) and r_min == "auto"):
        return r_min
    if isinstance(r_min, (str, bytes, bool)):
        raise TorchSSSValueError(f"{fn}(): r_min must be 'auto', None or a number >= 0 [mm]; "
                                 f"got {r_min!r}")
    try:
        v = float(r_min)
    except (TypeError, ValueError):
        raise TorchSSSValueError(f"{fn}(): r_min must be 'auto', None or a number >= 0 [mm]; "
                                 f"got {r_min!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise TorchSSSValueError(f"{fn}(): r_min must be 'auto', None or a number >= 0 [mm]; "
                                 f"got {v:g}")
    return v


def _validate(pre, r_edges, Rd, Rd_stderr, err):
    rd = np.asarray(Rd, dtype=np.float64)
    se = np.asarray(Rd_stderr, dtype=np.float64)
    e = check_edges("", "r_edges", r_edges, nonneg=True, error=err, prefix=pre)
    if rd.ndim not in (1, 2) or rd.shape[-1] != e.size - 1:
        raise err(f"{pre}Rd must have shape (B,) or (C, B) with B = len(r_edges) - 1 = "
                  f"{e.size - 1}; got {rd.shape}")
    if se.shape != rd.shape:
        raise err(f"{pre}Rd_stderr must have the shape of Rd {rd.shape}; got {se.shape}")
    for name, a in (("Rd", rd), ("Rd_stderr", se)):
        bad = ~np.isfinite(a)
        if bad.any():
            idx = np.argwhere(bad)[0].tolist()
            raise err(f"{pre}{name} must be finite; got {a[bad][0]} at index "
                      f"{idx if len(idx) > 1 else idx[0]} ({int(bad.sum())} entries)")
        if (a < 0).any():
            raise err(f"{pre}{name} must be >= 0; got {a[a < 0][0]}")
    return e, rd, se


REQUIRED_KEYS = ("r_edges", "Rd", "Rd_stderr")


def load_profile(path) -> dict:
    """Read and validate a profile ``.npz`` (the ``torchsss mc`` format).

    Returns a dict of numpy arrays with at least ``r_edges``, ``Rd``, ``Rd_stderr`` and, when the
    file carries a finite one, ``eta`` (a float). Raises :class:`ProfileFileError` with one line
    naming the problem for an unreadable file, missing keys, NaN in the profile, non-increasing
    ``r_edges`` or mismatched lengths.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ProfileFileError(f"{path}: no such file") from None
    except Exception as exc:  # zipfile/pickle/format errors: one line, never a traceback
        raise ProfileFileError(f"{path}: not a readable .npz profile ({type(exc).__name__}: "
                               f"{exc})") from None
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ProfileFileError(f"{path}: missing key(s) {', '.join(missing)} (has "
                               f"{', '.join(sorted(data)) or 'none'})")
    try:
        _validate(f"{path}: ", data["r_edges"], data["Rd"], data["Rd_stderr"], ProfileFileError)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ProfileFileError):
            raise
        raise ProfileFileError(f"{path}: r_edges, Rd and Rd_stderr must be numeric arrays "
                               f"({exc})") from None
    if "eta" in data:
        try:
            eta = float(np.asarray(data["eta"]).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            eta = math.nan
        if math.isfinite(eta):
            data["eta"] = eta
        else:
            del data["eta"]
    return data

"""Fit sigma_a and sigma_s' of a diffusion model to a binned radial reflectance profile.

The profile is what ``torchsss mc`` writes (or a measurement in the same format): annulus edges
``r_edges`` [mm], annulus averages ``Rd`` [mm^-2] and their standard errors ``Rd_stderr``. The
model is compared through its own exact annulus averages (``dipole.dipole_rd_annulus``),
never through its value at the bin centre.

The fit is weighted least squares in log space: with ``theta = (ln sigma_a, ln sigma_s')`` it
minimizes ``chi2 = sum_i ((ln M_i(theta) - ln Rd_i) / (Rd_stderr_i / Rd_i))^2`` over the bins with
``Rd > 0`` (the relative standard error is the standard error of ``ln Rd``), starting from the
best point of a coarse log grid and polished by L-BFGS (strong Wolfe line search) in float64.
Uncertainties come from the Hessian at the optimum: ``cov(theta) = (H / 2)^-1`` with
``H = d^2 chi2 / d theta^2``, mapped to the parameters by ``sd(sigma) = sigma sd(ln sigma)``.
When the model does not describe the data (``chi2 / dof`` well above 1, e.g. the dipole against
a Monte Carlo profile), these are statistical uncertainties of the best-fitting model, not of the
material; ``scaled=True`` multiplies them by ``sqrt(chi2 / dof)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError, check_edges

__all__ = ["ProfileFit", "ProfileFileError", "fit_profile", "load_profile", "MODELS"]

MODELS = ("dipole", "better-dipole")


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
        eta, model: what was fitted with. n_bins: bins used (``Rd > 0``).
        converged: L-BFGS reached its tolerance.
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

    @property
    def reduced_chi2(self):
        return np.asarray(self.chi2) / np.maximum(np.asarray(self.dof), 1)

    def as_dict(self) -> dict:
        def conv(v):
            a = np.asarray(v)
            return a.item() if a.ndim == 0 else a.tolist()

        out = {k: conv(getattr(self, k)) for k in self.__dataclass_fields__}
        out["reduced_chi2"] = conv(self.reduced_chi2)
        out["units"] = {"sigma_a": "mm^-1", "sigma_s_prime": "mm^-1"}
        return out


def _model_fn(model: str):
    from torchsss.physics.dipole import dipole_rd_annulus

    def f(r_lo, r_hi, sigma_a, sigma_s_prime, eta):
        return dipole_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, model=model)

    return f


def _fit_one(r_lo, r_hi, rd, se, eta, model, max_iter, scaled, init):
    fn = "fit_profile"
    use = (rd > 0) & (se > 0)
    n = int(use.sum())
    if n < 3:
        raise TorchSSSValueError(f"{fn}(): Rd must have at least 3 bins with Rd > 0 and "
                                 f"Rd_stderr > 0; got {n}")
    f64 = torch.float64
    lo = torch.as_tensor(r_lo[use], dtype=f64)
    hi = torch.as_tensor(r_hi[use], dtype=f64)
    y = torch.log(torch.as_tensor(rd[use], dtype=f64))
    s = torch.as_tensor(se[use] / rd[use], dtype=f64)  # sd of ln Rd
    eta_t = torch.tensor(float(eta), dtype=f64)
    f = _model_fn(model)

    def chi2_of(theta):
        m = f(lo, hi, torch.exp(theta[..., 0:1]), torch.exp(theta[..., 1:2]), eta_t)
        res = (torch.log(torch.clamp(m, min=1e-300)) - y) / s
        return (res * res).sum(-1)

    # start: the best point of a coarse log grid (scaled by the profile's extent)
    if init is None:
        r_scale = float(max(hi[-1].item(), 1e-6))
        la = torch.linspace(math.log(1e-5), math.log(1e2), 36, dtype=f64) - math.log(r_scale / 10)
        ls = torch.linspace(math.log(1e-2), math.log(1e3), 36, dtype=f64) - math.log(r_scale / 10)
        grid = torch.stack(torch.meshgrid(la, ls, indexing="ij"), -1).reshape(-1, 1, 2)
        with torch.no_grad():
            c = chi2_of(grid)
        c = torch.where(torch.isfinite(c), c, torch.full_like(c, math.inf))
        theta0 = grid[int(torch.argmin(c)), 0].clone()
    else:
        theta0 = torch.log(torch.as_tensor(init, dtype=f64))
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
    m = f(lo, hi, p[0:1], p[1:2], eta_t)
    rel = m / torch.exp(y) - 1.0
    return dict(
        sigma_a=float(p[0]), sigma_s_prime=float(p[1]), sigma_a_stderr=float(p[0] * sd[0]),
        sigma_s_prime_stderr=float(p[1] * sd[1]), correlation=corr, chi2=chi2, dof=dof,
        residual_rms=float(torch.sqrt(torch.mean(rel * rel))), n_bins=n, converged=converged,
    )


def fit_profile(r_edges, Rd, Rd_stderr, eta: float, model: str = "dipole", *,
                max_iter: int = 200, scaled: bool = False, init=None) -> ProfileFit:
    """Fit ``sigma_a`` and ``sigma_s_prime`` to a binned radial profile (see module docstring).

    Args:
        r_edges: ``(B+1,)`` strictly increasing annulus edges [mm], ``r_edges[0] >= 0``.
        Rd: ``(B,)`` or ``(C, B)`` annulus averages [mm^-2] (one fit per channel).
        Rd_stderr: same shape, standard errors [mm^-2]; bins with ``Rd <= 0`` or
            ``Rd_stderr <= 0`` are left out.
        eta: index of the medium (outside 1).
        model: ``"dipole"`` or ``"better-dipole"``.
        max_iter: L-BFGS iterations.
        scaled: multiply the uncertainties by ``sqrt(max(chi2 / dof, 1))``.
        init: optional starting ``(sigma_a, sigma_s_prime)`` instead of the grid search.

    Returns:
        :class:`ProfileFit` with floats, or ``(C,)`` arrays for a ``(C, B)`` profile.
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
    squeeze = rd.ndim == 1
    rd2, se2 = np.atleast_2d(rd), np.atleast_2d(se)
    rows = [_fit_one(e[:-1], e[1:], rd2[c], se2[c], eta, model, max_iter, scaled, init)
            for c in range(rd2.shape[0])]
    if squeeze:
        vals = rows[0]
    else:
        vals = {k: np.asarray([r[k] for r in rows]) for k in rows[0]}
    return ProfileFit(eta=eta, model=model, **vals)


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

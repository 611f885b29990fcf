"""The radial profile of real transport: Monte Carlo, tabulated as a correction of ``robin``.

Diffusion (even its exact half-space solution, ``robin``) is 20-100 % off near the source of a
pencil beam: single and low-order scattering, the anisotropy ``g``, the boundary's angular
structure. A capture obeys real transport, so its profile is

    R_mc(r; sigma_a, sigma_s', g, eta) = R_robin(r; sigma_a, sigma_s', eta)
                                         exp(q(rho, s, g, eta))                            (1)

with ``q`` the log ratio of the Monte Carlo profile (:mod:`torchsss.physics.montecarlo`, MCML
physics, total diffuse reflectance: single scattering included, specular not) to ``robin``, on
the dimensionless grid of ``robin``: with ``sigma_t' = 1`` the transport problem depends on
``rho = r sigma_t'``, the reduced albedo through ``s = sigma_tr / sigma_t' = sqrt(3 (1 - alpha'))``,
``g`` and ``eta`` only, and ``R(r) = sigma_t'^2 m(rho; s, g, eta)`` for both profiles. ``q`` is
interpolated multilinearly in ``(log1p(rho / RHO_SCALE), s, g, eta)``, clamped at the grid's
borders (beyond the last tabulated ``rho`` the ratio is held: far from the source diffusion
holds up to a constant). Differentiable in ``r``, ``sigma_a``, ``sigma_s'``, ``eta`` and ``g``.

The table (``tables/mc_q.npz``) comes from one white Monte Carlo run per ``(g, eta)`` node
(``sigma_a = 0``, every albedo node from the same photons, paths capped at ``MAX_PATH``
reduced mean free paths), each curve smoothed along ``log1p(rho / RHO_SCALE)`` by a penalized
spline weighted by its Monte Carlo variance (``build_mc_table``);
``scripts/make_mc_table.py`` regenerates it and measures its accuracy against fresh runs at
media off the nodes.

Imports only ``torchsss._checks`` and ``torchsss.physics`` (robin, optics, dipole).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError

__all__ = ["mc_rd", "mc_rd_annulus", "mc_log_ratio", "mc_table", "build_mc_table", "TABLE_PATH",
           "G_NODES", "ETA_NODES", "ALPHA_PRIME", "TABLE_REL_ERR"]

TABLE_PATH = Path(__file__).with_name("tables") / "mc_q.npz"
# table nodes: reduced albedo alpha' = sigma_s' / (sigma_a + sigma_s'), HG anisotropy g, index eta
ALPHA_PRIME = np.array([0.3, 0.5, 0.65, 0.75, 0.82, 0.88, 0.92, 0.95, 0.97, 0.98, 0.99, 0.995,
                        0.998, 0.999])
G_NODES = np.array([0.0, 0.15, 0.3, 0.45, 0.6, 0.7, 0.8, 0.85, 0.9])
ETA_NODES = np.array([1.0, 1.15, 1.3, 1.45, 1.6])
# the white runs' annuli [mm] at sigma_s' = 1 /mm (rho = r sigma_t' = r (1 + sigma_a))
R_EDGES = np.concatenate([[0.0], np.geomspace(0.02, 30.0, 48)])
MAX_PATH = 2000.0  # [mm] at sigma_s' = 1: the white runs' path cap (2000 reduced mean free paths)
# the near-source runs: fine annuli within R_NEAR, short paths (a path longer than MAX_PATH_NEAR
# seldom ends that close to the entry point), many photons: the single-scattering peak
# (R ~ 1 / r as r -> 0) resolved
R_EDGES_NEAR = np.concatenate([[0.0], np.geomspace(0.001, 0.6, 40)])
MAX_PATH_NEAR = 30.0
R_NEAR = 0.4
TRUST_R = 15.0  # [mm] at sigma_s' = 1: bins beyond are not used (the path cap biases them)
# the table's relative accuracy between its nodes (scripts/make_mc_table.py --check: RMS of the
# relative error against fresh runs); fit_profile adds it to the data's relative error in
# quadrature, so a profile measured more precisely than the table is not called a misfit
TABLE_REL_ERR = 0.012
RHO_SCALE = 0.002  # the rho axis is uniform in log1p(rho / RHO_SCALE): logarithmic down to
N_U = 112  # rho ~ 0.002, where the ratio grows like -ln(rho) (single scattering)
RHO_MAX = 60.0


# --------------------------------------------------------------------------------------------
# Building the table


def _smooth(u: np.ndarray, q: np.ndarray, se: np.ndarray) -> np.ndarray:
    """``q`` smoothed along ``u`` by a penalized cubic spline weighted by ``1 / se^2``
    (its smoothing chosen by generalized cross-validation); returns the spline at ``u``."""
    from scipy.interpolate import make_smoothing_spline

    if u.size < 5:
        return q
    spl = make_smoothing_spline(u, q, w=1.0 / np.maximum(se, 1e-4) ** 2)
    return spl(u)


def build_mc_table(paths, near_paths=(), max_rel_se: float = 0.15) -> dict:
    """Tabulate ``q = log(R_mc / R_robin)`` (1) from the white runs in ``paths`` (``.npz``
    written by ``scripts/make_mc_table.py``: one per ``(g, eta)`` node, ``sigma_s' = 1``), with
    the near-source runs ``near_paths`` (the same nodes, annuli ``R_EDGES_NEAR``) taking the
    annuli within ``R_NEAR``.

    Per albedo node, ``q`` of each annulus is the log ratio of the Monte Carlo annulus average
    to robin's (Gauss-Legendre, :func:`torchsss.physics.robin.robin_rd_annulus`), placed
    at the annulus' geometric centre ``rho = r sigma_t'``; annuli whose relative standard error
    exceeds ``max_rel_se`` or lying beyond ``TRUST_R`` are left out; the rest is smoothed
    (:func:`_smooth`) and resampled on the common ``u`` axis, held constant beyond its ends.

    Returns ``{"u", "s", "g", "eta", "q" (n_g, n_eta, n_s, n_u; float32: its accuracy is a
    per cent), "q_se" (same: the raw annuli's relative standard error resampled; not shipped),
    "rho_scale", "photons"}``.
    """
    from torchsss.physics.robin import robin_rd_annulus

    def read(ps):
        out = {}
        for p in ps:
            with np.load(p) as z:
                out[(round(float(z["g"]), 6), round(float(z["eta"]), 6))] = {
                    k: np.asarray(z[k]) for k in ("r_edges", "Rd_white", "Rd_white_stderr",
                                                  "white_sigma_a", "photons")}
        return out

    runs, near = read(paths), read(near_paths)
    u_ax = np.linspace(0.0, np.log1p(RHO_MAX / RHO_SCALE), N_U)
    n_g, n_e, n_s = len(G_NODES), len(ETA_NODES), len(ALPHA_PRIME)
    q = np.zeros((n_g, n_e, n_s, N_U))
    q_se = np.zeros_like(q)
    photons = np.zeros((n_g, n_e))
    for ig, g in enumerate(G_NODES):
        for ie, eta in enumerate(ETA_NODES):
            key = (round(float(g), 6), round(float(eta), 6))
            if key not in runs:
                raise TorchSSSValueError(f"build_mc_table(): no white run for g = {g}, eta = "
                                         f"{eta} among {len(runs)} files")
            run = runs[key]
            photons[ig, ie] = float(run["photons"])
            parts = [(run, R_NEAR if key in near else 0.0, TRUST_R)]
            if key in near:
                parts.insert(0, (near[key], 0.0, R_NEAR))
            cols = []
            for part, r_from, r_to in parts:
                e = part["r_edges"]
                lo, hi = e[:-1], e[1:]
                keep = (lo >= r_from - 1e-12) & (hi <= r_to + 1e-12)
                cols.append((lo[keep], hi[keep], part["Rd_white"][:, keep],
                             part["Rd_white_stderr"][:, keep]))
            lo, hi = (np.concatenate([c[i] for c in cols]) for i in range(2))
            Rw, Rse = (np.concatenate([c[i] for c in cols], axis=1) for i in (2, 3))
            rc = np.where(lo > 0, np.sqrt(lo * hi), 0.5 * hi)
            for k, sa in enumerate(run["white_sigma_a"]):
                mc, se = Rw[k], Rse[k]
                rob = robin_rd_annulus(torch.as_tensor(lo), torch.as_tensor(hi),
                                       torch.tensor(float(sa)), torch.tensor(1.0),
                                       torch.tensor(float(eta))).numpy()
                ok = (mc > 0) & (se < max_rel_se * mc)
                if ok.sum() < 3:
                    raise TorchSSSValueError(f"build_mc_table(): g = {g}, eta = {eta}, alpha' = "
                                             f"{ALPHA_PRIME[k]}: only {int(ok.sum())} annuli with "
                                             f"a relative error below {max_rel_se}")
                u = np.log1p(rc[ok] * (1.0 + sa) / RHO_SCALE)
                qq = np.log(mc[ok] / rob[ok])
                qs = se[ok] / mc[ok]
                q[ig, ie, k] = np.interp(u_ax, u, _smooth(u, qq, qs))
                q_se[ig, ie, k] = np.interp(u_ax, u, qs)
    s_ax = np.sqrt(3.0 * (1.0 - ALPHA_PRIME))
    order = np.argsort(s_ax)  # s increases as alpha' decreases
    return {"u": u_ax, "s": s_ax[order], "g": G_NODES.astype(float),
            "eta": ETA_NODES.astype(float), "q": q[:, :, order].astype(np.float32),
            "q_se": q_se[:, :, order].astype(np.float32), "rho_scale": np.float64(RHO_SCALE),
            "photons": photons}


# --------------------------------------------------------------------------------------------
# Evaluating it


@functools.lru_cache(maxsize=8)
def mc_table(dtype: torch.dtype = torch.float64, device: str = "cpu") -> dict:
    """The shipped table as tensors (cached): axes ``u``, ``s``, ``g``, ``eta`` and ``q``."""
    if not TABLE_PATH.is_file():
        raise FileNotFoundError(
            f"mc_table(): the Monte Carlo profile table {TABLE_PATH} is missing; regenerate it "
            "with `python scripts/make_mc_table.py --cache DIR`")
    with np.load(TABLE_PATH) as z:
        return {k: torch.as_tensor(np.asarray(z[k]), dtype=dtype, device=device)
                for k in ("u", "s", "g", "eta", "q", "rho_scale")}


def _axis(x: torch.Tensor, nodes: torch.Tensor):
    """Lower node index and fraction of ``x`` on the increasing ``nodes`` (clamped to them)."""
    n = nodes.numel()
    xc = torch.minimum(torch.maximum(x, nodes[0]), nodes[-1])
    i0 = torch.clamp(torch.searchsorted(nodes, xc.detach().contiguous(), right=True) - 1, 0,
                     n - 2)
    f = (xc - nodes[i0]) / (nodes[i0 + 1] - nodes[i0])
    return i0, f


def mc_log_ratio(rho, s, g, eta) -> torch.Tensor:
    """``q(rho, s, g, eta) = log(R_mc / R_robin)`` interpolated in the table (1); broadcasts.

    Multilinear in ``(log1p(rho / RHO_SCALE), s, g, eta)`` over the 16 corners of each point's
    cell; every coordinate clamped to the table's range (``g`` beyond 0.9 and ``eta`` beyond
    1.6 take the border's values)."""
    g_t = g if isinstance(g, torch.Tensor) else torch.as_tensor(g)
    eta_t = eta if isinstance(eta, torch.Tensor) else torch.as_tensor(eta)
    if g_t.numel() == 1 and eta_t.numel() == 1:
        return _log_ratio_one_medium(rho, s, g_t.reshape(()), eta_t.reshape(()))
    rho, s, g, eta = torch.broadcast_tensors(rho, s, g, eta)
    T = mc_table(rho.dtype, str(rho.device))
    q = T["q"]
    n_g, n_e, n_s, n_u = q.shape
    axes = [_axis(g, T["g"]), _axis(eta, T["eta"]), _axis(s, T["s"]),
            _axis(torch.log1p(rho / T["rho_scale"]), T["u"])]
    strides = (n_e * n_s * n_u, n_s * n_u, n_u, 1)
    flat = q.reshape(-1)
    out = torch.zeros_like(rho)
    for corner in range(16):
        idx = torch.zeros_like(axes[0][0])
        w = torch.ones_like(rho)
        for d, ((i0, f), st) in enumerate(zip(axes, strides, strict=True)):
            hi = (corner >> d) & 1
            idx = idx + (i0 + hi) * st
            w = w * (f if hi else 1.0 - f)
        out = out + w * flat[idx]
    return out


def _log_ratio_one_medium(rho, s, g, eta) -> torch.Tensor:
    """:func:`mc_log_ratio` for one ``(g, eta)`` (the model's case: global values), the same
    multilinear interpolant in fewer operations: the table sliced to ``(s, u)`` at ``(g, eta)``,
    then sampled bilinearly by ``grid_sample`` with ``s`` as its piecewise-linear node
    coordinate (the ``s`` nodes are not uniform; the ``u`` nodes are)."""
    rho, s = torch.broadcast_tensors(rho, s)
    dt = rho.dtype
    T = mc_table(dt, str(rho.device))
    q, s_nodes, u_nodes = T["q"], T["s"], T["u"]
    n_s = q.shape[2]
    (ig, fg), (ie, fe) = _axis(g.to(dt), T["g"]), _axis(eta.to(dt), T["eta"])
    q2 = ((1 - fg) * ((1 - fe) * q[ig, ie] + fe * q[ig, ie + 1])
          + fg * ((1 - fe) * q[ig + 1, ie] + fe * q[ig + 1, ie + 1]))  # (n_s, n_u)
    i0, f = _axis(s, s_nodes)
    ys = 2.0 * (i0.to(dt) + f) / (n_s - 1) - 1.0
    u = torch.log1p(rho / T["rho_scale"])
    xu = 2.0 * (u - u_nodes[0]) / (u_nodes[-1] - u_nodes[0]) - 1.0
    grid = torch.stack([xu.reshape(-1), ys.reshape(-1)], -1).reshape(1, 1, -1, 2)
    val = torch.nn.functional.grid_sample(q2[None, None], grid, mode="bilinear",
                                          padding_mode="border", align_corners=True)
    return val.reshape(rho.shape)


def mc_rd(r, sigma_a, sigma_s_prime, eta, g, fresnel: str = "polynomial") -> torch.Tensor:
    """The Monte Carlo profile (1) ``R_d(r)`` [mm^-2 per unit flux entering] of a half-space
    with HG anisotropy ``g``: robin times the tabulated transport correction. Elementwise;
    broadcasts; keeps the input dtype and device; differentiable in every argument.

    Args:
        r: distances [mm]. sigma_a, sigma_s_prime: coefficients [mm^-1] (> 0).
        eta: relative index of refraction. g: HG anisotropy (the table spans 0 to 0.9).
        fresnel: as in :func:`torchsss.physics.robin.robin_rd`.
    """
    from torchsss.physics.robin import robin_rd

    R_rob = robin_rd(r, sigma_a, sigma_s_prime, eta, fresnel=fresnel)
    dt, dev = R_rob.dtype, R_rob.device

    def t(x):
        return x.to(dt) if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dt,
                                                                                device=dev)

    sa, ssp = t(sigma_a), t(sigma_s_prime)
    sigma_t = sa + ssp
    s = torch.sqrt(3.0 * sa / sigma_t + torch.finfo(dt).tiny)
    return R_rob * torch.exp(mc_log_ratio(t(r) * sigma_t, s, t(g), t(eta)))


def mc_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, g, nodes: int = 8,
                  fresnel: str = "polynomial") -> torch.Tensor:
    """Average of the Monte Carlo profile :func:`mc_rd` (HG anisotropy ``g``) over the annuli
    ``[r_lo, r_hi)`` [mm^-2], as :func:`torchsss.physics.robin.robin_rd_annulus`."""
    from torchsss.physics.robin import annulus_average

    def rd(r, sa, sp, et, fresnel):  # g gains the quadrature axis as the coefficients do
        return mc_rd(r, sa, sp, et, torch.as_tensor(g, dtype=r.dtype, device=r.device)[..., None],
                     fresnel=fresnel)

    return annulus_average(rd, r_lo, r_hi, sigma_a, sigma_s_prime, eta, nodes, fresnel)

"""The exact diffusion profile of a homogeneous half-space with the Robin boundary.

For ``-D lap(phi) + sigma_a phi = delta(x - (0, 0, z0))`` in ``z > 0`` with the partial-current
(Robin) boundary ``phi - 2 A D dphi/dz = 0`` at ``z = 0``, the order-0 Hankel transform gives, with
``mu(k) = sqrt(k^2 + sigma_a / D)``, the exitance ``M = phi(r, 0) / (2 A)``:

    M(r) = 1 / (2 pi) int_0^inf k J0(k r) e^{-mu z0} / (1 + 2 A D mu) dk      [mm^-2 per W]   (1)

whose total is ``e^{-sigma_tr z0} / (1 + 2 A D sigma_tr)``. This is the profile that a
finite-volume diffusion solver converges to (DESIGN.md, "measured facts"); the classical dipole
(Jensen et al. 2001) approximates the boundary by an extrapolated one and an image source and is
about 2x too high at r = 0 and 22% low at r = 2 mm for marble.

Two forms live here:

- the reference, (1) by Gauss-Legendre quadrature in numpy (``robin_halfspace_exitance``), slow
  and accurate to ~1e-10 relative where ``M`` is not vanishingly small;
- ``robin_rd``, differentiable torch: the classical dipole times a tabulated smooth correction,

      R_robin(r) = R_dipole(r) exp(q(r sigma_t', sigma_tr / sigma_t', A))                  (2)

  with ``q`` the log ratio on a dimensionless grid (with ``sigma_t' = 1`` the profile depends on
  ``rho = r sigma_t'``, ``s = sigma_tr / sigma_t' = sqrt(3 (1 - alpha'))`` and ``A`` only, and
  ``M(r) = sigma_t'^2 m(rho; s, A)``), interpolated trilinearly in
  ``(log1p(rho / RHO_SCALE), s, A)``. The dipole carries the exponential decay and the
  ``sigma_a``/``sigma_s'`` dependence exactly, so the interpolated part is smooth and O(1); beyond
  the table's ``rho`` range (or where ``M`` underflows the quadrature) the ratio is held at its
  last value, which is its far-field limit. The table ships as ``tables/robin_q.npz``;
  ``scripts/make_robin_table.py`` regenerates it and states its accuracy.

Imports only ``torchsss._checks`` and ``torchsss.physics`` (optics, dipole).

References:
    Haskell et al. 1994, JOSA A 11(10), eqs. 11-13 (the same boundary problem, in cylindrical
    coordinates; here solved by the Hankel transform and quadrature).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch
from scipy.special import j0, roots_laguerre, roots_legendre

from torchsss._checks import TorchSSSValueError

__all__ = [
    "robin_halfspace_exitance",
    "robin_halfspace_fluence",
    "robin_halfspace_total",
    "robin_rd",
    "robin_table",
    "robin_rd_annulus",
    "annulus_average",
    "build_robin_table",
    "TABLE_PATH",
]

TABLE_PATH = Path(__file__).with_name("tables") / "robin_q.npz"
# rho = r sigma_t' grid: uniform in log1p(rho / RHO_SCALE), so the near field (rho < 1, where the
# boundary matters most) is sampled finely.
RHO_SCALE = 0.05


def _medium(fn: str, sigma_a, sigma_s_prime, A) -> tuple[float, float]:
    """Check the medium (each > 0 and finite) and return ``(sigma_t', D)``."""
    for name, v in (("sigma_a", sigma_a), ("sigma_s_prime", sigma_s_prime), ("A", A)):
        if not (np.isfinite(v) and v > 0):
            raise TorchSSSValueError(f"{fn}(): {name} must be > 0; got {v}")
    sigma_t = sigma_a + sigma_s_prime
    return sigma_t, 1.0 / (3.0 * sigma_t)


def robin_halfspace_exitance(r, sigma_a: float, sigma_s_prime: float, A: float,
                             z0: float | None = None, nodes: int = 24,
                             decay: float = 45.0) -> np.ndarray:
    """Exact exitance (1) of the Robin-boundary half-space for a unit point source at depth ``z0``.

    Args:
        r: radial distances [mm], any shape (float64 result of the same shape).
        sigma_a, sigma_s_prime: coefficients [mm^-1].
        A: boundary factor (1 + F_dr) / (1 - F_dr).
        z0: source depth [mm]; default one reduced mean free path ``1 / sigma_t'``.
        nodes: Gauss-Legendre nodes per panel; panels are at most a quarter period of
            ``J0(k r_max)`` wide (``r_max`` per group of 64 radii) and at most ``0.25 / z0``.
        decay: the integral is truncated where ``e^{-k z0} = e^{-decay}``.

    Returns:
        ``M(r)`` [mm^-2 per unit source power].
    """
    sigma_t, D = _medium("robin_halfspace_exitance", sigma_a, sigma_s_prime, A)
    fn = "robin_halfspace_exitance"
    z0 = 1.0 / sigma_t if z0 is None else float(z0)
    if not (np.isfinite(z0) and z0 > 0):
        raise TorchSSSValueError(f"{fn}(): z0 must be > 0; got {z0}")
    r = np.asarray(r, dtype=np.float64)
    flat = np.abs(r.ravel())
    order = np.argsort(flat)
    k_max = decay / z0
    x, w = roots_legendre(nodes)
    out = np.empty(flat.shape)
    for s in range(0, flat.size, 64):
        idx = order[s:s + 64]
        rmax = max(float(flat[idx].max()), 1e-9)
        width = min(0.5 * np.pi / rmax, 0.25 / z0)
        n_panels = int(np.ceil(k_max / width))
        edges = np.linspace(0.0, k_max, n_panels + 1)
        half = 0.5 * (edges[1:] - edges[:-1])
        mid = 0.5 * (edges[1:] + edges[:-1])
        k = (mid[:, None] + half[:, None] * x[None, :]).ravel()
        wk = (half[:, None] * w[None, :]).ravel()
        mu = np.sqrt(k * k + sigma_a / D)
        # transformed exitance M_hat(k) = e^{-mu z0} / (1 + 2 A D mu), times k dk / (2 pi)
        g = wk * k * np.exp(-mu * z0) / (1.0 + 2.0 * A * D * mu) / (2.0 * np.pi)
        out[idx] = j0(np.outer(flat[idx], k)) @ g
    return out.reshape(r.shape)


def robin_halfspace_fluence(rho, z, sigma_a: float, sigma_s_prime: float, A: float,
                            z0: float | None = None, nodes: int = 32):
    """Fluence of the Robin-boundary half-space in the volume, and its gradient.

    The Green's function of ``-D lap(phi) + sigma_a phi = delta(x - (0, 0, z0))`` in ``z > 0``
    with ``phi - l dphi/dz = 0`` at ``z = 0``, ``l = 2 A D``, by images: the source, its mirror
    image at ``-z0`` with the same sign, and a negative line of images beyond the mirror with
    density ``(2 / l) e^{-s / l}``::

        phi(rho, z) = G(R_-) + G(R_+) - 2 int_0^inf e^{-u} G(R_u) du                      (3)
        G(R) = e^{-sigma_tr R} / (4 pi D R)

    ``R_-^2 = rho^2 + (z - z0)^2``, ``R_+^2 = rho^2 + (z + z0)^2``, ``R_u^2 = rho^2 + (z + z0 +
    l u)^2``. The line integral is taken by Gauss-Laguerre quadrature on a logarithmic split
    (``u < 1`` by Gauss-Legendre in ``log``-spaced panels, the tail by Laguerre), accurate to
    ~1e-6 relative. On the boundary ``phi(rho, 0) / (2 A)`` is the exitance (1).

    Args:
        rho: lateral distance from the source's axis [mm]; z: depth below the boundary [mm]
            (``>= 0``); any broadcastable shapes.
        sigma_a, sigma_s_prime, A: the medium [mm^-1] and boundary factor.
        z0: source depth [mm], default ``1 / sigma_t'``.
        nodes: quadrature nodes per panel.

    Returns:
        ``(phi, dphi_drho, dphi_dz)`` float64 arrays [W mm^-2 per W, and per mm]; singular
        (inf) at the source itself.
    """
    sigma_t, D = _medium("robin_halfspace_fluence", sigma_a, sigma_s_prime, A)
    sigma_tr = np.sqrt(sigma_a / D)
    z0 = 1.0 / sigma_t if z0 is None else float(z0)
    ell = 2.0 * A * D
    rho, z = np.broadcast_arrays(np.asarray(rho, np.float64), np.asarray(z, np.float64))

    def point(zz):
        """G, dG/drho, dG/dz for a source on the axis at height -zz relative to z (zz = z - zs)."""
        R = np.sqrt(rho * rho + zz * zz)
        G = np.exp(-sigma_tr * R) / (4.0 * np.pi * D * R)
        dG = -G * (sigma_tr + 1.0 / R) / R  # (dG/dR) / R
        return G, dG * rho, dG * zz

    phi, dr, dz = (a + b for a, b in zip(point(z - z0), point(z + z0), strict=True))
    # line of images: 2 int_0^inf e^{-u} G(z + z0 + l u) du; the near part u in [0, 1] on
    # geometric panels (the integrand varies on the scale (z + z0) / l there), the tail by Laguerre
    x, w = roots_legendre(nodes)
    edges = np.concatenate([[0.0], np.geomspace(1e-4, 1.0, 9)])
    us, ws = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        us.append(0.5 * (hi - lo) * x + 0.5 * (hi + lo))
        ws.append(0.5 * (hi - lo) * w * np.exp(-us[-1]))
    xl, wl = roots_laguerre(nodes)
    us.append(1.0 + xl)
    ws.append(wl * np.exp(-1.0))
    for u, wu in zip(np.concatenate(us), np.concatenate(ws), strict=True):
        G, gr, gz = point(z + z0 + ell * u)
        phi = phi - 2.0 * wu * G
        dr = dr - 2.0 * wu * gr
        dz = dz - 2.0 * wu * gz
    return np.asarray(phi), np.asarray(dr), np.asarray(dz)


def robin_halfspace_total(sigma_a: float, sigma_s_prime: float, A: float,
                          z0: float | None = None) -> float:
    """Total exitant fraction ``int M(r) 2 pi r dr = e^{-sigma_tr z0} / (1 + 2 A D sigma_tr)``."""
    sigma_t = sigma_a + sigma_s_prime
    D = 1.0 / (3.0 * sigma_t)
    z0 = 1.0 / sigma_t if z0 is None else float(z0)
    sigma_tr = np.sqrt(sigma_a / D)
    return float(np.exp(-sigma_tr * z0) / (1.0 + 2.0 * A * D * sigma_tr))


def _dipole_dimensionless(rho: np.ndarray, s: float, A: float) -> np.ndarray:
    """Classical dipole at ``sigma_t' = 1`` (``z_r = 1``, ``D = 1/3``, ``sigma_tr = s``)."""
    alpha_prime = 1.0 - s * s / 3.0
    z_r, z_v = 1.0, 1.0 + 4.0 * A / 3.0
    d_r, d_v = np.sqrt(rho * rho + z_r * z_r), np.sqrt(rho * rho + z_v * z_v)
    return alpha_prime / (4 * np.pi) * (z_r * (1 + s * d_r) * np.exp(-s * d_r) / d_r**3
                                        + z_v * (1 + s * d_v) * np.exp(-s * d_v) / d_v**3)


def build_robin_table(n_rho: int = 112, rho_max: float = 400.0, s_max: float = 1.2,
                      n_s: int = 49, A_range=(1.0, 6.0), n_A: int = 11,
                      floor: float = 1e-13, progress=None) -> dict:
    """Tabulate ``q = log(M_robin / M_dipole)`` (2) on the dimensionless grid.

    Where the dipole falls below ``floor`` times its value at ``rho = 0`` the quadrature of (1)
    is no longer accurate (cancellation), and ``q`` is held at the last accurate value.

    Returns:
        ``{"u": (n_rho,), "s": (n_s,), "A": (n_A,), "q": (n_rho, n_s, n_A), "rho_scale"}``;
        ``s`` is uniform on ``[0, s_max]`` (``s = 0``, no absorption, is evaluated at 1e-4).
    """
    u = np.linspace(0.0, np.log1p(rho_max / RHO_SCALE), n_rho)
    rho = RHO_SCALE * np.expm1(u)
    s_grid = np.linspace(0.0, s_max, n_s)
    A_grid = np.linspace(A_range[0], A_range[1], n_A)
    q = np.empty((n_rho, n_s, n_A))
    for i, s_i in enumerate(s_grid):
        s = max(float(s_i), 1e-4)
        for j, A in enumerate(A_grid):
            dip = _dipole_dimensionless(rho, s, A)
            ok = dip >= floor * dip[0]
            m = robin_halfspace_exitance(rho[ok], s * s / 3.0, 1.0 - s * s / 3.0, float(A))
            qq = np.log(m / dip[ok])
            q[:, i, j] = np.concatenate([qq, np.full(int((~ok).sum()), qq[-1])])
        if progress is not None:
            progress(i + 1, n_s)
    return {"u": u, "s": s_grid, "A": A_grid, "q": q, "rho_scale": np.float64(RHO_SCALE)}


@functools.lru_cache(maxsize=8)
def robin_table(dtype: torch.dtype = torch.float64, device: str = "cpu") -> dict:
    """The shipped table as tensors: ``u``, ``s``, ``A`` axes and ``q`` (cached)."""
    if not TABLE_PATH.is_file():
        raise FileNotFoundError(
            f"robin_table(): the Robin profile table {TABLE_PATH} is missing; regenerate it with "
            "`python scripts/make_robin_table.py`"
        )
    with np.load(TABLE_PATH) as z:
        return {k: torch.as_tensor(np.asarray(z[k]), dtype=dtype, device=device)
                for k in ("u", "s", "A", "q", "rho_scale")}


def robin_log_ratio(rho, s, A) -> torch.Tensor:
    """``q(rho, s, A) = log(M_robin / M_dipole)`` interpolated in the table (2); broadcasts.

    ``A`` is one value in practice (a global ``eta``), so the table is first interpolated
    linearly along ``A`` to a small ``(n_rho, n_s)`` slice (per distinct ``A``), then sampled
    bilinearly in ``(log1p(rho / RHO_SCALE), s)`` by ``grid_sample`` (one fused op: no per-corner
    index tensors, so memory stays at the size of the output). Coordinates beyond the grid are
    clamped to its border (the ratio's far-field limit; ``s`` and ``A`` beyond the table).
    """
    rho, s, A = torch.broadcast_tensors(rho, s, A)
    T = robin_table(rho.dtype, str(rho.device))
    q, u, sg, Ag = T["q"], T["u"], T["s"], T["A"]
    u_x = torch.log1p(rho / T["rho_scale"])
    # grid_sample coordinates in [-1, 1] (align_corners=True maps them onto the end knots)
    gy = 2.0 * (u_x - u[0]) / (u[-1] - u[0]) - 1.0
    gx = 2.0 * (s - sg[0]) / (sg[-1] - sg[0]) - 1.0
    A_vals = torch.unique(A.detach())
    out = torch.empty_like(u_x)
    for a in A_vals:
        sel = A.detach() == a
        a_t = A[sel].reshape(-1)[:1].reshape(())  # keeps the graph to eta
        n = Ag.shape[0]
        tA = torch.clamp((a_t - Ag[0]) / (Ag[-1] - Ag[0]) * (n - 1), 0.0, n - 1.0)
        i0 = int(torch.clamp(torch.floor(tA.detach()), max=n - 2))
        f = tA - i0
        q2 = q[:, :, i0] * (1 - f) + q[:, :, i0 + 1] * f  # (n_rho, n_s)
        grid = torch.stack([gx[sel], gy[sel]], -1).reshape(1, 1, -1, 2)
        val = torch.nn.functional.grid_sample(q2[None, None], grid, mode="bilinear",
                                              padding_mode="border", align_corners=True)
        out = out.masked_scatter(sel, val.reshape(-1)) if len(A_vals) > 1 else val.reshape(
            u_x.shape)
    return out


def robin_rd(r, sigma_a, sigma_s_prime, eta, fresnel: str = "polynomial") -> torch.Tensor:
    """Exact Robin-boundary half-space profile ``R_d(r)`` [mm^-2 per unit flux entering].

    The source sits one reduced mean free path ``1 / sigma_t'`` deep, as in the dipole; ``A``
    comes from :func:`torchsss.physics.optics.boundary_factor_A` with ``fresnel``. Evaluated as
    (2): the classical dipole times the tabulated log ratio, so it is differentiable in ``r``,
    ``sigma_a``, ``sigma_s'`` and ``eta`` (the ratio's part of the gradient is that of the
    trilinear interpolant). Elementwise; broadcasts; keeps the input dtype and device.

    Args:
        r: distances [mm].
        sigma_a, sigma_s_prime: coefficients [mm^-1] (> 0).
        eta: relative index of refraction.
        fresnel: ``"polynomial"`` or ``"exact"`` F_dr (the table is indexed by ``A`` itself).
    """
    from torchsss.physics.dipole import dipole_rd
    from torchsss.physics.optics import boundary_factor_A

    R_dip = dipole_rd(r, sigma_a, sigma_s_prime, eta, fresnel=fresnel)
    dt, dev = R_dip.dtype, R_dip.device

    def t(x):
        return x.to(dt) if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dt,
                                                                                device=dev)

    r_, sa, ssp = t(r), t(sigma_a), t(sigma_s_prime)
    sigma_t = sa + ssp
    # s = sigma_tr / sigma_t' = sqrt(3 sigma_a / sigma_t')
    s = torch.sqrt(3.0 * sa / sigma_t + torch.finfo(dt).tiny)
    A = boundary_factor_A(t(eta), method=fresnel)
    return R_dip * torch.exp(robin_log_ratio(r_ * sigma_t, s, A))


def robin_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, nodes: int = 8,
                     fresnel: str = "polynomial") -> torch.Tensor:
    """Average of :func:`torchsss.physics.robin.robin_rd` over the annuli ``[r_lo, r_hi)`` [mm^-2].

    Gauss-Legendre quadrature in ``r`` with ``nodes`` nodes per annulus and the weight ``2 pi r``,
    with the dipole's exact average as control variate (:func:`annulus_average`).
    Differentiable in all arguments; broadcasts; float64 in, float64 out.

    Args:
        r_lo, r_hi: inner and outer radii [mm], ``0 <= r_lo < r_hi < inf``, broadcastable.
        sigma_a, sigma_s_prime: coefficients [mm^-1] (> 0), eta: index of the medium.
        nodes: Gauss-Legendre nodes per annulus.

    Returns:
        The annulus averages, of the broadcast shape of the arguments.
    """
    return annulus_average(robin_rd, r_lo, r_hi, sigma_a, sigma_s_prime, eta, nodes, fresnel)


def annulus_average(rd, r_lo, r_hi, sigma_a, sigma_s_prime, eta, nodes, fresnel) -> torch.Tensor:
    """Annulus averages of the point profile ``rd(r, sigma_a, sigma_s', eta, fresnel=)`` over
    ``[r_lo, r_hi)`` [mm^-2]: Gauss-Legendre in ``r`` (``nodes`` per annulus, weight ``2 pi r``)
    with the dipole's exact average as control variate, the ratio ``rd / R_dipole`` being smooth
    and O(1) so the two sums' quadrature errors cancel to first order::

        <R> = <R_dipole>_exact * sum_k w_k r_k R(r_k) / sum_k w_k r_k R_dipole(r_k)
    """
    from torchsss.physics.dipole import dipole_rd, dipole_rd_annulus

    exact = dipole_rd_annulus(r_lo, r_hi, sigma_a, sigma_s_prime, eta, model="dipole",
                              fresnel=fresnel)
    dt, dev = exact.dtype, exact.device

    def t(v):
        return torch.as_tensor(v, dtype=dt, device=dev)[..., None]

    x, w = roots_legendre(int(nodes))
    x = torch.as_tensor(0.5 * (x + 1.0), dtype=dt, device=dev)
    w = torch.as_tensor(0.5 * w, dtype=dt, device=dev)
    lo, hi = t(r_lo), t(r_hi)
    # nodes r_k in each annulus; the common factor 2 pi (r_hi - r_lo) cancels in the ratio (1)
    r = lo + (hi - lo) * x
    sa, sp, et = t(sigma_a), t(sigma_s_prime), t(eta)
    wr = w * r
    num = (wr * rd(r, sa, sp, et, fresnel=fresnel)).sum(-1)
    den = (wr * dipole_rd(r, sa, sp, et, fresnel=fresnel)).sum(-1)
    return exact * num / den

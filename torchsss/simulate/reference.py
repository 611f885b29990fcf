"""The exact solution the voxel solver is verified against: a point source in a homogeneous
half-space with the Robin boundary, by Hankel transform.

For ``-D lap(phi) + sigma_a phi = delta(x - (0, 0, z0))`` in ``z > 0`` with
``phi - 2 A D dphi/dz = 0`` at ``z = 0``, the radial Hankel transform (order 0) gives, with
``mu(k) = sqrt(k^2 + sigma_a / D)``,

    Phi(k, z) = [e^{-mu |z - z0|} + R e^{-mu (z + z0)}] / (2 D mu),
    R = (2 A D mu - 1) / (2 A D mu + 1)

and the exitance ``M = phi(r, 0) / (2 A)``:

    M(r) = 1 / (2 pi) * int_0^inf k J0(k r) e^{-mu z0} / (1 + 2 A D mu) dk      [mm^-2 per W]

whose total is ``M_hat(0) = e^{-sigma_tr z0} / (1 + 2 A D sigma_tr)``. The dipole (Jensen 2001)
approximates this boundary by an extrapolated one and an image source; it is not this solution.

References:
    Haskell et al. 1994, JOSA A 11(10), eqs. 11-13 (the same boundary problem, in cylindrical
    coordinates; here solved by the Hankel transform and quadrature).
"""

from __future__ import annotations

import numpy as np
from scipy.special import j0, roots_legendre

from torchsss._checks import TorchSSSValueError


def robin_halfspace_exitance(r, sigma_a: float, sigma_s_prime: float, A: float,
                             z0: float | None = None, nodes: int = 24,
                             decay: float = 45.0) -> np.ndarray:
    """Exact exitance of the Robin-boundary half-space for a unit point source at depth ``z0``.

    Args:
        r: radial distances [mm], any shape (float64 result of the same shape).
        sigma_a, sigma_s_prime: coefficients [mm^-1].
        A: boundary factor (1 + F_dr) / (1 - F_dr).
        z0: source depth [mm]; default one reduced mean free path ``1 / sigma_t'``.
        nodes: Gauss-Legendre nodes per panel; panels are at most a quarter period of J0(k r_max)
            wide and at most ``0.25 / z0``.
        decay: the integral is truncated where ``e^{-k z0} = e^{-decay}``.

    Returns:
        ``M(r)`` [mm^-2 per unit source power].
    """
    fn = "robin_halfspace_exitance"
    for name, v in (("sigma_a", sigma_a), ("sigma_s_prime", sigma_s_prime), ("A", A)):
        if not (np.isfinite(v) and v > 0):
            raise TorchSSSValueError(f"{fn}(): {name} must be > 0; got {v}")
    sigma_t = sigma_a + sigma_s_prime
    D = 1.0 / (3.0 * sigma_t)
    z0 = 1.0 / sigma_t if z0 is None else float(z0)
    if not (np.isfinite(z0) and z0 > 0):
        raise TorchSSSValueError(f"{fn}(): z0 must be > 0; got {z0}")
    r = np.asarray(r, dtype=np.float64)
    flat = np.abs(r.ravel())
    k_max = decay / z0
    rmax = max(float(flat.max(initial=0.0)), 1e-9)
    width = min(0.5 * np.pi / rmax, 0.25 / z0)
    n_panels = int(np.ceil(k_max / width))
    x, w = roots_legendre(nodes)
    edges = np.linspace(0.0, k_max, n_panels + 1)
    half = 0.5 * (edges[1:] - edges[:-1])
    mid = 0.5 * (edges[1:] + edges[:-1])
    k = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    wk = (half[:, None] * w[None, :]).ravel()
    mu = np.sqrt(k * k + sigma_a / D)
    # transformed exitance M_hat(k) = e^{-mu z0} / (1 + 2 A D mu), times k dk / (2 pi)
    g = wk * k * np.exp(-mu * z0) / (1.0 + 2.0 * A * D * mu) / (2.0 * np.pi)
    out = np.empty(flat.shape)
    for s in range(0, flat.size, 64):
        out[s:s + 64] = j0(np.outer(flat[s:s + 64], k)) @ g
    return out.reshape(r.shape)


def robin_halfspace_total(sigma_a: float, sigma_s_prime: float, A: float,
                          z0: float | None = None) -> float:
    """Total exitant fraction ``int M(r) 2 pi r dr = e^{-sigma_tr z0} / (1 + 2 A D sigma_tr)``."""
    sigma_t = sigma_a + sigma_s_prime
    D = 1.0 / (3.0 * sigma_t)
    z0 = 1.0 / sigma_t if z0 is None else float(z0)
    sigma_tr = np.sqrt(sigma_a / D)
    return float(np.exp(-sigma_tr * z0) / (1.0 + 2.0 * A * D * sigma_tr))


__all__ = ["robin_halfspace_exitance", "robin_halfspace_total"]

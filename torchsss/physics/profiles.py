"""One interface for the radial diffusion profiles ``R_d(r; sigma_a, sigma_s', eta)``.

Every profile here is a function ``(r, sigma_a, sigma_s_prime, eta) -> R_d`` [mm^-2 per unit
flux entering], elementwise, broadcasting and differentiable in all four arguments:

=================  ==========================================================================
``robin``          the exact half-space solution of the diffusion equation with the Robin
                   boundary (:mod:`torchsss.physics.robin`; table accurate to 0.7 %): what a
                   diffusion solver converges to, the default prior
``dipole``         the classical dipole (Jensen et al. 2001): 2x high at r = 0, 22 % low at
                   2 mm for marble against ``robin``
``better-dipole``  d'Eon 2012
``mc``             real transport: ``robin`` times the Monte Carlo table's correction
                   (:mod:`torchsss.physics.mc_profile`), for an HG anisotropy ``g``:
                   ``"mc"`` takes ``MC_DEFAULT_G``, ``"mc:0.9"`` names it (0 to 0.9)
=================  ==========================================================================

Imports only ``torchsss._checks`` and the other physics modules.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError

__all__ = ["PROFILES", "MC_DEFAULT_G", "profile_rd", "parse_profile", "energy_radius",
           "energy_beyond"]

PROFILES = ("robin", "dipole", "better-dipole", "mc")
# the anisotropy "mc" assumes when none is named: forward scattering typical of the translucent
# solids and tissues measured in the literature (g 0.7-0.9); only the near field (within about
# one transport mean free path) depends on it
MC_DEFAULT_G = 0.8


def parse_profile(name: str, fn: str = "profile_rd") -> tuple[str, float | None]:
    """``(base, g)`` of a profile name: one of ``PROFILES``, or ``"mc:G"`` (``g`` = G in
    [0, 0.9]); ``g`` is ``None`` for the diffusion profiles."""
    if isinstance(name, str) and name.startswith("mc:"):
        try:
            g = float(name[3:])
        except ValueError:
            g = math.nan
        if not (0.0 <= g <= 0.9):
            raise TorchSSSValueError(f"{fn}(): profile 'mc:G' needs G in [0, 0.9] (the HG "
                                     f"anisotropy of the Monte Carlo table); got {name!r}")
        return "mc", g
    if not isinstance(name, str) or name not in PROFILES:
        raise TorchSSSValueError(f"{fn}(): profile must be one of {list(PROFILES)} or 'mc:G' "
                                 f"(G the HG anisotropy in [0, 0.9]); got {name!r}")
    return name, (MC_DEFAULT_G if name == "mc" else None)


def profile_rd(name: str):
    """The ``R_d`` function ``(r, sigma_a, sigma_s', eta)`` of the profile ``name`` (one of
    ``PROFILES`` or ``"mc:G"``)."""
    name, g = parse_profile(name)
    if name == "mc":
        from torchsss.physics.mc_profile import mc_rd

        def rd(r, sigma_a, sigma_s_prime, eta, fresnel: str = "polynomial"):
            return mc_rd(r, sigma_a, sigma_s_prime, eta, g, fresnel=fresnel)

        return rd
    if name == "robin":
        from torchsss.physics.robin import robin_rd

        return robin_rd
    from torchsss.physics.dipole import better_dipole_rd, dipole_rd

    return dipole_rd if name == "dipole" else better_dipole_rd



def _tail_share(rd, a: float, s: float, e: torch.Tensor, extra=()) -> tuple:
    """``(r, 1 - E(r) / E(inf), R_d(r))`` of one channel on 20,000 log-spaced radii from
    ``1e-4 / sigma_t'`` to ``1e4 / sigma_tr`` (plus ``extra`` radii), trapezoids of
    ``R_d(r) 2 pi r``."""
    st = a + s
    s_tr = math.sqrt(3.0 * a * st)
    grid = np.logspace(math.log10(1e-4 / st), math.log10(1e4 / s_tr), 20000)
    r = torch.as_tensor(np.unique(np.concatenate([[0.0], grid, np.asarray(extra, float)])))
    v = rd(r, torch.tensor(a, dtype=torch.float64), torch.tensor(s, dtype=torch.float64), e)
    cum = torch.cat([r.new_zeros(1), torch.cumulative_trapezoid(v * 2 * math.pi * r, r)])
    return r, 1.0 - cum / cum[-1], v


def _channels(fn: str, sigma_a, sigma_s_prime):
    sa = torch.as_tensor(sigma_a, dtype=torch.float64).reshape(-1)
    ss = torch.as_tensor(sigma_s_prime, dtype=torch.float64).reshape(-1)
    if sa.shape != ss.shape or not bool(((sa > 0) & (ss > 0)).all()):
        raise TorchSSSValueError(f"{fn}(): sigma_a and sigma_s_prime must be positive and of "
                                 f"one shape; got {sa.tolist()} and {ss.tolist()}")
    return list(zip(sa.tolist(), ss.tolist(), strict=True))


def energy_radius(name: str, sigma_a, sigma_s_prime, eta: float, fraction: float
                  ) -> tuple[float, float]:
    """The radius beyond which the profile carries at most ``fraction`` of its energy.

    The energy within ``R`` is ``E(R) = int_0^R R_d(r) 2 pi r dr`` (the diffuse reflectance of a
    unit flux entering, collected within ``R``); returns ``(R, R_d(R) / R_d(0))`` [mm, -] for the
    smallest ``R`` with ``1 - E(R) / E(inf) <= fraction``, over every channel of ``sigma_a``,
    ``sigma_s_prime`` (``(C,)`` [mm^-1]; the largest ``R`` and its ratio). Trapezoids on 20,000
    log-spaced radii from ``1e-4 / sigma_t'`` to ``1e4`` transport lengths ``1 / sigma_tr``: the
    dipole's closed form ``E(R)`` is matched to 1e-6 (tests/test_profiles_energy.py). This bounds
    the global term's pair pattern (``build_transfer(far_energy=...)``).
    """
    fn = "energy_radius"
    if not (isinstance(fraction, (int, float)) and 0.0 < float(fraction) < 1.0):
        raise TorchSSSValueError(f"{fn}(): fraction must lie in (0, 1); got {fraction!r}")
    rd, e = profile_rd(name), torch.tensor(float(eta), dtype=torch.float64)
    best = (0.0, 1.0)
    for a, s in _channels(fn, sigma_a, sigma_s_prime):
        r, tail, v = _tail_share(rd, a, s, e)
        i = int(torch.nonzero(tail <= float(fraction))[0])
        if float(r[i]) > best[0]:
            best = (float(r[i]), float(v[i] / v[0]))
    return best


def energy_beyond(name: str, sigma_a, sigma_s_prime, eta: float, radius: float) -> float:
    """The share ``1 - E(R) / E(inf)`` of the profile's energy beyond ``radius`` [mm], the
    largest over the channels (the inverse of :func:`energy_radius`)."""
    rd, e = profile_rd(name), torch.tensor(float(eta), dtype=torch.float64)
    out = 0.0
    for a, s in _channels("energy_beyond", sigma_a, sigma_s_prime):
        r, tail, _ = _tail_share(rd, a, s, e, extra=[float(radius)])
        out = max(out, float(tail[int(torch.searchsorted(r, torch.tensor(float(radius),
                                                                          dtype=r.dtype)))]))
    return out

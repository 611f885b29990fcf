"""Monte Carlo reference for a pencil beam entering a homogeneous medium (MCML physics).

Photon transport as in MCML (Wang, Jacques and Zheng 1995), vectorized over photons in torch:

- a semi-infinite half-space ``z > 0`` (:func:`simulate_halfspace`) or a slab ``0 < z < d``
  (:func:`simulate_slab`); the outside has index 1 on both sides, the medium index ``eta``;
- a pencil beam at the origin, at normal or oblique incidence (polar angle ``theta`` in the
  ``x z`` plane); the specular reflection at entry is removed and reported as ``R_specular``,
  the refracted photon enters with weight 1, and every tally is per photon *entering*;
- free paths ``-ln(xi) / sigma_t``; at each interaction the weight ``w (1 - albedo)`` is deposited
  (absorbed) and the photon scatters by Henyey-Greenstein with anisotropy ``g``; below a weight of
  ``roulette_threshold`` it survives the roulette with probability ``roulette_chance``
  (weight divided by it) or dies;
- at every boundary hit the exact unpolarized Fresnel reflectance from inside (``eta`` -> 1)
  decides between internal reflection and escape (total internal reflection beyond the critical
  angle).

The exponential free path is memoryless, so a photon reflected at a boundary draws a fresh free
path instead of carrying MCML's remaining step; both give the same distribution of paths.

Implementation: a fixed pool of photon slots (``pool_size``) runs in lockstep, ``events_per_call``
events per slot per kernel call. A slot whose photon died (escaped or lost the roulette) launches
its next photon at the next event step, until its quota is used, so the pool stays full without
compaction; when fewer than half the slots still have work, the pool is compacted. Memory is
bounded by the pool (about 100 bytes per slot) whatever the photon count. Eager runs draw their
uniforms in bulk (four per slot per event) with ``torch.rand`` from a seeded ``torch.Generator`` on
the device of the run; compiled runs draw two int32 keys per call from that generator and hash
(slot, draw) counters into 24-bit uniforms inside the fused kernel. Either way a run is
reproducible on one device. Slots are assigned round-robin to ``n_batches``
independent batches; every tally is accumulated per batch in float64 and its standard error is
the spread of the batch means.

References:
    L. Wang, S. L. Jacques, L. Zheng, "MCML - Monte Carlo modeling of light transport in
    multi-layered tissues", Comput. Methods Programs Biomed. 47 (1995) 131-146 (the MCML manual,
    sections 3.3-3.6: hop, drop, spin, roulette, Fresnel).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError, check_edges

__all__ = [
    "MCResult",
    "simulate_halfspace",
    "simulate_slab",
    "fresnel_reflectance_internal",
    "specular_reflectance",
    "default_r_edges",
    "auto_compile",
    "compile_marker",
    "AUTO_COMPILE_MIN_PHOTONS",
    "AUTO_COMPILE_COLD_PHOTONS",
]

_DEFAULT_POOL = 1 << 16


# ------------------------------------------------------------------------------------------
# Result


@dataclass(frozen=True)
class MCResult:
    """Tallies of one Monte Carlo run, normalized per photon entering the medium.

    Scalars are Python floats; profiles are float64 numpy arrays. Every ``*_stderr`` is the
    standard error from ``n_batches`` independent batches.

    Attributes:
        sigma_a, sigma_s: absorption and scattering coefficients [mm^-1].
        g: Henyey-Greenstein anisotropy. eta: index of the medium (outside 1).
        thickness: slab thickness [mm] (``inf`` for the half-space). theta: incidence angle [rad].
        photons: photons launched (all enter; the specular part is removed analytically).
        n_batches: independent batches behind the standard errors.
        r_edges: ``(B+1,)`` annulus edges [mm] about the entry point.
        Rd, Rd_stderr: ``(B,)`` diffuse reflectance averaged over each annulus
            ``[r_edges[i], r_edges[i+1])``: escaped weight / (photons pi (r_hi^2 - r_lo^2)) [mm^-2].
        Rd_single: ``(B,)`` the part of ``Rd`` from photons that scattered exactly once [mm^-2].
        R_total: all weight escaping through the top (also beyond the last edge).
        R_single: the part of ``R_total`` from photons scattered exactly once.
        T_total: weight escaping through the bottom of a slab (0 for the half-space), including
            ``T_unscattered`` (photons that crossed without interacting).
        absorbed: weight deposited in the medium.
        roulette: net weight the roulette added (survivors' gain minus the losers' weight); zero
            in expectation, and ``R_total + T_total + absorbed - roulette = 1`` to rounding
            (``roulette_stderr`` its standard error).
        R_specular: specular reflectance at entry, per *incident* photon (not in the tallies).
        x_edges, y_edges, exitance, exitance_stderr: optional ``(nx, ny)`` exitance through the
            top on an ``(x, y)`` grid [mm^-2] (``None`` when no grid was asked for).
        n_events: interactions (absorption + scattering events) simulated.
        seconds: wall time of the run.
    """

    sigma_a: float
    sigma_s: float
    g: float
    eta: float
    thickness: float
    theta: float
    photons: int
    n_batches: int
    r_edges: np.ndarray
    Rd: np.ndarray
    Rd_stderr: np.ndarray
    Rd_single: np.ndarray
    R_total: float
    R_total_stderr: float
    R_single: float
    R_single_stderr: float
    T_total: float
    T_total_stderr: float
    T_unscattered: float
    T_unscattered_stderr: float
    absorbed: float
    absorbed_stderr: float
    roulette: float
    roulette_stderr: float
    R_specular: float
    n_events: int
    seconds: float
    x_edges: np.ndarray | None = None
    y_edges: np.ndarray | None = None
    exitance: np.ndarray | None = None
    exitance_stderr: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def sigma_s_prime(self) -> float:
        """Reduced scattering coefficient sigma_s (1 - g) [mm^-1]."""
        return self.sigma_s * (1.0 - self.g)

    @property
    def energy_balance(self) -> float:
        """``R_total + T_total + absorbed - roulette``: 1 up to rounding."""
        return self.R_total + self.T_total + self.absorbed - self.roulette

    def as_npz_dict(self) -> dict[str, np.ndarray]:
        """The arrays written by :meth:`save` (the ``torchsss mc`` profile format)."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "extra" or v is None:
                continue
            out[f.name] = np.asarray(v)
        out["format"] = np.asarray("torchsss-rd-profile")
        out["version"] = np.asarray(1)
        return out

    def save(self, path) -> None:
        """Write the profile ``.npz`` atomically (keys documented in docs/montecarlo.md)."""
        from torchsss.io.files import atomic_write

        with atomic_write(path, "wb") as f:
            np.savez(f, **self.as_npz_dict())


# ------------------------------------------------------------------------------------------
# Physics helpers


def fresnel_reflectance_internal(cos_i: torch.Tensor, eta: float) -> torch.Tensor:
    """Exact unpolarized Fresnel reflectance for light inside index ``eta`` hitting index 1.

    Args:
        cos_i: cosine of the angle of incidence inside the medium, in [0, 1].
        eta: index of the medium (the outside has index 1).

    Returns:
        R, same shape and dtype; 1 beyond the critical angle (total internal reflection).

    References:
        Born and Wolf, Principles of Optics, sec. 1.5.2 (r_s, r_p amplitude coefficients).
    """
    if eta == 1.0:
        return torch.zeros_like(cos_i)
    return _fresnel_inside(cos_i, eta)


def specular_reflectance(theta: float, eta: float) -> float:
    """Fresnel reflectance at entry from index 1 onto ``eta`` at incidence angle ``theta`` [rad]."""
    ci = math.cos(theta)
    st = math.sin(theta) / eta
    ct = math.sqrt(max(0.0, 1.0 - st * st))
    r_s = (ci - eta * ct) / (ci + eta * ct)
    r_p = (eta * ci - ct) / (eta * ci + ct)
    return 0.5 * (r_s * r_s + r_p * r_p)


def default_r_edges(sigma_a: float, sigma_s: float, g: float, r_max: float | None = None,
                    bins: int = 100) -> np.ndarray:
    """Uniform annulus edges out to ``r_max`` (default 10 transport mean free paths) [mm]."""
    if r_max is None:
        r_max = 10.0 / (sigma_a + sigma_s * (1.0 - g))
    return np.linspace(0.0, float(r_max), int(bins) + 1)


# ------------------------------------------------------------------------------------------
# Argument checks (Python scalars; one message format)


def _num(fn: str, name: str, v, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TorchSSSValueError(f"{fn}(): {name} must be a real number; got {v!r}") from None
    if not math.isfinite(x):
        raise TorchSSSValueError(f"{fn}(): {name} must be finite; got {v!r}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        op = ">" if lo_open else ">="
        raise TorchSSSValueError(f"{fn}(): {name} must be {op} {lo}; got {v!r}")
    if hi is not None and (x > hi or (hi_open and x == hi)):
        op = "<" if hi_open else "<="
        raise TorchSSSValueError(f"{fn}(): {name} must be {op} {hi}; got {v!r}")
    return x


# ------------------------------------------------------------------------------------------
# The transport kernel: k events for every slot, as one function of tensors (torch.compile-able)


def _hash32(h):
    # "lowbias32" integer hash (C. Wellons, hash-prospector) on int32 with wrap-around products;
    # the arithmetic right shifts are masked to logical ones
    h = h ^ ((h >> 16) & 0xFFFF)
    h = h * 0x7FEB352D
    h = h ^ ((h >> 15) & 0x1FFFF)
    h = h * -2073254261  # 0x846CA68B as a signed int32
    return h ^ ((h >> 16) & 0xFFFF)


def _hashed_uniforms(key, n: int, k: int, dtype):
    """``(k, 4, n)`` uniforms in [0, 1) (24 bits) from a counter-based hash of (slot, draw) keyed
    by the two int32 of ``key`` (drawn per call from the run's generator): four integer hashes per
    number, fused into the compiled kernel instead of a bulk ``torch.rand`` through memory."""
    c = torch.arange(4 * k * n, dtype=torch.int32, device=key.device).view(k, 4, n)
    h = _hash32(_hash32(c + key[0]) ^ key[1])
    return ((h >> 8) & 0xFFFFFF).to(dtype) * (1.0 / (1 << 24))


def _make_kernel(slab: bool, use_hg: bool, matched: bool, k: int, hashed: bool = False):
    """Build the per-call kernel for one static configuration.

    ``prm`` is a float64 tensor of the run's constants (see ``_params``), passed as a tensor so a
    compiled kernel is reused across materials. An empty slot with quota left launches its next
    photon at the start of every event step, so no slot waits for the next call. Returns the new
    state and ``(k, slots)`` records of the escapes at each step (``ew > 0`` marks one).
    """

    def kernel(x, y, z, ux, uy, uz, w, order, left, absw, roul, U, prm):
        if hashed:
            U = _hashed_uniforms(U, x.shape[0], k, x.dtype)
        inv_mu_t, albedo, one_m_alb, g, g2, eta, d, ux0, uz0, w_th, chance = prm.unbind(0)
        zero = torch.zeros_like(x)
        rex, rey, rew, reo, retop = [], [], [], [], []
        n_int = torch.zeros((), dtype=torch.int64, device=x.device)
        for j in range(k):
            u_s, u_d, u_c, u_p = U[j].unbind(0)
            # launch: an empty slot with quota left starts a photon at the origin, weight 1
            launch = (w == 0) & (left > 0)
            x = torch.where(launch, zero, x)
            y = torch.where(launch, zero, y)
            z = torch.where(launch, zero, z)
            ux = torch.where(launch, ux0.to(x.dtype), ux)
            uy = torch.where(launch, zero, uy)
            uz = torch.where(launch, uz0.to(x.dtype), uz)
            w = torch.where(launch, torch.ones_like(w), w)
            order = torch.where(launch, torch.zeros_like(order), order)
            left = left - launch.to(left.dtype)
            alive = w > 0
            # hop: free path s = -ln(1 - xi) / sigma_t, cut at the boundary along uz
            s = -torch.log1p(-u_s) * inv_mu_t
            up = uz < 0
            if slab:
                db = torch.where(up, -z / uz, (d - z) / uz)
            else:
                db = torch.where(up, -z / uz, torch.full_like(z, math.inf))
            hit = s >= db
            step = torch.minimum(s, db)
            x = x + ux * step
            y = y + uy * step
            z = z + uz * step
            if slab:
                z = torch.where(hit, torch.where(up, zero, d.to(z.dtype)), z)
            else:
                z = torch.where(hit, zero, z)
            # boundary: exact Fresnel from inside decides internal reflection or escape
            if matched:
                refl = torch.zeros_like(hit)
            else:
                refl = hit & (u_d < _fresnel_inside(uz.abs(), eta))
            esc = hit & ~refl & alive
            rex.append(torch.where(esc, x, zero))
            rey.append(torch.where(esc, y, zero))
            rew.append(torch.where(esc, w, zero))
            reo.append(torch.where(esc, order, 0))
            retop.append(esc & up)
            w = torch.where(esc, zero, w)
            # drop: the interaction deposits w (1 - albedo) and keeps w albedo
            inter = ~hit & alive
            wi = torch.where(inter, w, zero)
            absw = absw + wi.to(absw.dtype) * one_m_alb
            w = w - wi * one_m_alb.to(w.dtype)
            order = order + inter.to(order.dtype)
            n_int = n_int + inter.sum()
            # spin: Henyey-Greenstein polar cosine, uniform azimuth (MCML eqs. 3.28, 3.30)
            if use_hg:
                tmp = (1.0 - g2) / (1.0 - g + 2.0 * g * u_c)
                ct = torch.clamp((1.0 + g2 - tmp * tmp) / (2.0 * g), -1.0, 1.0).to(x.dtype)
            else:
                ct = 2.0 * u_c - 1.0
            st = torch.sqrt(torch.clamp(1.0 - ct * ct, min=0.0))
            cp = torch.cos((2.0 * math.pi) * u_p)
            # sin(phi) >= 0 for phi = 2 pi u in [0, pi], i.e. u < 1/2
            sp = torch.sqrt(torch.clamp(1.0 - cp * cp, min=0.0))
            sp = torch.where(u_p < 0.5, sp, -sp)
            den2 = 1.0 - uz * uz
            vert = den2 < 1e-12
            inv_den = torch.rsqrt(torch.where(vert, torch.ones_like(den2), den2))
            stcp = st * cp
            stsp = st * sp
            nux = torch.where(vert, stcp, (stcp * ux * uz - stsp * uy) * inv_den + ux * ct)
            nuy = torch.where(vert, stsp, (stcp * uy * uz + stsp * ux) * inv_den + uy * ct)
            nuz = torch.where(vert, torch.where(up, -ct, ct), -stcp * den2 * inv_den + uz * ct)
            ux = torch.where(inter, nux, ux)
            uy = torch.where(inter, nuy, uy)
            uz = torch.where(inter, nuz, torch.where(refl, -uz, uz))
            # |u| = 1 against rounding drift (one fused rsqrt per event)
            nrm = torch.rsqrt(ux * ux + uy * uy + uz * uz)
            ux, uy, uz = ux * nrm, uy * nrm, uz * nrm
            # roulette: below the threshold survive with probability m (weight / m), or die;
            # u_d is free here (it decides boundary hits only, and this photon interacted)
            small = inter & (w < w_th) & (w > 0)
            win = small & (u_d < chance)
            lose = small & ~win
            gain = torch.where(win, w * (1.0 / chance - 1.0), torch.where(lose, -w, zero))
            roul = roul + gain.to(roul.dtype)
            w = w + gain
            w = torch.where(lose, zero, w)
        # per step and slot, the record of an escape at that step (ew > 0 marks one)
        ex, ey, ew = torch.stack(rex), torch.stack(rey), torch.stack(rew)
        eo, etop = torch.stack(reo), torch.stack(retop)
        return x, y, z, ux, uy, uz, w, order, left, absw, roul, ex, ey, ew, eo, etop, n_int

    return kernel


def _fresnel_inside(cos_i, eta):
    # exact unpolarized Fresnel from index eta to 1 (Born and Wolf 1.5.2), 1 beyond critical
    sin2_t = (eta * eta) * (1.0 - cos_i * cos_i)
    cos_t = torch.sqrt(torch.clamp(1.0 - sin2_t, min=0.0))
    r_s = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    r_p = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    R = 0.5 * (r_s * r_s + r_p * r_p)
    return torch.where(sin2_t >= 1.0, torch.ones_like(R), R)


_KERNELS: dict = {}


# ``compile="auto"``: compile only where it pays. Measured on this project's 2-core CPU machine
# (MCML's case, `torchsss mc`): eager 25,000 photons/s (float32) / 16,000 (float64); compiled
# 54,000-80,000, but the first compile of a kernel into a fresh inductor cache costs ~140 s
# (from a warm cache: seconds). Cold, compiling pays from about 5e6 photons; warm, from 1e6.
AUTO_COMPILE_MIN_PHOTONS = 1_000_000
AUTO_COMPILE_COLD_PHOTONS = 5_000_000


def _inductor_cache_dir() -> Path:
    """torch.compile's (inductor's) on-disk cache: ``TORCHINDUCTOR_CACHE_DIR`` or its default."""
    d = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if d:
        return Path(d)
    import getpass
    import tempfile

    return Path(tempfile.gettempdir()) / f"torchinductor_{getpass.getuser()}"


def compile_marker(key: tuple) -> Path:
    """The file that says a kernel of configuration ``key`` was compiled into the current
    inductor cache (it lives inside that cache, so clearing the cache clears it too)."""
    tag = hashlib.sha256(repr((torch.__version__, key)).encode()).hexdigest()[:16]
    return _inductor_cache_dir() / "torchsss" / f"mc-kernel-{tag}"


def auto_compile(photons: int, key: tuple) -> bool:
    """``compile="auto"``: no below ``AUTO_COMPILE_MIN_PHOTONS``; yes from
    ``AUTO_COMPILE_COLD_PHOTONS``; in between only when this configuration was compiled into
    the current cache before (:func:`compile_marker`), so a user's first run is not a
    two-minute compile."""
    if photons < AUTO_COMPILE_MIN_PHOTONS:
        return False
    return photons >= AUTO_COMPILE_COLD_PHOTONS or compile_marker(key).exists()


def _mark_compiled(key: tuple) -> None:
    try:
        m = compile_marker(key)
        m.parent.mkdir(parents=True, exist_ok=True)
        m.touch()
    except OSError:  # a read-only or full cache only costs the next run its shortcut
        pass


def _get_kernel(slab: bool, use_hg: bool, matched: bool, k: int, compiled: bool):
    key = (slab, use_hg, matched, k, compiled)
    if key not in _KERNELS:
        fn = _make_kernel(slab, use_hg, matched, k, hashed=compiled)
        if compiled:
            fn = torch.compile(fn, dynamic=True, fullgraph=True)
        _KERNELS[key] = fn
    return _KERNELS[key]


# ------------------------------------------------------------------------------------------
# The transport loop


def _simulate(fn, sigma_a, sigma_s, g, eta, thickness, photons, r_edges, theta, xy_edges, seed,
              n_batches, pool_size, device, dtype, roulette_threshold, roulette_chance,
              progress, max_iterations, compile, events_per_call) -> MCResult:
    sigma_a = _num(fn, "sigma_a", sigma_a, lo=0.0)
    sigma_s = _num(fn, "sigma_s", sigma_s, lo=0.0)
    if sigma_a + sigma_s <= 0:
        raise TorchSSSValueError(f"{fn}(): sigma_a + sigma_s must be > 0; got {sigma_a + sigma_s}")
    g = _num(fn, "g", g, lo=-1.0, hi=1.0, lo_open=True, hi_open=True)
    eta = _num(fn, "eta", eta, lo=1.0)
    theta = _num(fn, "theta", theta, lo=0.0, hi=math.pi / 2, hi_open=True)
    slab = thickness is not None
    if slab:
        thickness = _num(fn, "thickness", thickness, lo=0.0, lo_open=True)
    if isinstance(photons, bool) or not isinstance(photons, (int, np.integer)) or photons < 1:
        raise TorchSSSValueError(f"{fn}(): photons must be an integer >= 1; got {photons!r}")
    photons = int(photons)
    if not isinstance(n_batches, (int, np.integer)) or n_batches < 2:
        raise TorchSSSValueError(f"{fn}(): n_batches must be an integer >= 2; got {n_batches!r}")
    if photons < n_batches:
        raise TorchSSSValueError(f"{fn}(): photons must be >= n_batches ({n_batches}); got "
                                 f"{photons}")
    if pool_size is None:
        pool_size = _DEFAULT_POOL
    if not isinstance(pool_size, (int, np.integer)) or pool_size < n_batches:
        raise TorchSSSValueError(f"{fn}(): pool_size must be an integer >= n_batches; got "
                                 f"{pool_size!r}")
    roulette_threshold = _num(fn, "roulette_threshold", roulette_threshold, lo=0.0, hi=1.0,
                              lo_open=True)
    roulette_chance = _num(fn, "roulette_chance", roulette_chance, lo=0.0, hi=1.0, lo_open=True)
    if dtype not in (torch.float32, torch.float64):
        raise TorchSSSValueError(f"{fn}(): dtype must be torch.float32 or torch.float64; got "
                                 f"{dtype}")
    if r_edges is None:
        r_edges = default_r_edges(sigma_a, sigma_s, g)
    r_edges_np = check_edges(fn, "r_edges", r_edges, nonneg=True)
    if xy_edges is not None:
        if isinstance(xy_edges, (tuple, list)) and len(xy_edges) == 2 and np.ndim(xy_edges[0]) == 1:
            x_edges_np = check_edges(fn, "xy_edges[0]", xy_edges[0])
            y_edges_np = check_edges(fn, "xy_edges[1]", xy_edges[1])
        else:
            x_edges_np = y_edges_np = check_edges(fn, "xy_edges", xy_edges)
    device = torch.device(device) if device is not None else torch.device("cpu")

    t0 = time.perf_counter()
    mu_t = sigma_a + sigma_s
    albedo = sigma_s / mu_t
    n_slots = int(min(pool_size, photons))
    n_slots -= n_slots % n_batches  # every batch gets the same number of slots
    n_slots = max(n_slots, n_batches)
    B = n_batches
    f64 = torch.float64
    ikw = {"device": device, "dtype": torch.int64}

    # per-slot quota: photons // n_slots each, one more for the first photons % n_slots slots
    base, extra = divmod(photons, n_slots)
    left = torch.full((n_slots,), base, **ikw)
    left[:extra] += 1
    batch = torch.arange(n_slots, **ikw) % B
    photons_per_batch = torch.zeros(B, dtype=f64, device=device).index_add_(
        0, batch, left.to(f64)).cpu().numpy()

    # launch direction (Snell), specular removed
    R_sp = specular_reflectance(theta, eta)
    sin_t = math.sin(theta) / eta
    ux0, uz0 = sin_t, math.sqrt(1.0 - sin_t * sin_t)

    # tallies, float64, per batch: radial bins (+1 overflow), optional grid, scalars
    nr = len(r_edges_np) - 1
    r_edges_t = torch.as_tensor(r_edges_np, dtype=f64, device=device)
    tal_r = torch.zeros(B * (nr + 1), dtype=f64, device=device)
    tal_r1 = torch.zeros(B * (nr + 1), dtype=f64, device=device)
    grid = xy_edges is not None
    if grid:
        nx, ny = len(x_edges_np) - 1, len(y_edges_np) - 1
        x_edges_t = torch.as_tensor(x_edges_np, dtype=f64, device=device)
        y_edges_t = torch.as_tensor(y_edges_np, dtype=f64, device=device)
        tal_xy = torch.zeros(B * (nx + 2) * (ny + 2), dtype=f64, device=device)
    # scalar tallies per batch: 0 R, 1 R_single, 2 T, 3 T_unscattered, 4 absorbed, 5 roulette
    tal_s = torch.zeros(B, 6, dtype=f64, device=device)

    # photon state (slots); w == 0 marks an empty slot
    z0 = torch.zeros(n_slots, dtype=dtype, device=device)
    x, y, z = z0.clone(), z0.clone(), z0.clone()
    ux, uy, uz = z0.clone(), z0.clone(), z0.clone()
    w = z0.clone()
    order = torch.zeros(n_slots, dtype=torch.int32, device=device)
    absw = torch.zeros(n_slots, dtype=f64, device=device)  # weight deposited, per slot
    roul = torch.zeros(n_slots, dtype=f64, device=device)  # roulette net gain, per slot

    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    matched = eta == 1.0
    use_hg = abs(g) > 1e-6
    d = thickness if slab else math.inf
    prm = torch.tensor([1.0 / mu_t, albedo, 1.0 - albedo, g, g * g, eta, d, ux0, uz0,
                        roulette_threshold, roulette_chance], dtype=f64, device=device)
    cache_key = (slab, use_hg, matched, str(dtype), device.type)
    if compile == "auto":
        compile = auto_compile(photons, cache_key)
    if events_per_call is None:
        events_per_call = 8 if compile else 1
    k = int(events_per_call)
    kernel = _get_kernel(slab, use_hg, matched, k, bool(compile))
    n_events = torch.zeros((), dtype=torch.int64, device=device)

    bar = None
    if progress:
        from tqdm import tqdm

        # leave=True: the bar's last line shows the finished total (leave=False erased it,
        # so the last frame a terminal had drawn, e.g. 59%, was what remained)
        bar = tqdm(total=photons, unit="photon", unit_scale=True, desc="mc", leave=True)
    done_reported = 0
    check_every = max(1, 16 // k)
    it = 0

    def flush_slots():
        # fold per-slot deposits into the per-batch tallies
        tal_s[:, 4].index_add_(0, batch, absw)
        tal_s[:, 5].index_add_(0, batch, roul)
        absw.zero_()
        roul.zero_()

    while True:
        if compile:
            # two int32 keys per call; the kernel hashes them into its uniforms
            U = torch.randint(-(1 << 31), (1 << 31) - 1, (2,), generator=gen, dtype=torch.int32,
                              device=device)
        else:
            U = torch.rand((k, 4, x.shape[0]), generator=gen, dtype=dtype, device=device)
        (x, y, z, ux, uy, uz, w, order, left, absw, roul, ex, ey, ew, eo, etop,
         n_int) = kernel(x, y, z, ux, uy, uz, w, order, left, absw, roul, U, prm)
        n_events += n_int
        ew, ex, ey, eo, etop = (t.view(-1) for t in (ew, ex, ey, eo, etop))
        idx = (ew > 0).nonzero().squeeze(1)
        if idx.numel():
            we = ew[idx].to(f64)
            be = batch[idx % x.shape[0]]
            oe = eo[idx]
            top = etop[idx]
            single = oe == 1
            # scalar escapes: 0 R and 2 T for all; 1 R_single and 3 T_unscattered for some
            tal_s.view(-1).index_add_(0, be * 6 + torch.where(top, 0, 2), we)
            sub = (top & single) | (~top & (oe == 0))
            tal_s.view(-1).index_add_(0, be[sub] * 6 + torch.where(top[sub], 1, 3), we[sub])
            xt = ex[idx][top].to(f64)
            yt = ey[idx][top].to(f64)
            wt = we[top]
            bt = be[top]
            rt = torch.sqrt(xt * xt + yt * yt)
            ib = torch.bucketize(rt, r_edges_t, right=True) - 1
            ib = torch.where((ib < 0) | (ib >= nr), nr, ib)
            tal_r.index_add_(0, bt * (nr + 1) + ib, wt)
            st = single[top]
            tal_r1.index_add_(0, bt[st] * (nr + 1) + ib[st], wt[st])
            if grid:
                ix = torch.bucketize(xt, x_edges_t, right=True).clamp_(0, nx + 1)
                iy = torch.bucketize(yt, y_edges_t, right=True).clamp_(0, ny + 1)
                tal_xy.index_add_(0, (bt * (nx + 2) + ix) * (ny + 2) + iy, wt)

        it += 1
        if it % check_every == 0:
            busy = (w > 0) | (left > 0)
            n_busy = int(busy.sum())
            if bar is not None:
                done = photons - int(left.sum()) - int((w > 0).sum())
                bar.update(done - done_reported)
                done_reported = done
            if n_busy == 0:
                break
            if n_busy < x.shape[0] // 2 and x.shape[0] > 1024:
                # compaction: drop the slots with nothing left to do
                flush_slots()
                keep = busy.nonzero().squeeze(1)
                x, y, z, ux, uy, uz, w = (t[keep] for t in (x, y, z, ux, uy, uz, w))
                order, left, batch = order[keep], left[keep], batch[keep]
                absw, roul = absw[keep], roul[keep]
            if max_iterations is not None and it * k >= max_iterations:
                raise RuntimeError(f"{fn}(): no convergence after {it * k} iterations")
    flush_slots()
    n_events = int(n_events)
    if bar is not None:
        bar.update(photons - done_reported)
        bar.close()

    # normalize per batch, then mean and standard error over batches
    P = float(photons)
    Pb = photons_per_batch

    def stats(t_b: np.ndarray, norm: np.ndarray | float = 1.0):
        # t_b: (B, ...) tallied weight; returns (mean, stderr) per photon / norm
        t_b = np.asarray(t_b, dtype=np.float64)
        shape = (B,) + (1,) * (t_b.ndim - 1)
        mb = t_b / Pb.reshape(shape)
        mean = t_b.sum(0) / P
        var = (Pb.reshape(shape) * (mb - mean) ** 2).sum(0) / ((B - 1) * P)
        return mean / norm, np.sqrt(var) / norm

    if compile:
        _mark_compiled(cache_key)
    area = math.pi * (r_edges_np[1:] ** 2 - r_edges_np[:-1] ** 2)
    tr = tal_r.view(B, nr + 1)[:, :nr].cpu().numpy()
    tr1 = tal_r1.view(B, nr + 1)[:, :nr].cpu().numpy()
    Rd, Rd_se = stats(tr, area)
    Rd1, _ = stats(tr1, area)
    ts = tal_s.cpu().numpy()
    sc = [stats(ts[:, k]) for k in range(6)]
    ex = {}
    if grid:
        txy = tal_xy.view(B, nx + 2, ny + 2)[:, 1:-1, 1:-1].cpu().numpy()
        cell = np.diff(x_edges_np)[:, None] * np.diff(y_edges_np)[None, :]
        E, E_se = stats(txy, cell)
        ex = {"x_edges": x_edges_np, "y_edges": y_edges_np, "exitance": E, "exitance_stderr": E_se}
    return MCResult(
        sigma_a=sigma_a, sigma_s=sigma_s, g=g, eta=eta,
        thickness=float(thickness) if slab else math.inf, theta=theta, photons=photons,
        n_batches=B, r_edges=r_edges_np, Rd=Rd, Rd_stderr=Rd_se, Rd_single=Rd1,
        R_total=float(sc[0][0]), R_total_stderr=float(sc[0][1]),
        R_single=float(sc[1][0]), R_single_stderr=float(sc[1][1]),
        T_total=float(sc[2][0]), T_total_stderr=float(sc[2][1]),
        T_unscattered=float(sc[3][0]), T_unscattered_stderr=float(sc[3][1]),
        absorbed=float(sc[4][0]), absorbed_stderr=float(sc[4][1]), roulette=float(sc[5][0]),
        roulette_stderr=float(sc[5][1]),
        R_specular=R_sp, n_events=n_events, seconds=time.perf_counter() - t0, **ex,
    )


def simulate_halfspace(sigma_a: float, sigma_s: float, g: float, eta: float, photons: int, *,
                       r_edges=None, theta: float = 0.0, xy_edges=None, seed: int = 0,
                       n_batches: int = 32, pool_size: int | None = None, device=None,
                       dtype: torch.dtype = torch.float64, roulette_threshold: float = 1e-4,
                       roulette_chance: float = 0.1, progress: bool = False,
                       max_iterations: int | None = None, compile: bool | str = "auto",
                       events_per_call: int | None = None) -> MCResult:
    """Monte Carlo of a pencil beam entering the half-space ``z > 0`` (MCML physics).

    Args:
        sigma_a: absorption coefficient [mm^-1], >= 0.
        sigma_s: scattering coefficient [mm^-1], >= 0 (``sigma_a + sigma_s > 0``).
        g: Henyey-Greenstein anisotropy in (-1, 1).
        eta: index of the medium (outside 1), >= 1.
        photons: photons launched; all of them enter (tallies are per photon entering).
        r_edges: ``(B+1,)`` increasing annulus edges [mm] for ``Rd`` (default: 100 bins out to
            10 transport mean free paths).
        theta: incidence angle [rad] in [0, pi/2), in the ``x z`` plane (beam towards +x).
        xy_edges: edges [mm] of an exitance grid (one array for both axes or ``(x_edges,
            y_edges)``); ``None`` for no grid.
        seed: seed of the ``torch.Generator`` (reproducible on one device).
        n_batches: independent batches behind the standard errors.
        pool_size: photon slots run together (memory ~100 bytes each; default 65536).
        device: where to run (``"cpu"``, ``"cuda"``); tallies come back as numpy.
        dtype: photon state precision (tallies are float64 always).
        roulette_threshold, roulette_chance: MCML's roulette (1e-4 and 0.1).
        progress: a tqdm progress bar on stderr.
        max_iterations: raise RuntimeError beyond this many events per slot (a guard).
        compile: run the kernel through ``torch.compile`` (one fused loop per call; the first
            call of a process compiles for 10-30 s on a CPU, ~140 s into a fresh cache);
            ``"auto"`` (:func:`auto_compile`) compiles from 5e6 photons, or from 1e6
            when the same kernel was compiled into the current inductor cache before.
        events_per_call: events per slot per kernel call (default 8 compiled, 1 eager); the
            compiled kernel unrolls them into one pass over the slots, which cuts the per-call
            overhead that dominates the tail of a run.

    Returns:
        :class:`MCResult`.
    """
    return _simulate("simulate_halfspace", sigma_a, sigma_s, g, eta, None, photons, r_edges,
                     theta, xy_edges, seed, n_batches, pool_size, device, dtype,
                     roulette_threshold, roulette_chance, progress, max_iterations, compile,
                     events_per_call)


def simulate_slab(sigma_a: float, sigma_s: float, g: float, eta: float, thickness: float,
                  photons: int, *, r_edges=None, theta: float = 0.0, xy_edges=None,
                  seed: int = 0, n_batches: int = 32, pool_size: int | None = None, device=None,
                  dtype: torch.dtype = torch.float64, roulette_threshold: float = 1e-4,
                  roulette_chance: float = 0.1, progress: bool = False,
                  max_iterations: int | None = None, compile: bool | str = "auto",
                  events_per_call: int | None = None) -> MCResult:
    """Monte Carlo of a pencil beam entering a slab ``0 < z < thickness`` (outside index 1 on
    both sides). Arguments as :func:`simulate_halfspace`, plus ``thickness`` [mm] > 0; the
    result's ``T_total`` is the weight escaping through the bottom."""
    return _simulate("simulate_slab", sigma_a, sigma_s, g, eta, thickness, photons, r_edges,
                     theta, xy_edges, seed, n_batches, pool_size, device, dtype,
                     roulette_threshold, roulette_chance, progress, max_iterations, compile,
                     events_per_call)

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

Implementation: a fixed pool of photon slots (``pool_size``) runs in lockstep; a slot whose
photon died (escaped or lost the roulette) launches its next photon at the next event, until its
quota is used, so the pool stays full without compaction; when fewer than half the slots still
have work, the pool is compacted. Memory is bounded by the pool (about 100 bytes per slot)
whatever the photon count. Two kernels run the same physics:

- the eager stepper (the default; no compile): one event for every slot per step, in a few
  in-place tensor operations over the pool (hop, drop, isotropic or HG spin), with the boundary
  hits, escapes, roulette and relaunches done on index subsets; uniforms drawn in bulk with
  ``torch.rand`` (three per slot per event, one per hit and per roulette) from a seeded
  ``torch.Generator`` on the run's device;
- the fused kernel (``compile=True``, or ``"auto"`` where it pays): ``events_per_call`` events
  per slot unrolled into one function of tensors that ``torch.compile`` fuses into one loop;
  it draws two int32 keys per call from the generator and hashes (slot, draw) counters into
  24-bit uniforms inside the loop.

Either way a run is reproducible on one device (the two kernels' streams differ, so they agree
statistically, not bit for bit). The photon state is float32 by default; every tally is float64,
and every deposit or roulette gain is tallied as the exact float64 difference of the weights
before and after, so the energy balance closes to float64 rounding in either precision. Slots
are assigned round-robin to ``n_batches`` independent batches; every tally is accumulated per
batch and its standard error is the spread of the batch means.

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
    "expected_events",
    "EAGER_EVENTS_PER_S",
    "COMPILED_EVENTS_PER_S",
    "COMPILE_SECONDS",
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
        white_sigma_a, Rd_white, Rd_white_stderr, R_white, R_white_stderr: white Monte Carlo
            (``None`` unless asked for): ``(K,)`` extra absorption coefficients [mm^-1], and
            for each the ``(K, B)`` profile and ``(K,)`` top total of the same medium with
            ``sigma_a + white_sigma_a[k]`` (each escape weighted by ``exp(-white_sigma_a[k] L)``,
            ``L`` its path length). max_path: the path cap [mm] of that run (``inf``: none).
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
    white_sigma_a: np.ndarray | None = None
    Rd_white: np.ndarray | None = None
    Rd_white_stderr: np.ndarray | None = None
    R_white: np.ndarray | None = None
    R_white_stderr: np.ndarray | None = None
    max_path: float = math.inf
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
            # drop: the interaction deposits w (1 - albedo) and keeps w albedo; the deposit is
            # tallied as w - w_new in float64, exact for float32 state too (energy balance)
            inter = ~hit & alive
            wi = torch.where(inter, w, zero)
            w_new = w - wi * one_m_alb.to(w.dtype)
            absw = absw + (w.to(absw.dtype) - w_new.to(absw.dtype))
            w = w_new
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
            w_r = torch.where(win, w / chance.to(w.dtype), torch.where(lose, zero, w))
            roul = roul + (w_r.to(roul.dtype) - w.to(roul.dtype))  # the net gain, exact
            w = w_r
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
_EAGER_FLUSH = 32  # eager steps between bulk tallies of the escapes


# ``compile="auto"``: compile only where the expected cost says it pays. Rates in interactions
# per second and compile times [s] on this project's 2-core CPU machine (torch 2.13, MCML's case,
# scripts/bench_mc.py; docs/montecarlo.md has the figures): the eager stepper on one intra-op
# thread (1.27e7 float32, 9.7e6 float64, load 2); the compiled kernel (8 events a call) as it
# ran on a quiet machine (2.3e7, 9.9e6; under load 2-4 it fell to 6e5); the first call of the
# compiled kernel into an empty inductor cache ("cold", 195 s) or one that holds it ("warm",
# 65 s), both measured under load 2-4.
EAGER_EVENTS_PER_S = {"torch.float32": 1.2e7, "torch.float64": 1.0e7}
COMPILED_EVENTS_PER_S = {"torch.float32": 2.3e7, "torch.float64": 1.0e7}
COMPILE_SECONDS = {"cold": 195.0, "warm": 65.0}


def expected_events(photons: int, albedo: float, g: float,
                    roulette_threshold: float = 1e-4) -> float:
    """Rough number of interactions of a half-space run (a slab's are fewer), for
    ``compile="auto"``: a photon walks until it escapes or the roulette ends it after
    ``n_r = ln(w_th) / ln(albedo)`` interactions; the chance that a walk from the surface has
    not escaped after ``n`` interactions falls as ``c / sqrt(n (1 - g))``, so a photon takes
    about ``1 + 2 c sqrt(n_r / (1 - g))`` interactions, ``2 c = 4.7`` fitted to MCML's case
    (141 measured, 143 here; albedo 0.99, g 0.9: 416 measured, 451 here)."""
    if albedo <= 0.0:
        return float(photons)
    n_r = math.log(roulette_threshold) / math.log(albedo) if albedo < 1.0 else 1e6
    return photons * (1.0 + 4.7 * math.sqrt(min(n_r, 1e6) / (1.0 - g)))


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


def auto_compile(photons: int, key: tuple, *, albedo: float = 0.99, g: float = 0.0,
                 roulette_threshold: float = 1e-4) -> bool:
    """``compile="auto"``: compile when the expected cost is lower, i.e. when
    ``COMPILE_SECONDS[cold or warm] + E / COMPILED_EVENTS_PER_S < E / EAGER_EVENTS_PER_S`` for
    ``E`` = :func:`expected_events`; "warm" when this configuration ``key`` (slab, HG, matched,
    dtype, device type) was compiled into the current inductor cache before
    (:func:`compile_marker`). Off a CPU the rates were never measured: no."""
    if key[4] != "cpu":
        return False
    events = expected_events(photons, albedo, g, roulette_threshold)
    state = "warm" if compile_marker(key).exists() else "cold"
    eager = events / EAGER_EVENTS_PER_S[key[3]]
    compiled = COMPILE_SECONDS[state] + events / COMPILED_EVENTS_PER_S[key[3]]
    return compiled < eager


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


class _Tally:
    """The float64 per-batch tallies: radial bins (+1 overflow), the optional (x, y) grid (with
    a border of overflow cells) and the scalars 0 R, 1 R_single, 2 T, 3 T_unscattered,
    4 absorbed, 5 roulette (indexed by the names below); with ``white`` (``(K,)`` absorption
    coefficients [mm^-1]) also the radial bins and the top total of every escape weighted by
    ``exp(-white_k L)``, ``L`` its path length in the medium (white Monte Carlo)."""

    R, R1, T, T0, ABS, ROUL = range(6)

    def __init__(self, B: int, r_edges, x_edges, y_edges, device, white=None):
        f64 = torch.float64
        self.B, self.nr = B, len(r_edges) - 1
        self.r_edges = torch.as_tensor(r_edges, dtype=f64, device=device)
        self.r = torch.zeros(B * (self.nr + 1), dtype=f64, device=device)
        self.r1 = torch.zeros(B * (self.nr + 1), dtype=f64, device=device)
        self.white = None if white is None else torch.as_tensor(white, dtype=f64, device=device)
        if self.white is not None:
            self.K = self.white.numel()
            self.rw = torch.zeros(B * self.K * (self.nr + 1), dtype=f64, device=device)
            self.sw = torch.zeros(B * self.K, dtype=f64, device=device)
        self.grid = x_edges is not None
        if self.grid:
            self.nx, self.ny = len(x_edges) - 1, len(y_edges) - 1
            self.x_edges = torch.as_tensor(x_edges, dtype=f64, device=device)
            self.y_edges = torch.as_tensor(y_edges, dtype=f64, device=device)
            self.xy = torch.zeros(B * (self.nx + 2) * (self.ny + 2), dtype=f64, device=device)
        self.s = torch.zeros(B, 6, dtype=f64, device=device)

    def merge(self, other: _Tally) -> None:
        """Add another run's tallies (same edges) to these."""
        for name in (("r", "r1", "s") + (("xy",) if self.grid else ())
                     + (("rw", "sw") if self.white is not None else ())):
            getattr(self, name).add_(getattr(other, name))

    def add(self, col: int, b: torch.Tensor, v: torch.Tensor) -> None:
        """Weight ``v`` (per slot or per photon) into scalar ``col`` of batches ``b``."""
        self.s[:, col].index_add_(0, b, v.to(torch.float64))

    def escapes(self, x, y, w, order, top, b, L=None) -> None:
        """Escapes at ``(x, y)`` [mm] with weight ``w`` after ``order`` interactions, through the
        top (``top``) or the bottom, from batches ``b`` (all 1-D, one entry per escape); ``L``
        their path lengths [mm] (white tallies only)."""
        f64, nr = torch.float64, self.nr
        we = w.to(f64)
        single = order == 1
        # scalar escapes: R or T for all; R_single (top, once scattered) and T_unscattered
        # (bottom, never scattered) for some
        self.s.view(-1).index_add_(0, b * 6 + torch.where(top, self.R, self.T), we)
        sub = (top & single) | (~top & (order == 0))
        self.s.view(-1).index_add_(0, b[sub] * 6 + torch.where(top[sub], self.R1, self.T0),
                                   we[sub])
        xt, yt, wt, bt = x[top].to(f64), y[top].to(f64), we[top], b[top]
        rt = torch.sqrt(xt * xt + yt * yt)
        ib = torch.bucketize(rt, self.r_edges, right=True) - 1
        ib = torch.where((ib < 0) | (ib >= nr), nr, ib)
        self.r.index_add_(0, bt * (nr + 1) + ib, wt)
        st = single[top]
        self.r1.index_add_(0, bt[st] * (nr + 1) + ib[st], wt[st])
        if self.white is not None:
            # white Monte Carlo: the same escape in a medium with sigma_a + white_k, weight
            # w exp(-white_k L) (the path is independent of the absorption)
            K = self.K
            ww = torch.exp(-self.white[:, None] * L[top].to(f64)[None, :]) * wt[None, :]
            k = torch.arange(K, device=ww.device)[:, None]
            self.rw.index_add_(0, ((bt[None, :] * K + k) * (nr + 1) + ib[None, :]).reshape(-1),
                               ww.reshape(-1))
            self.sw.index_add_(0, (bt[None, :] * K + k).reshape(-1), ww.reshape(-1))
        if self.grid:
            ix = torch.bucketize(xt, self.x_edges, right=True).clamp_(0, self.nx + 1)
            iy = torch.bucketize(yt, self.y_edges, right=True).clamp_(0, self.ny + 1)
            self.xy.index_add_(0, (bt * (self.nx + 2) + ix) * (self.ny + 2) + iy, wt)


@dataclass
class _Medium:
    """The run's constants as Python numbers (the eager stepper's scalars)."""

    inv_mu_t: float  # 1 / sigma_t [mm]
    albedo: float
    g: float
    eta: float
    d: float  # slab thickness [mm], inf for the half-space
    ux0: float  # launch direction (refracted), in the x z plane
    uz0: float
    w_th: float  # roulette threshold and survival chance
    chance: float
    slab: bool
    use_hg: bool
    matched: bool
    white: bool = False  # carry the path length L (white tallies)
    max_path: float = math.inf  # [mm]: a photon whose path reaches it is dropped (white runs)


def _spin_hg(ux, uy, uz, u_c, u_p, g: float) -> None:
    """Henyey-Greenstein deflection of the directions ``(ux, uy, uz)``, in place (MCML eqs.
    3.28-3.30 for the polar cosine, uniform azimuth ``phi = 2 pi u_p``; the rotation of MCML eq.
    3.24, and ``(sin t cos phi, sin t sin phi, sign(uz) cos t)`` for a direction within 1e-6 of
    the z axis), renormalized against rounding drift."""
    # cos t = (1 + g^2 - ((1 - g^2) / (1 - g + 2 g u))^2) / (2 g)
    tmp = u_c.mul_(2.0 * g).add_(1.0 - g).reciprocal_().mul_(1.0 - g * g)
    ct = tmp.mul_(tmp).neg_().add_(1.0 + g * g).mul_(0.5 / g).clamp_(-1.0, 1.0)
    st = (ct * ct).neg_().add_(1.0).clamp_(min=0.0).sqrt_()
    phi = u_p.mul_(2.0 * math.pi)
    stcp = torch.cos(phi).mul_(st)  # sin t cos phi
    stsp = phi.sin_().mul_(st)  # sin t sin phi
    den2 = (uz * uz).neg_().add_(1.0)  # 1 - uz^2 = ux^2 + uy^2
    inv_den = den2.clamp(min=1e-12).rsqrt_()
    a = stcp * inv_den
    b = stsp * inv_den
    c = torch.addcmul(ct, a, uz)  # a uz + cos t
    nux = torch.addcmul(ux * c, b, uy, value=-1.0)
    nuy = torch.addcmul(uy * c, b, ux)
    nuz = torch.addcmul(uz * ct, a, den2, value=-1.0)  # uz cos t - sin t cos phi sqrt(den2)
    iv = (den2 < 1e-12).nonzero().squeeze(1)
    if iv.numel():
        nux[iv] = stcp[iv]
        nuy[iv] = stsp[iv]
        nuz[iv] = torch.where(uz[iv] < 0, -ct[iv], ct[iv])
    nrm = (nux * nux).addcmul_(nuy, nuy).addcmul_(nuz, nuz).rsqrt_()
    torch.mul(nux, nrm, out=ux)
    torch.mul(nuy, nrm, out=uy)
    torch.mul(nuz, nrm, out=uz)


def _transport_eager(tally: _Tally, left: torch.Tensor, batch: torch.Tensor, md: _Medium,
                     dtype, gen, photons: int, bar, max_iterations, fn) -> int:
    """Run every photon of the slots' quotas ``left`` to its end, one event per slot per step,
    tallying into ``tally``; returns the number of interactions.

    The eager form of :func:`_make_kernel`'s physics, written for few tensor operations per
    step (on a CPU a ``torch.where`` over all slots costs ~10 multiplies, and every small
    operation ~5 us): every slot hops, drops and spins in place; the few slots whose hop
    crossed a boundary (the hits), the roulette and the relaunches are gathered and written back
    as index subsets, and escapes are tallied in bulk every ``_EAGER_FLUSH`` steps. A dead slot
    has ``w = 0`` and ``z = NaN`` (NaN marks it), so it never hits a boundary and deposits
    nothing."""
    f64, dev = torch.float64, left.device
    nan = math.nan
    n = left.numel()
    # photon state, one row each: x, y, z [mm], ux, uy, uz, w; every slot launches its first
    # photon now (each quota is >= 1)
    # (white runs: an 8th row, the path length L [mm])
    launch = torch.tensor([[0.0], [0.0], [0.0], [md.ux0], [0.0], [md.uz0], [1.0]]
                          + ([[0.0]] if md.white else []), dtype=dtype, device=dev)
    P = launch.expand(launch.shape[0], n).clone()
    order = torch.zeros(n, dtype=torch.int32, device=dev)  # interactions so far
    left = left - 1
    absw = torch.zeros(n, dtype=f64, device=dev)  # weight deposited, per slot
    esc_rec: list = []  # escapes and roulette gains not tallied yet
    roul_rec: list = []

    def flush():
        if esc_rec:
            e, o, top, b = (torch.cat(t, dim=-1) for t in zip(*esc_rec, strict=True))
            tally.escapes(e[0], e[1], e[6], o, top, b, e[7] if md.white else None)
            esc_rec.clear()
        if roul_rec:
            b, v = (torch.cat(t) for t in zip(*roul_rec, strict=True))
            tally.add(tally.ROUL, b, v)
            roul_rec.clear()

    n_alive, n_events, steps, done_reported = n, 0, 0, 0
    while n_alive:
        alive0 = n_alive
        x, y, z, ux, uy, uz, w = P[:7].unbind(0)
        U = torch.rand((3, P.shape[1]), generator=gen, dtype=dtype, device=dev)
        u_s, u_c, u_p = U.unbind(0)
        # hop: free path s = -ln(1 - xi) / sigma_t [mm]; a hop past z = 0 (or z = d) is a hit
        s = torch.log1p(u_s.neg_()).mul_(-md.inv_mu_t)
        zn = torch.addcmul(z, uz, s)
        hit = zn < 0.0
        if md.slab:
            hit |= zn > md.d
        ih = hit.nonzero().squeeze(1)
        nh = ih.numel()
        if nh:  # the hits' state before the step: they stop on the boundary instead
            Ph, oh, ah = P.index_select(1, ih), order[ih], absw[ih]
        x.addcmul_(ux, s)
        y.addcmul_(uy, s)
        z.copy_(zn)
        if md.white:
            P[7].add_(s)
        # drop: the interaction deposits w (1 - albedo) and keeps w albedo; the deposit is
        # tallied as w - w_new in float64 (exact for float32 state too)
        absw.add_(w)
        w.mul_(md.albedo)
        absw.sub_(w)
        order.add_(1)
        # spin: Henyey-Greenstein, or isotropic (the new direction does not depend on the old:
        # cos t = 2 u - 1, phi = 2 pi u')
        if md.use_hg:
            _spin_hg(ux, uy, uz, u_c, u_p, md.g)
        else:
            torch.mul(u_c, 2.0, out=uz).sub_(1.0)
            st = (uz * uz).neg_().add_(1.0).clamp_(min=0.0).sqrt_()
            phi = u_p.mul_(2.0 * math.pi)
            torch.cos(phi, out=ux).mul_(st)
            torch.sin(phi, out=uy).mul_(st)
        # roulette: an interacting photon below w_th survives with probability m (w / m) or dies
        if md.albedo > 0.0:  # 0 < w < w_th (a dead slot has w = 0)
            ir = (w - 0.5 * md.w_th).abs_().lt_(0.5 * md.w_th).nonzero().squeeze(1)
        else:  # sigma_s = 0: every interaction leaves w = 0
            ir = (w < md.w_th).nonzero().squeeze(1)
            zr = z[ir]
            ir = ir[zr == zr]  # alive (z is not NaN)
        lost = ir[:0]
        if ir.numel():
            ir = ir[~hit[ir]]  # interacting
            if ir.numel():
                wr = w[ir]
                win = torch.rand(ir.numel(), generator=gen, dtype=dtype, device=dev) < md.chance
                w_r = torch.where(win, wr / md.chance, torch.zeros_like(wr))
                roul_rec.append((batch[ir], w_r.to(f64) - wr.to(f64)))  # the net gain, exact
                w[ir] = w_r
                lost = ir[~win]
                z[lost] = nan
        # boundary: a hit stops on it (no interaction); the exact Fresnel reflectance from
        # inside decides between internal reflection and escape
        ie = ih[:0]
        if nh:
            xh, yh, zh, uxh, uyh, uzh, wh = Ph[:7].unbind(0)
            up = uzh < 0
            if md.slab:
                db = torch.where(up, -zh, md.d - zh).div_(uzh)
                zh.copy_(torch.where(up, 0.0, md.d))
            else:
                db = zh.neg().div_(uzh)
                zh.zero_()
            xh.addcmul_(uxh, db)
            yh.addcmul_(uyh, db)
            if md.white:
                Ph[7].add_(db)
            if md.matched:
                esc = torch.ones_like(up)
            else:
                esc = (torch.rand(nh, generator=gen, dtype=dtype, device=dev)
                       >= _fresnel_inside(uzh.abs(), md.eta))
            e = esc.nonzero().squeeze(1)
            if e.numel():
                ie = ih[e]
                esc_rec.append((Ph.index_select(1, e), oh[e], up[e], batch[ie]))
            uzh.copy_(torch.where(esc, uzh, -uzh))  # reflected: uz -> -uz
            wh.masked_fill_(esc, 0.0)  # escaped: dead
            zh.masked_fill_(esc, nan)
            P.index_copy_(1, ih, Ph)
            order[ih], absw[ih] = oh, ah
        if md.white and md.max_path < math.inf:
            # a white run's cap: a photon alive with L >= max_path is dropped; its weight is
            # tallied as a roulette loss (the energy balance stays closed)
            it = ((P[7] >= md.max_path) & (z == z)).nonzero().squeeze(1)
            if it.numel():
                wt_ = w[it]
                roul_rec.append((batch[it], -wt_.to(f64)))
                w[it] = 0.0
                z[it] = nan
                lost = torch.cat((lost, it))
        # relaunch: a slot whose photon died starts its next one (quota left) at the origin
        dead = torch.cat((ie, lost)) if lost.numel() else ie
        if dead.numel():
            nl = dead[left[dead] > 0]
            if nl.numel():
                left[nl] -= 1
                P[:, nl] = launch
                order[nl] = 0
            n_alive -= dead.numel() - nl.numel()
        n_events += alive0 - nh
        steps += 1
        if steps % _EAGER_FLUSH == 0:
            flush()
            if bar is not None:
                done = photons - int(left.sum()) - n_alive
                bar.update(done - done_reported)
                done_reported = done
        if max_iterations is not None and steps >= max_iterations and n_alive:
            raise RuntimeError(f"{fn}(): no convergence after {steps} iterations")
        if n_alive < P.shape[1] // 2 and P.shape[1] > 1024:
            # compaction: drop the slots with nothing left to do (dead: z is NaN)
            tally.add(tally.ABS, batch, absw)
            keep = (P[2] == P[2]).nonzero().squeeze(1)
            P, order, left, batch = P.index_select(1, keep), order[keep], left[keep], batch[keep]
            absw = torch.zeros(keep.numel(), dtype=f64, device=dev)
    flush()
    tally.add(tally.ABS, batch, absw)
    if bar is not None:
        bar.update(photons - done_reported)
    return n_events


def _run_eager(tally: _Tally, left, batch, md: _Medium, dtype, gen, seed: int,
               workers: int | None, run: tuple, new_tally) -> int:
    """The eager transport on ``workers`` independent slot groups (default 1), each in its own
    Python thread with its own generator (seeded from ``seed`` and the group) and tallies,
    merged at the end: reproducible whatever the scheduling. On a CPU every torch operation
    runs on one intra-op thread meanwhile (restored after): on the shared 2-core machine two
    intra-op threads made the stepper 7 to 30x slower (each small operation's OpenMP barrier
    waits for a descheduled thread), and two groups took 45 % more CPU time than one for no
    gain in wall time under that load (an idle multi-core machine may gain)."""
    dev = left.device
    workers = max(1, min(int(workers or 1), left.numel() // 2))
    prev = torch.get_num_threads()
    if dev.type == "cpu":
        torch.set_num_threads(1)
    try:
        if workers == 1:
            return _transport_eager(tally, left, batch, md, dtype, gen, *run)
        from concurrent.futures import ThreadPoolExecutor

        photons, bar, max_iterations, fn = run
        parts = torch.arange(left.numel(), device=dev).tensor_split(workers)
        jobs = []
        for i, idx in enumerate(parts):
            g = torch.Generator(device=dev)
            g.manual_seed(int(seed) * 7919 + 104729 * (i + 1))
            jobs.append((new_tally(), left[idx], batch[idx], g, int(left[idx].sum())))
        with ThreadPoolExecutor(workers) as ex:
            futs = [ex.submit(_transport_eager, t, lf, b, md, dtype, g, p, bar, max_iterations,
                              fn) for t, lf, b, g, p in jobs]
            n_events = sum(f.result() for f in futs)
        for t, *_ in jobs:
            tally.merge(t)
        return n_events
    finally:
        torch.set_num_threads(prev)


def _transport_fused(tally: _Tally, left: torch.Tensor, batch: torch.Tensor, md: _Medium,
                     dtype, gen, photons: int, bar, max_iterations, fn, kernel, k: int,
                     hashed: bool) -> int:
    """Run the slots through ``kernel`` (:func:`_make_kernel`, compiled or not), ``k`` events
    per slot per call; returns the number of interactions."""
    f64, dev = torch.float64, left.device
    n_slots = left.numel()
    prm = torch.tensor([md.inv_mu_t, md.albedo, 1.0 - md.albedo, md.g, md.g * md.g, md.eta,
                        md.d, md.ux0, md.uz0, md.w_th, md.chance], dtype=f64, device=dev)
    # photon state (slots); w == 0 marks an empty slot
    z0 = torch.zeros(n_slots, dtype=dtype, device=dev)
    x, y, z = z0.clone(), z0.clone(), z0.clone()
    ux, uy, uz = z0.clone(), z0.clone(), z0.clone()
    w = z0.clone()
    order = torch.zeros(n_slots, dtype=torch.int32, device=dev)
    absw = torch.zeros(n_slots, dtype=f64, device=dev)  # weight deposited, per slot
    roul = torch.zeros(n_slots, dtype=f64, device=dev)  # roulette net gain, per slot
    n_events = torch.zeros((), dtype=torch.int64, device=dev)
    done_reported = 0
    check_every = max(1, 16 // k)
    it = 0

    def flush_slots():
        # fold per-slot deposits into the per-batch tallies
        tally.add(tally.ABS, batch, absw)
        tally.add(tally.ROUL, batch, roul)
        absw.zero_()
        roul.zero_()

    while True:
        if hashed:
            # two int32 keys per call; the kernel hashes them into its uniforms
            U = torch.randint(-(1 << 31), (1 << 31) - 1, (2,), generator=gen, dtype=torch.int32,
                              device=dev)
        else:
            U = torch.rand((k, 4, x.shape[0]), generator=gen, dtype=dtype, device=dev)
        (x, y, z, ux, uy, uz, w, order, left, absw, roul, ex, ey, ew, eo, etop,
         n_int) = kernel(x, y, z, ux, uy, uz, w, order, left, absw, roul, U, prm)
        n_events += n_int
        ew, ex, ey, eo, etop = (t.view(-1) for t in (ew, ex, ey, eo, etop))
        idx = (ew > 0).nonzero().squeeze(1)
        if idx.numel():
            tally.escapes(ex[idx], ey[idx], ew[idx], eo[idx], etop[idx],
                          batch[idx % x.shape[0]])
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
    if bar is not None:
        bar.update(photons - done_reported)
    return int(n_events)


def _simulate(fn, sigma_a, sigma_s, g, eta, thickness, photons, r_edges, theta, xy_edges, seed,
              n_batches, pool_size, device, dtype, roulette_threshold, roulette_chance,
              progress, max_iterations, compile, events_per_call, workers, white_sigma_a=None,
              max_path=None) -> MCResult:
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
    if workers is not None and (isinstance(workers, bool) or not isinstance(
            workers, (int, np.integer)) or workers < 1):
        raise TorchSSSValueError(f"{fn}(): workers must be an integer >= 1; got {workers!r}")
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
    white = white_sigma_a is not None
    if white:
        white_np = np.asarray(white_sigma_a, dtype=np.float64).reshape(-1)
        if white_np.size == 0 or not (np.isfinite(white_np).all() and (white_np >= 0).all()):
            raise TorchSSSValueError(f"{fn}(): white_sigma_a must be a non-empty list of finite "
                                     f"absorption coefficients >= 0; got {white_sigma_a!r}")
        if compile is True or events_per_call is not None:
            raise TorchSSSValueError(f"{fn}(): white_sigma_a runs on the eager stepper only "
                                     f"(compile=False or 'auto', no events_per_call)")
        compile = False
    if max_path is not None:
        max_path = _num(fn, "max_path", max_path, lo=0.0, lo_open=True)
        if not white:
            raise TorchSSSValueError(f"{fn}(): max_path caps a white run; give white_sigma_a too")
    max_path = math.inf if max_path is None else max_path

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

    # tallies, float64, per batch
    tally_x = x_edges_np if xy_edges is not None else None
    tally_y = y_edges_np if xy_edges is not None else None
    wt = white_np if white else None
    tally = _Tally(B, r_edges_np, tally_x, tally_y, device, wt)
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    md = _Medium(inv_mu_t=1.0 / mu_t, albedo=albedo, g=g, eta=eta,
                 d=thickness if slab else math.inf, ux0=ux0, uz0=uz0,
                 w_th=roulette_threshold, chance=roulette_chance, slab=slab,
                 use_hg=abs(g) > 1e-6, matched=eta == 1.0, white=white, max_path=max_path)
    cache_key = (slab, md.use_hg, md.matched, str(dtype), device.type)
    if compile == "auto":
        compile = auto_compile(photons, cache_key, albedo=albedo, g=g,
                               roulette_threshold=roulette_threshold)
    compile = bool(compile)

    bar = None
    if progress:
        from tqdm import tqdm

        # leave=True: the bar's last line shows the finished total (leave=False erased it,
        # so the last frame a terminal had drawn, e.g. 59%, was what remained)
        bar = tqdm(total=photons, unit="photon", unit_scale=True, desc="mc", leave=True)
    run = (photons, bar, max_iterations, fn)
    if compile or events_per_call is not None:
        k = int(events_per_call) if events_per_call is not None else 8
        kernel = _get_kernel(slab, md.use_hg, md.matched, k, compile)
        n_events = _transport_fused(tally, left, batch, md, dtype, gen, *run, kernel, k, compile)
    else:
        n_events = _run_eager(tally, left, batch, md, dtype, gen, seed, workers, run,
                              lambda: _Tally(B, r_edges_np, tally_x, tally_y, device, wt))
    if bar is not None:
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
    nr = tally.nr
    area = math.pi * (r_edges_np[1:] ** 2 - r_edges_np[:-1] ** 2)
    tr = tally.r.view(B, nr + 1)[:, :nr].cpu().numpy()
    tr1 = tally.r1.view(B, nr + 1)[:, :nr].cpu().numpy()
    Rd, Rd_se = stats(tr, area)
    Rd1, _ = stats(tr1, area)
    ts = tally.s.cpu().numpy()
    sc = [stats(ts[:, k]) for k in range(6)]
    ex = {}
    if tally.grid:
        nx, ny = tally.nx, tally.ny
        txy = tally.xy.view(B, nx + 2, ny + 2)[:, 1:-1, 1:-1].cpu().numpy()
        cell = np.diff(x_edges_np)[:, None] * np.diff(y_edges_np)[None, :]
        E, E_se = stats(txy, cell)
        ex = {"x_edges": x_edges_np, "y_edges": y_edges_np, "exitance": E, "exitance_stderr": E_se}
    if white:
        K = tally.K
        trw = tally.rw.view(B, K, nr + 1)[:, :, :nr].cpu().numpy()
        Rw, Rw_se = stats(trw, area[None, :])
        Sw, Sw_se = stats(tally.sw.view(B, K).cpu().numpy())
        ex.update(white_sigma_a=white_np, Rd_white=Rw, Rd_white_stderr=Rw_se, R_white=Sw,
                  R_white_stderr=Sw_se, max_path=max_path)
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
                       dtype: torch.dtype = torch.float32, roulette_threshold: float = 1e-4,
                       roulette_chance: float = 0.1, progress: bool = False,
                       max_iterations: int | None = None, compile: bool | str = "auto",
                       events_per_call: int | None = None, workers: int | None = None,
                       white_sigma_a=None, max_path: float | None = None) -> MCResult:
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
        pool_size: photon slots run together (memory ~100 bytes each; default 65536; a GPU
            wants more).
        device: where to run (``"cpu"``, ``"cuda"``); tallies come back as numpy.
        dtype: photon state precision: float32 (default) or float64; the tallies are float64
            always, and every deposit is tallied as the exact float64 difference of the weights
            before and after, so the energy balance closes to float64 rounding either way.
        roulette_threshold, roulette_chance: MCML's roulette (1e-4 and 0.1).
        progress: a tqdm progress bar on stderr.
        max_iterations: raise RuntimeError beyond this many events per slot (a guard).
        compile: run the fused kernel through ``torch.compile`` (8 events per call in one loop;
            its first call took 195 s into an empty inductor cache on this project's loaded
            2-core machine, 65 s from a cache that holds it); ``False`` runs the eager stepper
            (no compile); ``"auto"`` (:func:`auto_compile`) compiles only where the expected
            cost (:func:`expected_events`, measured rates and compile times) says it pays.
        events_per_call: events per slot per call of the fused kernel (default 8 when
            compiled); given with ``compile=False``, the fused kernel runs uncompiled (a slow
            check of the compiled kernel's physics) instead of the eager stepper.
        workers: eager stepper only: independent slot groups run in that many Python threads
            (default 1; on a CPU each torch operation runs on one intra-op thread meanwhile).
            Results depend on ``workers`` (each group has its own generator).
        white_sigma_a: white Monte Carlo: extra absorption coefficients ``(K,)`` [mm^-1];
            the profile of the medium with ``sigma_a + white_sigma_a[k]`` for each comes from
            the same photons (``MCResult.Rd_white``): in MCML physics a photon's path does not
            depend on the absorption, which only scales the weight of an escape by
            ``exp(-sigma_a L)``, ``L`` the path length [mm]. Eager stepper only. Run it with
            ``sigma_a = 0`` and a ``max_path`` for a whole family of media at once.
        max_path: with ``white_sigma_a``: drop a photon whose path reaches ``max_path`` [mm]
            (its weight is tallied as a roulette loss, so the energy balance closes); the
            white profiles then miss paths longer than it, which weigh at most
            ``exp(-(sigma_a + white_sigma_a[k]) max_path)``.

    Returns:
        :class:`MCResult`.
    """
    return _simulate("simulate_halfspace", sigma_a, sigma_s, g, eta, None, photons, r_edges,
                     theta, xy_edges, seed, n_batches, pool_size, device, dtype,
                     roulette_threshold, roulette_chance, progress, max_iterations, compile,
                     events_per_call, workers, white_sigma_a, max_path)


def simulate_slab(sigma_a: float, sigma_s: float, g: float, eta: float, thickness: float,
                  photons: int, *, r_edges=None, theta: float = 0.0, xy_edges=None,
                  seed: int = 0, n_batches: int = 32, pool_size: int | None = None, device=None,
                  dtype: torch.dtype = torch.float32, roulette_threshold: float = 1e-4,
                  roulette_chance: float = 0.1, progress: bool = False,
                  max_iterations: int | None = None, compile: bool | str = "auto",
                  events_per_call: int | None = None, workers: int | None = None,
                  white_sigma_a=None, max_path: float | None = None) -> MCResult:
    """Monte Carlo of a pencil beam entering a slab ``0 < z < thickness`` (outside index 1 on
    both sides). Arguments as :func:`simulate_halfspace`, plus ``thickness`` [mm] > 0; the
    result's ``T_total`` is the weight escaping through the bottom."""
    return _simulate("simulate_slab", sigma_a, sigma_s, g, eta, thickness, photons, r_edges,
                     theta, xy_edges, seed, n_batches, pool_size, device, dtype,
                     roulette_threshold, roulette_chance, progress, max_iterations, compile,
                     events_per_call, workers, white_sigma_a, max_path)

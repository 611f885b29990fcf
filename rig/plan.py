"""A capture plan: turntable angles x wavelengths x laser grid points x exposures (+ dark frames).

Frames are numbered in capture order. For each angle come the dark frames (laser off, one per
exposure), then for each wavelength, for each grid point, the exposures: a *unit* is the set of
frames taken without touching the devices in between (one galvo position, or the darks).
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import CameraConfig, PlanConfig, TurntableConfig


@dataclass(frozen=True)
class FrameSpec:
    """One planned frame. Dark frames have ``wavelength_nm == 0`` and ``x == y == -1``."""

    index: int
    kind: str  # "light" or "dark"
    angle_index: int
    angle_deg: float
    wavelength_nm: int
    point_index: int
    x: int
    y: int
    exposure_index: int
    exposure_ms: float


@dataclass(frozen=True)
class Unit:
    """Consecutive frames ``start .. start + count - 1`` taken at one device setting."""

    kind: str
    angle_index: int
    wavelength_index: int  # -1 for darks
    point_index: int  # -1 for darks
    start: int
    count: int


class Plan:
    def __init__(self, cfg: PlanConfig):
        self.cfg = cfg
        self.angles = cfg.angles_deg
        self.wavelengths = cfg.wavelengths_nm
        self.points = cfg.points
        self.exposures = cfg.exposures_ms
        self.n_exp = len(self.exposures)
        self.n_dark = self.n_exp if cfg.dark_frames else 0
        self.per_wl = len(self.points) * self.n_exp
        self.block = self.n_dark + len(self.wavelengths) * self.per_wl
        self.n_frames = len(self.angles) * self.block

    def __len__(self) -> int:
        return self.n_frames

    def spec(self, i: int) -> FrameSpec:
        if not 0 <= i < self.n_frames:
            raise IndexError(f"Plan.spec(): frame index must be in [0, {self.n_frames}); got {i}")
        a, r = divmod(i, self.block)
        if r < self.n_dark:
            return FrameSpec(i, "dark", a, self.angles[a], 0, -1, -1, -1, r, self.exposures[r])
        w, r = divmod(r - self.n_dark, self.per_wl)
        p, e = divmod(r, self.n_exp)
        x, y = self.points[p]
        return FrameSpec(i, "light", a, self.angles[a], self.wavelengths[w], p, x, y, e,
                         self.exposures[e])

    def units(self):
        for a in range(len(self.angles)):
            base = a * self.block
            if self.n_dark:
                yield Unit("dark", a, -1, -1, base, self.n_dark)
            for w in range(len(self.wavelengths)):
                for p in range(len(self.points)):
                    yield Unit("light", a, w, p, base + self.n_dark + w * self.per_wl
                               + p * self.n_exp, self.n_exp)

    def estimate_s(self, camera: CameraConfig, turntable: TurntableConfig) -> float:
        """Seconds for the whole plan: frames at ``max(exposure, 1 / frame_rate)``, galvo settling,
        and turntable moves at ``speed_deg_s``."""
        period = 1.0 / camera.frame_rate_hz
        per_exp = [max(e / 1000.0, period) for e in self.exposures]
        frames = len(self.angles) * (
            (sum(per_exp) if self.n_dark else 0.0)
            + len(self.wavelengths) * len(self.points) * (sum(per_exp)
                                                          + self.cfg.settle_ms / 1000.0))
        moves, at = 0.0, 0.0
        for a in self.angles:
            d = abs(a - at)
            moves += min(d, 360.0 - d) / turntable.speed_deg_s
            at = a
        return frames + moves

    def describe(self, camera: CameraConfig, turntable: TurntableConfig) -> str:
        est = self.estimate_s(camera, turntable)
        xs = sorted({p[0] for p in self.points})
        ys = sorted({p[1] for p in self.points})
        frame_mb = camera.width * camera.height * 4 / 1e6
        lines = [
            f"angles:       {len(self.angles)} ({_short(self.angles)} deg)",
            f"wavelengths:  {len(self.wavelengths)} ({', '.join(map(str, self.wavelengths))} nm)"
            f" at {self.cfg.power_mw} mW",
            f"grid points:  {len(self.points)} (x {xs[0]}..{xs[-1]}, y {ys[0]}..{ys[-1]} steps)",
            f"exposures:    {self.n_exp} ({_short(self.exposures)} ms)",
            f"dark frames:  {self.n_dark} per angle",
            f"frames:       {self.n_frames} ({self.block} per angle)",
            f"duration:     about {format_duration(est)} at {camera.frame_rate_hz:g} fps, "
            f"turntable {turntable.speed_deg_s:g} deg/s",
            f"data:         up to {self.n_frames * frame_mb / 1e3:.1f} GB uncompressed "
            f"({camera.width}x{camera.height} float32)",
        ]
        return "\n".join(lines)


def _short(values) -> str:
    vals = [f"{v:g}" for v in values]
    return ", ".join(vals) if len(vals) <= 6 else ", ".join(vals[:3] + ["..."] + vals[-2:])


def format_duration(s: float) -> str:
    s = int(round(s))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + f"{h:d}:{m:02d}:{s:02d}"

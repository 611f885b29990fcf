"""Laser spots on the calibration board: where in the image the beam hits.

The board is printed black and white, so a spot's image is the beam's irradiance *times the
print's albedo*: its plain centroid is pulled towards the white side of every edge it straddles.
A lit frame of the same pose without the laser (the board frame) measures ``light x albedo`` per
pixel, so the spot is fitted as

    D(x) = S(x) - G0(x) ~= A * (B(x) - black) * exp(-1/2 (x - c)^T Sigma^-1 (x - c))

(``S``: the spot frame, ``G0``: the spot frames' background, ``B``: the board frame,
``black``: the sensor's black level; ``c``, ``A`` and the 2 x 2 ``Sigma`` free), by least
squares over a window around the brightest point, leaving out saturated pixels. The albedo
cancels (the light over the few pixels of a spot is uniform), and ``c`` is the beam's centre.

Spot frames are best taken in the dark (the spot then has the whole dynamic range); the
background ``G0`` is the per-pixel median of a pose's spot frames (:func:`background`): each
spot lights a different place, so the median is what lies under all of them (dark level, stray
light, ambient if any).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

__all__ = ["Spot", "locate_spot", "background", "noise_sigma"]


@dataclass(frozen=True)
class Spot:
    """One located spot (or why none was).

    Attributes:
        xy: ``(2,)`` pixel coordinates of the beam's centre (OpenCV's: pixel centres at
            integers), NaN when not found.
        reason: None when found, else why not (``"no spot"``, ``"at image edge"``, ``"fit
            failed"``, ``"dark board"``).
        peak_snr: the brightest smoothed difference over its noise.
        sigma_px: ``(2,)`` the fitted spot's std along its axes [px].
    """

    xy: np.ndarray
    reason: str | None
    peak_snr: float
    sigma_px: np.ndarray

    @property
    def ok(self) -> bool:
        return self.reason is None


def background(spot_frames) -> np.ndarray:
    """The per-pixel median of a pose's spot frames (at least 3): the image under the spots."""
    if len(spot_frames) < 3:
        raise ValueError(f"background(): need >= 3 spot frames of a pose; got {len(spot_frames)}")
    return np.median(np.stack([np.asarray(f, np.float32) for f in spot_frames]), axis=0)


def noise_sigma(diff) -> float:
    """Robust std of a difference image (1.4826 x the median absolute deviation)."""
    d = np.asarray(diff, np.float64).ravel()[::7]
    return float(1.4826 * np.median(np.abs(d - np.median(d)))) or 1.0


def _fail(reason, snr=0.0):
    return Spot(np.full(2, np.nan), reason, float(snr), np.full(2, np.nan))


def locate_spot(spot_frame, board_frame, background=0.0, *, black_level: float = 0.0,
                saturation: float | None = None, window_px: int = 8, min_snr: float = 8.0,
                noise: float | None = None) -> Spot:
    """Find the laser spot in ``spot_frame`` (module docstring).

    Args:
        spot_frame: ``(H, W)`` frame with the laser on [counts].
        board_frame: ``(H, W)`` the same pose lit, laser off: the albedo map [counts].
        background: ``(H, W)`` or a number, the spot frame without the spot
            (:func:`background`) [counts].
        black_level: the sensor's offset in ``board_frame`` [counts].
        saturation: counts at which a pixel clips (pixels at it are left out of the fit).
        window_px: half size of the fitted window [px].
        min_snr: the brightest point of the (1 px Gaussian) smoothed difference must stand this
            many noise stds above 0.
        noise: the std of ``spot_frame - background`` [counts] (default: estimated from it).
    """
    S = np.asarray(spot_frame, np.float64)
    B = np.asarray(board_frame, np.float64)
    D = S - np.asarray(background, np.float64)
    sd = noise if noise is not None else noise_sigma(D)
    # a 1 px Gaussian blur divides white noise by 2 sqrt(pi) sigma = 3.54
    Ds = cv2.GaussianBlur(D.astype(np.float32), (0, 0), 1.0)
    iy, ix = np.unravel_index(int(np.argmax(Ds)), Ds.shape)
    snr = float(Ds[iy, ix]) / (sd / 3.545)
    if snr < min_snr:
        return _fail("no spot", snr)
    h = int(window_px)
    H, W = D.shape
    if iy - h < 0 or ix - h < 0 or iy + h >= H or ix + h >= W:
        return _fail("at image edge", snr)
    sl = (slice(iy - h, iy + h + 1), slice(ix - h, ix + h + 1))
    d = D[sl]
    a = np.maximum(B[sl] - black_level, 0.0)
    if a.max() <= 3 * sd:
        return _fail("dark board", snr)
    use = np.ones_like(d, bool) if saturation is None else S[sl] < saturation - 0.5
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1].astype(np.float64)
    xu, yu, du, au = xx[use], yy[use], d[use], a[use]

    def model(p):
        cx, cy, log_amp, lsx, lsy, t = p
        sx, sy, rho = np.exp(lsx), np.exp(lsy), np.tanh(t)
        qx, qy = (xu - cx) / sx, (yu - cy) / sy
        q = (qx * qx - 2 * rho * qx * qy + qy * qy) / (1 - rho * rho)
        return np.exp(log_amp) * au * np.exp(-0.5 * q)

    w = np.maximum(d, 0.0) / np.maximum(a, 1e-9 + 0.05 * a.max())
    c0 = (np.sum(w * xx) / w.sum(), np.sum(w * yy) / w.sum()) if w.sum() > 0 else (0.0, 0.0)
    g0 = np.exp(-0.5 * ((xu - c0[0]) ** 2 + (yu - c0[1]) ** 2) / 1.5 ** 2)
    amp0 = max(float(np.sum(du * au * g0) / max(np.sum((au * g0) ** 2), 1e-12)), 1e-6)
    p0 = np.array([c0[0], c0[1], np.log(amp0), np.log(1.5), np.log(1.5), 0.0])
    lo = [-h, -h, -np.inf, np.log(0.2), np.log(0.2), -3.0]
    hi = [h, h, np.inf, np.log(h), np.log(h), 3.0]
    p0 = np.clip(p0, np.add(lo, 1e-6), np.subtract(hi, 1e-6))
    try:
        r = least_squares(lambda p: (model(p) - du) / sd, p0, bounds=(lo, hi), max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return _fail("fit failed", snr)
    cx, cy, _, lsx, lsy, _ = r.x
    sig = np.exp([lsx, lsy])
    if not (r.success and np.all(np.isfinite(r.x)) and abs(cx) < h - 1 and abs(cy) < h - 1
            and 0.25 < sig.min() and sig.max() < 0.95 * h):
        return _fail("fit failed", snr)
    return Spot(np.array([ix + cx, iy + cy]), None, snr, sig)

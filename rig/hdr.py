"""HDR: merge an exposure bracket of linear frames into one float frame.

For exposures ``t_k`` with frames ``Z_k`` (counts) and dark frames ``D_k`` (same exposure, laser
off), each unclipped pixel estimates the irradiance as ``(Z_k - D_k) / t_k`` (counts per ms). Shot
noise makes the variance of that estimate proportional to ``1 / t_k``, so the estimates are
averaged with weights ``t_k`` (inverse variance; Debevec & Malik 1997 with a linear response and a
box weight). A pixel at or above ``saturation_fraction * saturation`` in a frame is left out of
that frame; a pixel clipped in every frame takes the shortest exposure's value, a lower bound, and
is marked unobserved in the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import RigValueError


@dataclass(frozen=True)
class HDRFrame:
    """The merge of one bracket.

    Attributes:
        radiance: ``(H, W)`` float32, counts per ms of exposure (dark-subtracted).
        observed: ``(H, W)`` bool, False where every exposure was clipped.
        n_used: ``(H, W)`` uint8, how many exposures contributed.
    """

    radiance: np.ndarray
    observed: np.ndarray
    n_used: np.ndarray


def merge_brackets(frames, exposures_ms, *, saturation: float, darks=None,
                   saturation_fraction: float = 0.98) -> HDRFrame:
    """Merge linear frames taken at different exposures.

    Args:
        frames: sequence of ``(H, W)`` arrays in counts, one per exposure.
        exposures_ms: the exposures, same length, each > 0.
        saturation: the clipping level in counts.
        darks: ``None`` or a sequence of ``(H, W)`` dark frames, one per exposure.
        saturation_fraction: pixels at or above ``saturation_fraction * saturation`` are clipped.

    Returns:
        :class:`HDRFrame`.
    """
    fn = "merge_brackets()"
    frames = [np.asarray(f, dtype=np.float64) for f in frames]
    t = [float(e) for e in exposures_ms]
    if not frames or len(frames) != len(t):
        raise RigValueError(f"{fn}: frames and exposures_ms must be non-empty and equally long; "
                            f"got {len(frames)} and {len(t)}")
    shape = frames[0].shape
    if len(shape) != 2 or any(f.shape != shape for f in frames):
        raise RigValueError(f"{fn}: frames must all be (H, W) of one shape; got "
                            f"{[f.shape for f in frames]}")
    if any(not np.isfinite(e) or e <= 0 for e in t):
        raise RigValueError(f"{fn}: exposures_ms must be > 0; got {t}")
    if not saturation > 0:
        raise RigValueError(f"{fn}: saturation must be > 0; got {saturation}")
    if not 0 < saturation_fraction <= 1:
        raise RigValueError(f"{fn}: saturation_fraction must be in (0, 1]; got "
                            f"{saturation_fraction}")
    if darks is None:
        darks = [np.zeros(shape)] * len(frames)
    else:
        darks = [np.asarray(d, dtype=np.float64) for d in darks]
        if len(darks) != len(frames) or any(d.shape != shape for d in darks):
            raise RigValueError(f"{fn}: darks must be one (H, W) frame per exposure; got "
                                f"{[d.shape for d in darks]}")
    clip = saturation_fraction * saturation
    num = np.zeros(shape)
    den = np.zeros(shape)
    n_used = np.zeros(shape, dtype=np.uint8)
    for z, d, tk in zip(frames, darks, t, strict=True):
        ok = z < clip
        # Weighted sum of t_k * (Z - D) / t_k = (Z - D); weights sum to sum(t_k).
        num += np.where(ok, z - d, 0.0)
        den += np.where(ok, tk, 0.0)
        n_used += ok
    observed = den > 0
    k = int(np.argmin(t))
    fallback = (frames[k] - darks[k]) / t[k]
    radiance = np.where(observed, num / np.where(observed, den, 1.0), fallback)
    return HDRFrame(radiance.astype(np.float32), observed, n_used)

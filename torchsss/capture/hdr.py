"""HDR merge of one exposure bracket with a per-pixel noise sigma (the resampling's first step).

For exposures ``t_k`` [ms] with raw frames ``Z_k`` and dark frames ``D_k`` (same exposure, laser
off) [counts], each frame estimates the radiance as ``r_k = S_k / t_k`` with ``S_k = Z_k - D_k``
(counts per ms). The sensor model (:class:`SensorNoise`: gain ``g`` [e- per count], read noise
``sigma_r`` [counts]) gives each estimate's variance::

    var_k = (max(S_k, 0) / g + sigma_r^2 + 1/12 + var_dark) / t_k^2        (shot + read + rounding)

where ``var_dark = sigma_r^2 + 1/12`` (one dark frame subtracted). The frames are averaged with
weights ``w_k = h_sat(Z_k) h_low(S_k) / var_k`` (inverse variance, Debevec & Malik 1997 with a
linear response), the tapers falling to zero

- near saturation: ``h_sat`` is 1 below ``taper_start`` x saturation and falls linearly to 0 at
  ``saturation_fraction`` x saturation; a frame at or above that level is clipped (weight 0);
- near the noise floor: ``h_low = clip(S_k / (low_sigmas sigma_r), 1e-3, 1)``, so a frame whose
  signal is within the read noise counts only when no longer exposure is usable.

To keep the weights independent of each frame's own noise (a weight that follows the noise
biases the mean), ``S_k`` in the tapers and variances is the *expected* signal ``r0 t_k`` from a
first pass: :func:`rig.hdr.merge_brackets` (box weights ``t_k`` over the unclipped frames);
what is left is a bias of about -0.07 sigma for pixels below 1 count per ms (measured on a
known radiance, tests/test_capture_resample.py).
The merged radiance ``r = sum w_k r_k / sum w_k`` has the variance
``sum w_k^2 var_k / (sum w_k)^2``. A pixel clipped in every exposure is flagged
(``saturated``): its radiance is the shortest exposure's value, a lower bound, with sigma inf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchsss.capture.errors import CalibrationError

__all__ = ["SensorNoise", "MergedBracket", "merge_bracket"]


@dataclass(frozen=True)
class SensorNoise:
    """The camera's noise: ``gain_e_per_count`` electrons per count (shot noise: a signal of
    ``S`` counts has variance ``S / gain``) and ``read_noise_counts`` RMS."""

    gain_e_per_count: float = 1.0
    read_noise_counts: float = 3.0

    def __post_init__(self):
        for name in ("gain_e_per_count", "read_noise_counts"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise CalibrationError(f"SensorNoise(): {name} must be a finite number > 0; "
                                       f"got {v!r}")


@dataclass(frozen=True)
class MergedBracket:
    """The merge of one bracket (arrays of the frames' shape).

    Attributes:
        radiance: float32 counts per ms, dark-subtracted.
        sigma: float32 its noise std (counts per ms; inf where ``saturated``).
        saturated: bool, clipped in every exposure (radiance is a lower bound).
        n_used: uint8, exposures with a non-zero weight.
    """

    radiance: np.ndarray
    sigma: np.ndarray
    saturated: np.ndarray
    n_used: np.ndarray


def merge_bracket(frames, exposures_ms, *, saturation: float, noise: SensorNoise,
                  darks=None, dark_level: float | None = None,
                  saturation_fraction: float = 0.98, taper_start: float = 0.85,
                  low_sigmas: float = 3.0) -> MergedBracket:
    """Merge the frames of one exposure bracket (module docstring).

    Args:
        frames: ``K`` arrays of one shape, raw counts.
        exposures_ms: ``K`` exposures > 0 [ms].
        saturation: the clipping level [counts].
        noise: the sensor's :class:`SensorNoise`.
        darks: ``K`` dark frames (same exposures), or None with ``dark_level`` (a constant
            offset [counts], e.g. the black level; its noise is then not added).
        saturation_fraction: frames at or above this fraction of ``saturation`` are clipped.
        taper_start: where the weight starts falling towards saturation (fraction).
        low_sigmas: the noise-floor taper reaches 1 at this many read-noise sigmas of signal.

    Returns:
        :class:`MergedBracket`.
    """
    from rig.hdr import merge_brackets

    fn = "merge_bracket()"
    Z = [np.asarray(f, np.float32) for f in frames]
    t = np.asarray([float(e) for e in exposures_ms], np.float64)
    if not Z or len(Z) != t.size:
        raise CalibrationError(f"{fn}: frames and exposures_ms must be non-empty and equally "
                               f"long; got {len(Z)} and {t.size}")
    if not np.all(np.isfinite(t) & (t > 0)):
        raise CalibrationError(f"{fn}: exposures_ms must be > 0; got {t.tolist()}")
    if not 0 < taper_start < saturation_fraction <= 1:
        raise CalibrationError(f"{fn}: need 0 < taper_start < saturation_fraction <= 1; got "
                               f"{taper_start}, {saturation_fraction}")
    if darks is None:
        if dark_level is None:
            raise CalibrationError(f"{fn}: give darks (one per exposure) or dark_level")
        D = [np.full_like(Z[0], float(dark_level))] * len(Z)
        var_dark = 0.0
    else:
        D = [np.asarray(d, np.float32) for d in darks]
        if len(D) != len(Z) or any(d.shape != Z[0].shape for d in D):
            raise CalibrationError(f"{fn}: darks must be one frame per exposure of the frames' "
                                   f"shape; got {[d.shape for d in D]}")
        var_dark = noise.read_noise_counts ** 2 + 1.0 / 12.0
    # first pass: box weights over the unclipped frames (rig's merge), the expected signal
    first = merge_brackets(Z, t, saturation=saturation, darks=D,
                           saturation_fraction=saturation_fraction)
    r0 = np.maximum(first.radiance, 0.0)
    clip = saturation_fraction * saturation
    hi0 = taper_start * saturation
    var_read = noise.read_noise_counts ** 2 + 1.0 / 12.0 + var_dark
    low_scale = low_sigmas * noise.read_noise_counts
    num = np.zeros(Z[0].shape, np.float64)
    den = np.zeros(Z[0].shape, np.float64)
    var_num = np.zeros(Z[0].shape, np.float64)
    n_used = np.zeros(Z[0].shape, np.uint8)
    for z, d, tk in zip(Z, D, t, strict=True):
        s_exp = r0 * tk  # expected signal [counts]
        # variance of r_k = S_k / t_k: shot + read + rounding + the dark frame's own noise
        var_k = (s_exp / noise.gain_e_per_count + var_read) / (tk * tk)
        h_sat = np.clip((clip - (s_exp + d)) / (clip - hi0), 0.0, 1.0)
        h_low = np.clip(s_exp / low_scale, 1e-3, 1.0)
        w = np.where(z < clip, h_sat * h_low / var_k, 0.0)
        # a frame unclipped but past the taper (its expected level) keeps a tiny weight, so a
        # pixel that only such a frame measures is not lost
        w = np.where((z < clip) & (w == 0.0), 1e-6 / var_k, w)
        num += w * ((z - d) / tk)
        den += w
        var_num += w * w * var_k
        n_used += (w > 0).astype(np.uint8)
    saturated = den <= 0
    ok = ~saturated
    r = np.where(ok, num / np.where(ok, den, 1.0), first.radiance)
    sig = np.where(ok, np.sqrt(var_num / np.where(ok, den * den, 1.0)), np.inf)
    return MergedBracket(r.astype(np.float32), sig.astype(np.float32), saturated, n_used)

"""The capture model: which texels a camera sees, where the laser hits, and an HDR camera's noise.

- :func:`visible_texels`: texels seen by at least one of a set of views (orthographic directions,
  a turntable ring by default), facing the view and not occluded (ray cast through the mesh).
- :func:`blue_noise_texels`: laser hit points spread evenly over the surface (farthest-point
  sampling in 3-D, seeded).
- :class:`HDRCamera`: photon shot noise, read noise, a dynamic range of 1:1e6 with clipping at
  saturation (masked: the value is unknown) and at the noise floor (reported as 0 with sigma =
  the floor), a per-texel noise sigma, unseen texels masked. The noiseless response is the truth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from torchsss._checks import TorchSSSValueError


def turntable_views(n_azimuth: int = 8, elevations_deg=(20.0, 55.0)) -> np.ndarray:
    """``(V, 3)`` unit directions from the object towards the camera: ``n_azimuth`` turntable
    positions at each elevation above the horizon (none from below: the base is unseen)."""
    dirs = []
    for el in elevations_deg:
        e = np.deg2rad(el)
        for k in range(n_azimuth):
            a = 2 * np.pi * k / n_azimuth
            dirs.append([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return np.asarray(dirs)


def visible_texels(atlas, mesh=None, view_dirs=None, max_angle_deg: float = 75.0,
                   chunk: int = 50_000) -> np.ndarray:
    """``(H, W)`` bool: valid texels that some view sees.

    A texel is seen from direction ``d`` (object to camera, orthographic) when ``n . d >=
    cos(max_angle_deg)`` and, if ``mesh`` is given, the ray from the texel towards the camera
    hits nothing (origins offset by 1e-3 of the mesh size along ``d``: a ray starting on the
    surface hits its own triangle).
    """
    views = turntable_views() if view_dirs is None else np.asarray(view_dirs, np.float64)
    views = views / np.linalg.norm(views, axis=1, keepdims=True)
    mask = np.asarray(atlas.mask, bool)
    valid = np.flatnonzero(mask.reshape(-1))
    pos = np.asarray(atlas.position, np.float64).reshape(-1, 3)[valid]
    nrm = np.asarray(atlas.normal, np.float64).reshape(-1, 3)[valid]
    seen = np.zeros(valid.size, bool)
    cmin = np.cos(np.deg2rad(max_angle_deg))
    eps = 1e-3 * (float(np.ptp(pos, axis=0).max()) if valid.size else 1.0)
    for d in views:
        cand = np.nonzero((nrm @ d >= cmin) & ~seen)[0]
        if mesh is not None and cand.size:
            hit = np.zeros(cand.size, bool)
            for s in range(0, cand.size, chunk):
                sl = cand[s:s + chunk]
                o = pos[sl] + eps * d
                hit[s:s + chunk] = mesh.ray.intersects_any(o, np.broadcast_to(d, o.shape).copy())
            cand = cand[~hit]
        seen[cand] = True
    out = np.zeros(mask.size, bool)
    out[valid[seen]] = True
    return out.reshape(mask.shape)


def blue_noise_texels(positions, count: int, seed: int = 0) -> np.ndarray:
    """Indices of ``count`` points of ``positions (T, 3)`` spread evenly (greedy farthest-point
    sampling from a seeded random start): a blue-noise set of laser hits."""
    p = np.asarray(positions, np.float64)
    if not (isinstance(count, (int, np.integer)) and 1 <= count <= len(p)):
        raise TorchSSSValueError(
            f"blue_noise_texels(): count must be an int in [1, {len(p)}] (the candidate "
            f"texels); got {count!r}"
        )
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(p)))]
    d2 = np.sum((p - p[chosen[0]]) ** 2, axis=1)
    for _ in range(count - 1):
        # break ties at random so regular grids do not give a biased pattern
        far = np.flatnonzero(d2 >= d2.max() * (1 - 1e-12))
        k = int(far[rng.integers(far.size)])
        chosen.append(k)
        d2 = np.minimum(d2, np.sum((p - p[k]) ** 2, axis=1))
    return np.asarray(chosen, dtype=np.int64)


@dataclass(frozen=True)
class HDRCamera:
    """A high-dynamic-range camera looking at the impulse response (in texture space).

    The merged HDR signal holds ``full_well_e`` photoelectrons at saturation; the read-noise
    floor is ``full_well_e / dynamic_range`` electrons (so the usable range is 1:dynamic_range).
    Exposure: saturation sits at ``headroom`` times the brightest noiseless texel of each impulse
    (auto-exposure; default 1.25, so noise rarely pushes the hit texel over full well and it is
    measured, not masked), or at the fixed ``saturation`` [W mm^-2] when given.

    Per texel, with gain ``g = full_well_e / saturation`` [e per W mm^-2]:
    ``counts = Poisson(g * truth) + Normal(0, read_noise_e)``, ``measured = counts / g``.
    Saturated texels (counts >= full well) are masked and keep the saturation level as their
    response (a lower bound: the dataset marks the impulse ``"censored"``); texels below the
    noise floor are reported as 0 with sigma equal to the floor; the others carry
    ``sigma = sqrt(max(measured, 0) / g + floor^2)``, the std a pipeline estimates from the data.
    """

    full_well_e: float = 1.0e6
    dynamic_range: float = 1.0e6
    headroom: float = 1.25
    saturation: float | None = None

    def __post_init__(self):
        for name in ("full_well_e", "dynamic_range", "headroom"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise TorchSSSValueError(f"HDRCamera(): {name} must be > 0; got {v}")
        if self.dynamic_range > self.full_well_e:
            raise TorchSSSValueError(
                "HDRCamera(): dynamic_range must be <= full_well_e (read noise >= 1 e); got "
                f"{self.dynamic_range} > {self.full_well_e}"
            )
        if self.saturation is not None and not (np.isfinite(self.saturation)
                                                and self.saturation > 0):
            raise TorchSSSValueError(
                f"HDRCamera(): saturation must be None or > 0; got {self.saturation}"
            )

    @property
    def read_noise_e(self) -> float:
        return self.full_well_e / self.dynamic_range

    def saturation_level(self, truth, visible=None) -> float:
        """Saturation [W mm^-2] for this impulse."""
        if self.saturation is not None:
            return float(self.saturation)
        t = np.asarray(truth, np.float64)
        vals = t[np.asarray(visible, bool)] if visible is not None else t.ravel()
        peak = float(vals.max()) if vals.size else 0.0
        return self.headroom * peak if peak > 0 else 1.0

    def capture(self, truth, visible, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Simulate one HDR measurement of ``truth (H, W)`` [W mm^-2].

        Args:
            truth: noiseless exitance per texel.
            visible: ``(H, W)`` bool, texels some view sees (others are masked).
            rng: the generator (seed it per impulse for reproducible, resumable datasets).

        Returns:
            dict of ``response``, ``sigma`` (float32, W mm^-2), ``mask`` (bool), and scalars
            ``saturation``, ``noise_floor`` (W mm^-2) and ``saturated``, ``below_floor`` counts.
        """
        t = np.asarray(truth, np.float64)
        vis = np.asarray(visible, bool)
        if t.shape != vis.shape:
            raise TorchSSSValueError(
                f"HDRCamera.capture(): truth and visible must have the same shape; got "
                f"{t.shape} and {vis.shape}"
            )
        if not np.all(np.isfinite(t)) or np.any(t < 0):
            raise TorchSSSValueError("HDRCamera.capture(): truth must be finite and >= 0")
        sat = self.saturation_level(t, vis)
        gain = self.full_well_e / sat
        floor = sat / self.dynamic_range  # read noise in response units
        # photon shot noise (Poisson) + read noise (Gaussian), in electrons
        counts = rng.poisson(t * gain).astype(np.float64)
        counts += rng.normal(0.0, self.read_noise_e, size=t.shape)
        measured = counts / gain
        saturated = counts >= self.full_well_e
        below = measured < floor
        resp = np.where(below, 0.0, np.minimum(measured, sat))
        sigma = np.sqrt(np.maximum(resp, 0.0) / gain + floor * floor)
        mask = vis & ~saturated
        # a saturated texel keeps its clip level, the lower bound a censored impulse stores
        resp = np.where(mask, resp, np.where(vis & saturated, sat, 0.0))
        sigma = np.where(mask, sigma, 0.0)
        return {"response": resp.astype(np.float32), "sigma": sigma.astype(np.float32),
                "mask": mask, "saturation": sat, "noise_floor": floor,
                "saturated": int((saturated & vis).sum()), "below_floor": int((below & mask).sum())}

    def to_dict(self) -> dict:
        return asdict(self)


__all__ = ["HDRCamera", "visible_texels", "blue_noise_texels", "turntable_views"]

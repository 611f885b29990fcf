"""The laser projector's ray model: galvo steps ``(s_x, s_y)`` -> a ray in the camera frame.

A two-mirror galvanometer scanner (the model of Manakov et al. 2011, "A mathematical model and
calibration procedure for galvanometric laser scanning systems", reduced to what a laser-spot
calibration constrains). In the projector frame (z: the beam at the centre step):

- each axis's optical deflection angle is a smooth function of its own step, a polynomial with no
  constant term in the normalized step ``u = (s_x - c_x) / h_x``, ``w = (s_y - c_y) / h_y``::

      alpha_x(u) = sum_k a_k u^k,    alpha_y(w) = sum_k b_k w^k     [rad], k = 1..degree

- the first (x) mirror pivots at the origin and turns the beam in the x-z plane, direction
  ``(sin alpha_x, 0, cos alpha_x)``; the second (y) mirror, ``e`` mm further along z (the mirror
  separation), turns it about the x axis. The beam leaves the second mirror at
  ``q = (e tan alpha_x, 0, e)`` in direction
  ``d = (sin alpha_x, cos alpha_x sin alpha_y, cos alpha_x cos alpha_y)``.
  With ``e != 0`` the rays do not share one centre (the pincushion of real scanners).

In the camera frame: origin ``o = R q + t``, direction ``R d`` (``R``, ``t``: the projector's
pose, ``R_cam_from_projector`` and ``origin_mm``, the first mirror's pivot).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from torchsss.capture.errors import CalibrationError

__all__ = ["GalvoModel", "GALVO_MODEL", "STEP_CENTER", "STEP_HALF_RANGE"]

GALVO_MODEL = "two-mirror-galvo/1"
#: the projector's DAC range is 0..4095 a side (rig/PROTOCOL.md, GALVO)
STEP_CENTER = (2047.5, 2047.5)
STEP_HALF_RANGE = (2047.5, 2047.5)


@dataclass(frozen=True)
class GalvoModel:
    """Galvo steps -> laser rays (module docstring). Angles in rad, lengths in mm.

    Attributes:
        R_cam_from_projector: ``(3, 3)`` rotation, projector frame -> camera frame.
        origin_mm: ``(3,)`` the first mirror's pivot in the camera frame.
        mirror_separation_mm: ``e``.
        angle_x, angle_y: polynomial coefficients ``a_1..a_n``, ``b_1..b_n`` [rad].
        step_center, step_half_range: the step normalization ``u = (s - c) / h`` per axis.
    """

    R_cam_from_projector: np.ndarray
    origin_mm: np.ndarray
    mirror_separation_mm: float
    angle_x: tuple[float, ...]
    angle_y: tuple[float, ...]
    step_center: tuple[float, float] = STEP_CENTER
    step_half_range: tuple[float, float] = STEP_HALF_RANGE
    model: str = field(default=GALVO_MODEL)

    def __post_init__(self):
        R = np.asarray(self.R_cam_from_projector, np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or \
                np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise CalibrationError(f"GalvoModel(): R_cam_from_projector must be a rotation; got "
                                   f"{R.tolist()}")
        o = np.asarray(self.origin_mm, np.float64).ravel()
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise CalibrationError(f"GalvoModel(): origin_mm must be 3 finite numbers; got "
                                   f"{o.tolist()}")
        for name in ("angle_x", "angle_y"):
            c = tuple(float(v) for v in getattr(self, name))
            if not c or not all(np.isfinite(c)):
                raise CalibrationError(f"GalvoModel(): {name} must be >= 1 finite coefficients; "
                                       f"got {list(c)}")
            object.__setattr__(self, name, c)
        if self.model != GALVO_MODEL:
            raise CalibrationError(f"GalvoModel(): model must be {GALVO_MODEL!r}; got "
                                   f"{self.model!r}")
        if not np.isfinite(self.mirror_separation_mm):
            raise CalibrationError(f"GalvoModel(): mirror_separation_mm must be finite; got "
                                   f"{self.mirror_separation_mm}")
        for name in ("step_center", "step_half_range"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not all(np.isfinite(v)) or \
                    (name == "step_half_range" and min(v) <= 0):
                raise CalibrationError(f"GalvoModel(): {name} must be 2 finite numbers"
                                       f"{' > 0' if name == 'step_half_range' else ''}; got "
                                       f"{list(v)}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "R_cam_from_projector", R)
        object.__setattr__(self, "origin_mm", o)
        object.__setattr__(self, "mirror_separation_mm", float(self.mirror_separation_mm))

    def normalized_steps(self, steps) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(steps, np.float64).reshape(-1, 2)
        return ((s[:, 0] - self.step_center[0]) / self.step_half_range[0],
                (s[:, 1] - self.step_center[1]) / self.step_half_range[1])

    def angles(self, steps) -> tuple[np.ndarray, np.ndarray]:
        """``(alpha_x, alpha_y)`` [rad], each ``(N,)``, for ``(N, 2)`` steps."""
        u, w = self.normalized_steps(steps)
        return _poly(self.angle_x, u), _poly(self.angle_y, w)

    def rays(self, steps) -> tuple[np.ndarray, np.ndarray]:
        """``(origins (N, 3) [mm], directions (N, 3) unit)`` in the camera frame."""
        ax, ay = self.angles(steps)
        q, d = _mirror_rays(ax, ay, self.mirror_separation_mm)
        R = self.R_cam_from_projector
        return q @ R.T + self.origin_mm, d @ R.T

    def to_dict(self) -> dict:
        return {"model": self.model, "R_cam_from_projector": self.R_cam_from_projector.tolist(),
                "origin_mm": self.origin_mm.tolist(),
                "mirror_separation_mm": self.mirror_separation_mm,
                "angle_x_rad": list(self.angle_x), "angle_y_rad": list(self.angle_y),
                "step_center": list(self.step_center),
                "step_half_range": list(self.step_half_range)}

    @classmethod
    def from_dict(cls, d: dict) -> GalvoModel:
        return cls(d["R_cam_from_projector"], d["origin_mm"], d["mirror_separation_mm"],
                   tuple(d["angle_x_rad"]), tuple(d["angle_y_rad"]), tuple(d["step_center"]),
                   tuple(d["step_half_range"]), d["model"])


def _poly(coeffs, u):
    """``sum_k c_k u^k`` for k = 1..n (no constant term)."""
    out = np.zeros_like(u)
    for c in reversed(coeffs):
        out = (out + c) * u
    return out


def _mirror_rays(ax, ay, e):
    """Projector-frame exit points ``q`` and directions ``d`` of the two-mirror model."""
    ca = np.cos(ax)
    q = np.stack([e * np.tan(ax), np.zeros_like(ax), np.full_like(ax, e)], axis=1)
    d = np.stack([np.sin(ax), ca * np.sin(ay), ca * np.cos(ay)], axis=1)
    return q, d


def point_ray_residual(points, origins, directions) -> np.ndarray:
    """``(N, 3)`` the part of ``points - origins`` perpendicular to the unit ``directions``:
    each point's offset from its ray [mm]."""
    v = np.asarray(points) - origins
    return v - np.sum(v * directions, axis=1, keepdims=True) * directions

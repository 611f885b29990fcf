"""``calibration.json``: the rig's calibration as one versioned file, validated on read.

What it holds (all lengths mm, angles rad unless the name ends in ``_deg``, pixels in OpenCV's
convention: the centre of pixel (row i, column j) at (u, v) = (j, i)):

- ``camera``: ``image_size`` [W, H], ``K``, ``dist`` (OpenCV's ``k1 k2 p1 p2 k3``), with the
  reprojection error overall and per frame;
- ``turntable``: the rotation axis in the camera frame (``axis_direction``, unit, and
  ``axis_point_mm``) and ``T_cam_from_turntable``: the turntable frame when the table reads 0
  degrees. Its z axis is the rotation axis, oriented so that a reading of ``+a`` degrees turns
  the table's contents by ``+a`` about z (right-handed); its origin is the point of the axis
  nearest the calibration board's centre, moved ``board_height_mm`` along the axis towards the
  board's back (its thickness: the origin is then on the table top when the board lay flat on
  it); its x axis is
  the board's x axis at reading 0, made perpendicular to z. A point ``X_t`` fixed on the table
  is at ``T_cam_from_turntable @ Rz(angle) @ X_t`` in the camera frame
  (:meth:`Calibration.camera_from_turntable`);
- ``projector``: the galvo ray model (:class:`~torchsss.capture.galvo.GalvoModel`), steps ->
  rays in the camera frame, with its residuals in mm at the calibration board;
- ``object``: ``T_turntable_from_mesh``, the object's mesh pose on the table. It is *given by the
  user* (``torchsss calibrate --mesh-pose``, or ``frames.json``'s ``object``), not measured from
  markers; without it the identity (``source: "default"``: mesh coordinates are turntable
  coordinates).

:func:`read_calibration` checks every field and raises :class:`CalibrationError` with one line
naming the field and its value (``calibration.json: camera.K must be ...; got ...``);
:func:`write_calibration` validates first and writes atomically.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchsss.capture.board import BoardSpec
from torchsss.capture.errors import CalibrationError
from torchsss.capture.galvo import GALVO_MODEL, GalvoModel
from torchsss.capture.pinhole import DIST_LENGTHS, CameraModel
from torchsss.io.files import write_json

__all__ = ["Calibration", "TurntablePose", "read_calibration", "write_calibration",
           "validate_calibration", "CALIBRATION_FORMAT", "CALIBRATION_VERSION", "UNITS"]

CALIBRATION_FORMAT = "torchsss-calibration"
CALIBRATION_VERSION = 1
UNITS = {"length": "mm", "angle": "rad (suffix _deg: degrees)", "pixel": "px (OpenCV: pixel "
         "centres at integers)", "galvo_step": "DAC step (0..4095)"}
CONVENTIONS = {
    "camera_frame": "OpenCV: x right, y down, z forward; mm",
    "turntable_frame": "z: the rotation axis, a reading of +a degrees turns the table's contents "
                       "by +a about z (right-handed); origin: the axis point nearest the board "
                       "centre at reading 0, moved board_height_mm along the axis towards the "
                       "board's back (onto the table top); x: the board's x at reading 0, "
                       "perpendicular to z",
    "camera_from_turntable": "X_cam = T_cam_from_turntable @ Rz(angle) @ X_turntable",
    "projector": "two-mirror galvo: see torchsss.capture.galvo; rays in the camera frame",
    "object": "X_turntable = T_turntable_from_mesh @ X_mesh (given by the user, not measured)",
}


@dataclass(frozen=True)
class TurntablePose:
    """The turntable axis in the camera frame and its frame at reading 0 (module docstring)."""

    axis_direction: np.ndarray
    axis_point_mm: np.ndarray
    T_cam_from_turntable: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """Everything in ``calibration.json`` (module docstring).

    Attributes:
        camera: :class:`~torchsss.capture.pinhole.CameraModel`.
        turntable: :class:`TurntablePose`.
        projector: :class:`~torchsss.capture.galvo.GalvoModel`.
        T_turntable_from_mesh: ``(4, 4)``.
        mesh_pose_source: ``"user"`` or ``"default"``.
        board: the board used.
        reports: per section (``camera``, ``turntable``, ``projector``) the fit figures
            (reprojection errors, residuals, views used and rejected).
        source: where the frames came from (``frames``, ``frames_sha256``, ``session_id``, ...).
    """

    camera: CameraModel
    turntable: TurntablePose
    projector: GalvoModel
    T_turntable_from_mesh: np.ndarray
    mesh_pose_source: str
    board: BoardSpec
    reports: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)

    def camera_from_turntable(self, angle_deg: float) -> np.ndarray:
        """``(4, 4)`` turntable frame -> camera frame at the table reading ``angle_deg``."""
        a = math.radians(float(angle_deg))
        Rz = np.eye(4)
        Rz[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        return self.turntable.T_cam_from_turntable @ Rz

    def camera_from_mesh(self, angle_deg: float) -> np.ndarray:
        """``(4, 4)`` mesh coordinates -> camera frame at the table reading ``angle_deg``."""
        return self.camera_from_turntable(angle_deg) @ self.T_turntable_from_mesh

    def check_image_size(self, width: int, height: int, where: str = "frames") -> None:
        """Raise :class:`CalibrationError` unless ``where`` has this calibration's image size."""
        if (int(width), int(height)) != tuple(self.camera.image_size):
            raise CalibrationError(f"{where} are {width}x{height} px but the calibration's camera "
                                   f"is {self.camera.image_size[0]}x{self.camera.image_size[1]} "
                                   f"px (a calibration of another camera?)")

    def to_dict(self) -> dict:
        rep = self.reports
        tt = self.turntable
        return {
            "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "units": dict(UNITS),
            "conventions": dict(CONVENTIONS), "source": dict(self.source),
            "board": self.board.to_dict(),
            "camera": {**self.camera.to_dict(), **rep.get("camera", {})},
            "turntable": {"axis_direction": tt.axis_direction.tolist(),
                          "axis_point_mm": tt.axis_point_mm.tolist(),
                          "T_cam_from_turntable": tt.T_cam_from_turntable.tolist(),
                          **rep.get("turntable", {})},
            "projector": {**self.projector.to_dict(), **rep.get("projector", {})},
            "object": {"T_turntable_from_mesh": np.asarray(self.T_turntable_from_mesh).tolist(),
                       "source": self.mesh_pose_source},
        }


# -- validation --------------------------------------------------------------------------------

_CAMERA_REPORT = {"reprojection_rms_px", "views", "rejected", "std"}
_TURNTABLE_REPORT = {"board_height_mm", "reprojection_rms_px", "views", "angles_deg",
                     "rejected", "axis_std_deg"}
_PROJECTOR_REPORT = {"residual_rms_mm", "residual_max_mm", "residual_p95_mm", "spots_used",
                     "spots_dropped", "poses", "per_pose_rms_mm", "polynomial_degree"}
_TOP = {"format", "version", "units", "conventions", "source", "board", "camera", "turntable",
        "projector", "object"}


class _V:
    """Field checks that name the field: ``<where>: <field> must <rule>; got <value>``."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, name, rule, value):
        v = repr(value)
        raise CalibrationError(f"{self.where}: {name} must {rule}; got "
                               f"{v if len(v) <= 120 else v[:117] + '...'}")

    def obj(self, d, name, required: set, optional: set = frozenset()):
        if not isinstance(d, dict):
            self.fail(name, "be an object", d)
        for k in sorted(required):
            if k not in d:
                raise CalibrationError(f"{self.where}: {name}.{k} is missing")
        extra = sorted(set(d) - required - set(optional))
        if extra:
            raise CalibrationError(f"{self.where}: {name} has an unknown key {extra[0]!r}")
        return d

    def num(self, v, name, lo=-math.inf, lo_open=False):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if ok and (v <= lo if lo_open else v < lo):
            ok = False
        if not ok:
            rule = "be a finite number" + (f" {'>' if lo_open else '>='} {lo:g}"
                                           if lo > -math.inf else "")
            self.fail(name, rule, v)
        return float(v)

    def arr(self, v, name, shape):
        try:
            a = np.asarray(v, np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != shape or not np.all(np.isfinite(a)):
            self.fail(name, f"be {'x'.join(map(str, shape))} finite numbers", v)
        return a

    def rigid(self, v, name):
        T = self.arr(v, name, (4, 4))
        R = T[:3, :3]
        if not (np.abs(R.T @ R - np.eye(3)).max() < 1e-6 and np.linalg.det(R) > 0
                and np.array_equal(T[3], [0, 0, 0, 1])):
            self.fail(name, "be a rigid 4x4 transform (orthonormal rotation, det +1, last row "
                      "0 0 0 1)", v)
        return T

    def rotation(self, v, name):
        R = self.arr(v, name, (3, 3))
        if not (np.abs(R.T @ R - np.eye(3)).max() < 1e-6 and np.linalg.det(R) > 0):
            self.fail(name, "be a rotation matrix (orthonormal, det +1)", v)
        return R

    def report_views(self, v, name):
        if not isinstance(v, dict):
            self.fail(name, "be an object of frame -> rms px", v)
        for k, x in v.items():
            self.num(x, f"{name}[{k!r}]", 0.0)


def validate_calibration(d, where: str = "calibration.json") -> Calibration:
    """Check a ``calibration.json`` document and build the :class:`Calibration`; any problem is
    a :class:`CalibrationError` naming the field and its value."""
    V = _V(where)
    V.obj(d, "the document", _TOP)
    if d["format"] != CALIBRATION_FORMAT:
        V.fail("format", f"be {CALIBRATION_FORMAT!r}", d["format"])
    if d["version"] != CALIBRATION_VERSION or isinstance(d["version"], bool):
        V.fail("version", f"be {CALIBRATION_VERSION} (this torchsss reads version "
               f"{CALIBRATION_VERSION})", d["version"])
    if d["units"] != UNITS:
        V.fail("units", f"be {UNITS}", d["units"])
    if not isinstance(d["conventions"], dict) or not isinstance(d["source"], dict):
        V.fail("conventions and source", "be objects", (d["conventions"], d["source"]))
    board = BoardSpec.from_dict(d["board"], f"{where}: board")

    c = V.obj(d["camera"], "camera", {"image_size", "K", "dist"}, _CAMERA_REPORT)
    size = c["image_size"]
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        V.fail("camera.image_size", "be [W, H], two positive ints", size)
    K = V.arr(c["K"], "camera.K", (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0 and K[1, 0] == 0
            and np.array_equal(K[2], [0, 0, 1])):
        V.fail("camera.K", "be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", c["K"])
    dist = c["dist"]
    if not (isinstance(dist, list) and len(dist) in DIST_LENGTHS):
        V.fail("camera.dist", f"be a list of {DIST_LENGTHS} numbers", dist)
    for i, x in enumerate(dist):
        V.num(x, f"camera.dist[{i}]")
    if "reprojection_rms_px" in c:
        V.num(c["reprojection_rms_px"], "camera.reprojection_rms_px", 0.0)
    if "views" in c:
        V.report_views(c["views"], "camera.views")
    camera = CameraModel(K, dist, tuple(size))

    t = V.obj(d["turntable"], "turntable",
              {"axis_direction", "axis_point_mm", "T_cam_from_turntable"}, _TURNTABLE_REPORT)
    a = V.arr(t["axis_direction"], "turntable.axis_direction", (3,))
    if abs(np.linalg.norm(a) - 1) > 1e-6:
        V.fail("turntable.axis_direction", "be a unit vector", t["axis_direction"])
    p = V.arr(t["axis_point_mm"], "turntable.axis_point_mm", (3,))
    T = V.rigid(t["T_cam_from_turntable"], "turntable.T_cam_from_turntable")
    if np.abs(T[:3, 2] - a).max() > 1e-6:
        V.fail("turntable.T_cam_from_turntable", "have the axis_direction as its z column",
               T[:3, 2].tolist())
    off = (T[:3, 3] - p) - np.dot(T[:3, 3] - p, a) * a
    if np.linalg.norm(off) > 1e-6:
        V.fail("turntable.T_cam_from_turntable", "have its origin on the axis (through "
               "axis_point_mm)", T[:3, 3].tolist())
    for k in ("reprojection_rms_px", "axis_std_deg"):
        if k in t:
            V.num(t[k], f"turntable.{k}", 0.0)
    if "board_height_mm" in t:
        V.num(t["board_height_mm"], "turntable.board_height_mm")
    if "views" in t:
        V.report_views(t["views"], "turntable.views")

    pj = V.obj(d["projector"], "projector",
               {"model", "R_cam_from_projector", "origin_mm", "mirror_separation_mm",
                "angle_x_rad", "angle_y_rad", "step_center", "step_half_range"},
               _PROJECTOR_REPORT)
    if pj["model"] != GALVO_MODEL:
        V.fail("projector.model", f"be {GALVO_MODEL!r}", pj["model"])
    V.rotation(pj["R_cam_from_projector"], "projector.R_cam_from_projector")
    V.arr(pj["origin_mm"], "projector.origin_mm", (3,))
    V.num(pj["mirror_separation_mm"], "projector.mirror_separation_mm")
    for k in ("angle_x_rad", "angle_y_rad"):
        if not (isinstance(pj[k], list) and 1 <= len(pj[k]) <= 9):
            V.fail(f"projector.{k}", "be a list of 1 to 9 numbers (polynomial coefficients of "
                   "degree 1 up)", pj[k])
        for i, x in enumerate(pj[k]):
            V.num(x, f"projector.{k}[{i}]")
    for k in ("step_center", "step_half_range"):
        if not (isinstance(pj[k], list) and len(pj[k]) == 2):
            V.fail(f"projector.{k}", "be two numbers", pj[k])
        for i, x in enumerate(pj[k]):
            V.num(x, f"projector.{k}[{i}]", 0.0, lo_open=k == "step_half_range")
    for k in ("residual_rms_mm", "residual_max_mm", "residual_p95_mm"):
        if k in pj:
            V.num(pj[k], f"projector.{k}", 0.0)
    projector = GalvoModel.from_dict({k: pj[k] for k in (
        "model", "R_cam_from_projector", "origin_mm", "mirror_separation_mm", "angle_x_rad",
        "angle_y_rad", "step_center", "step_half_range")})

    o = V.obj(d["object"], "object", {"T_turntable_from_mesh", "source"})
    Tm = V.rigid(o["T_turntable_from_mesh"], "object.T_turntable_from_mesh")
    if o["source"] not in ("user", "default"):
        V.fail("object.source", "be 'user' or 'default'", o["source"])

    for sec, k in (("camera", "rejected"), ("turntable", "rejected"), ("camera", "std"),
                   ("projector", "spots_dropped")):
        if k in d[sec] and not isinstance(d[sec][k], dict):
            V.fail(f"{sec}.{k}", "be an object", d[sec][k])
    reports = {"camera": {k: c[k] for k in _CAMERA_REPORT if k in c},
               "turntable": {k: t[k] for k in _TURNTABLE_REPORT if k in t},
               "projector": {k: pj[k] for k in _PROJECTOR_REPORT if k in pj}}
    return Calibration(camera, TurntablePose(a, p, T), projector, Tm, o["source"], board,
                       reports, dict(d["source"]))


def read_calibration(path) -> Calibration:
    """Read and validate ``calibration.json`` (errors are one line naming the field)."""
    path = Path(path)
    where = path.name
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"calibration file {str(path)!r} does not exist") from None
    except OSError as exc:
        raise CalibrationError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{where} is not a text (JSON) file") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{where} is not valid JSON: {exc.msg} at line {exc.lineno} "
                               f"column {exc.colno}") from None
    return validate_calibration(d, where)


def write_calibration(path, calib: Calibration) -> None:
    """Validate ``calib`` and write it to ``path`` as JSON, atomically."""
    d = json.loads(json.dumps(calib.to_dict()))
    validate_calibration(d, Path(path).name)
    write_json(path, d)

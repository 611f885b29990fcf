"""Calibrating the rig from ChArUco board frames: camera, turntable axis, galvo projector.

Three steps, each a function on frames in memory (and :func:`calibrate_folder` on a folder
described by ``frames.json``, docs/capture.md):

1. :func:`calibrate_intrinsics`: the camera's ``K`` and distortion from the board at several
   poses (OpenCV's ``calibrateCameraExtended``, Zhang 2000), with the reprojection error per
   frame and overall; a frame whose error is far above the others' is left out and named.
2. :func:`calibrate_turntable`: the board lies on the turntable, seen at several table readings.
   Each frame's board pose (``solvePnP``, IPPE + Levenberg-Marquardt) is the reference pose
   turned about the axis ``(a, p)`` by the reading's change. A closed form (the rotation axis of
   the relative rotations, then ``(I - M_i) p = t_i - M_i t_0``) starts a bundle adjustment of
   ``a``, ``p`` and the reference pose over every corner of every frame (reprojection error).
3. :func:`calibrate_projector`: the board at two or more poses; at each, the laser shot at a set
   of galvo steps, one frame per step. Each spot's centre (:mod:`~torchsss.capture.spots`) is
   cast as a camera ray onto the board plane: a 3-D point on that step's laser ray. The two-mirror
   ray model (:mod:`~torchsss.capture.galvo`) is fitted to all points (their perpendicular
   distances to the model's rays, in mm at the board), started from straight lines through the
   points of each step seen at two or more poses; points far off (5x the median) are dropped as
   outliers and the fit repeated.

The mesh's pose on the table is not measured here: it is given by the user (a 4 x 4
``T_turntable_from_mesh``), the identity by default.

Too few usable views raise :class:`CalibrationError` naming what is missing and the frames, e.g.
``need >= 3 intrinsics views with >= 6 ChArUco corners; got 2 (frames: a.png, b.png; rejected:
c.png (4 corners))``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from torchsss.capture.board import BoardDetection, BoardSpec, detect_board, usable
from torchsss.capture.calibfile import Calibration, TurntablePose
from torchsss.capture.errors import CalibrationError
from torchsss.capture.frames import FramesManifest, load_frame, read_frames_manifest
from torchsss.capture.galvo import STEP_CENTER, STEP_HALF_RANGE, GalvoModel, point_ray_residual
from torchsss.capture.pinhole import CameraModel
from torchsss.capture.spots import background, locate_spot, noise_sigma

__all__ = [
    "IntrinsicsResult", "TurntableResult", "ProjectorResult", "calibrate_intrinsics",
    "calibrate_turntable", "calibrate_projector", "board_pose", "calibrate_folder", "MIN_CORNERS",
    "FramesManifest", "read_frames_manifest", "load_frame",
]

#: ChArUco corners a frame needs to count as a view (a homography needs 4; 6 leave redundancy)
MIN_CORNERS = 6


# -- small geometry helpers --------------------------------------------------------------------

def _rodrigues(v) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))[0]


def _axis_angle(axis, angle) -> np.ndarray:
    """Rotation by ``angle`` [rad] about the unit ``axis`` (right-handed)."""
    return _rodrigues(np.asarray(axis, np.float64) * angle)


def _rigid(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def _tangent_basis(a):
    """Two unit vectors perpendicular to the unit ``a`` and to each other."""
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def _cv_reason(exc) -> str:
    """The one line of a ``cv2.error`` that says what went wrong."""
    text = str(exc).strip().splitlines()
    return (text[-1] if text else type(exc).__name__).strip()[:200]


def _names(items) -> str:
    return ", ".join(items) if items else "none"


def _rms(r) -> float:
    r = np.asarray(r, np.float64).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if r.size else float("nan")


# -- 1. intrinsics ---------------------------------------------------------------------------

@dataclass(frozen=True)
class IntrinsicsResult:
    """The camera model and its fit: ``rms_px`` overall, ``views`` name -> rms px, ``rejected``
    name -> why, ``std`` one standard deviation per parameter (OpenCV's estimate)."""

    camera: CameraModel
    rms_px: float
    views: dict
    rejected: dict
    std: dict
    poses: dict  # name -> T_cam_from_board

    def report(self) -> dict:
        return {"reprojection_rms_px": self.rms_px, "views": self.views,
                "rejected": self.rejected, "std": self.std}


def _image_size(frames) -> tuple[int, int]:
    sizes = {}
    for name, img in frames:
        sizes.setdefault((img.shape[1], img.shape[0]), []).append(name)
    if len(sizes) > 1:
        (s0, n0), (s1, n1) = list(sizes.items())[:2]
        raise CalibrationError(f"frames differ in size: {n0[0]} is {s0[0]}x{s0[1]} px, "
                               f"{n1[0]} is {s1[0]}x{s1[1]} px")
    return next(iter(sizes))


def _check_size(frames, size, what):
    for name, img in frames:
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise CalibrationError(f"{what} frame {name} is {img.shape[1]}x{img.shape[0]} px, "
                                   f"the intrinsics frames {size[0]}x{size[1]} px")


def _views(frames, board, min_corners):
    dets, rejected = {}, {}
    for name, img in frames:
        det = detect_board(img, board)
        why = usable(det, board, min_corners)
        if why is None:
            dets[name] = det
        else:
            rejected[name] = why
    return dets, rejected


def _too_few(what, need, got_names, rejected, extra="", min_corners=MIN_CORNERS):
    rej = "; rejected: " + ", ".join(f"{n} ({r})" for n, r in rejected.items()) if rejected else ""
    return CalibrationError(f"need >= {need} {what} views with >= {min_corners} ChArUco corners"
                            f"{extra}; got {len(got_names)} (frames: {_names(got_names)}{rej})")


def calibrate_intrinsics(frames, board: BoardSpec, *, min_views: int = 3,
                         min_corners: int = MIN_CORNERS, outlier_factor: float = 4.0
                         ) -> IntrinsicsResult:
    """``K`` and distortion (``k1 k2 p1 p2 k3``) from board frames at several poses.

    Args:
        frames: ``(name, image)`` pairs, images ``(H, W)`` of one size.
        board: the board.
        min_views: usable frames needed (at least ``min_corners`` corners, not collinear).
        outlier_factor: a frame whose reprojection error exceeds this times the median frame's
            (and 0.5 px) is left out (``rejected``) and the fit repeated.
    """
    frames = list(frames)
    if not frames:
        raise _too_few("intrinsics", min_views, [], {}, min_corners=min_corners)
    size = _image_size(frames)
    dets, rejected = _views(frames, board, min_corners)
    while True:
        if len(dets) < min_views:
            raise _too_few("intrinsics", min_views, list(dets), rejected,
                           min_corners=min_corners)
        names = list(dets)
        obj = [dets[n].object_points.astype(np.float32).reshape(-1, 1, 3) for n in names]
        img = [dets[n].image_points.astype(np.float32).reshape(-1, 1, 2) for n in names]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        try:
            rms, K, dist, rvecs, tvecs, std_i, _, per_view = cv2.calibrateCameraExtended(
                obj, img, size, None, None, criteria=crit)
        except cv2.error as exc:
            raise CalibrationError(f"intrinsics: OpenCV could not fit the camera to the views "
                                   f"{_names(names)}: {_cv_reason(exc)}") from None
        per_view = np.asarray(per_view, np.float64).ravel()
        med = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        if (len(names) > min_views and per_view[worst] > outlier_factor * med
                and per_view[worst] > 0.5):
            rejected[names[worst]] = f"reprojection {per_view[worst]:.2f} px"
            del dets[names[worst]]
            continue
        break
    camera = CameraModel(K, np.asarray(dist, np.float64).ravel()[:5], size)
    std_i = np.asarray(std_i, np.float64).ravel()
    keys = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    poses = {n: _rigid(_rodrigues(r), t) for n, r, t in zip(names, rvecs, tvecs, strict=True)}
    return IntrinsicsResult(camera, float(rms), {n: float(e) for n, e in
                                                 zip(names, per_view, strict=True)},
                            rejected, {k: float(v) for k, v in zip(keys, std_i, strict=False)},
                            poses)


def board_pose(det: BoardDetection, camera: CameraModel) -> tuple[np.ndarray, float]:
    """``(T_cam_from_board (4, 4), rms_px)`` of one detection: IPPE (the planar solution), then
    Levenberg-Marquardt on the reprojection error."""
    obj = det.object_points.astype(np.float64)
    img = det.image_points.astype(np.float64)
    try:
        ok, rv, tv = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            ok, rv, tv = cv2.solvePnP(obj, img, camera.K, camera.dist)
        if not ok:
            raise CalibrationError("board pose: solvePnP found no pose")
        rv, tv = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rv, tv)
    except cv2.error as exc:
        raise CalibrationError(f"board pose: OpenCV failed: {_cv_reason(exc)}") from None
    proj, _ = cv2.projectPoints(obj, rv, tv, camera.K, camera.dist)
    return _rigid(_rodrigues(rv), tv), _rms(proj.reshape(-1, 2) - img)


# -- 2. turntable ----------------------------------------------------------------------------

@dataclass(frozen=True)
class TurntableResult:
    """The turntable axis and frame (camera frame), with the fit's figures."""

    pose: TurntablePose
    rms_px: float
    views: dict
    angles_deg: dict
    rejected: dict
    axis_std_deg: float
    board_height_mm: float

    def report(self) -> dict:
        return {"board_height_mm": self.board_height_mm, "reprojection_rms_px": self.rms_px,
                "views": self.views, "angles_deg": self.angles_deg, "rejected": self.rejected,
                "axis_std_deg": self.axis_std_deg}


def _wrap_deg(a):
    return (np.asarray(a, np.float64) + 180.0) % 360.0 - 180.0


def calibrate_turntable(frames, camera: CameraModel, board: BoardSpec, *,
                        board_height_mm: float = 0.0, min_views: int = 3,
                        min_span_deg: float = 15.0, min_corners: int = MIN_CORNERS
                        ) -> TurntableResult:
    """The turntable's axis from the board fixed on it, seen at several readings.

    Args:
        frames: ``(name, image, angle_deg)`` triples: the table's reading for each frame.
        camera: the calibrated camera.
        board: the board.
        board_height_mm: the board's surface above the table top (its thickness when it lies
            flat), to put the turntable frame's origin on the table top.
        min_views: usable frames needed; their readings must span ``min_span_deg``.
    """
    frames = list(frames)
    angle_of = {n: float(a) for n, _, a in frames}
    dets, rejected = _views([(n, img) for n, img, _ in frames], board, min_corners)
    names = list(dets)
    span = 0.0
    if len(names) >= 2:
        a = np.array([angle_of[n] for n in names])
        span = float(np.max(np.abs(_wrap_deg(a[:, None] - a[None, :]))))
    if len(names) < min_views or span < min_span_deg:
        raise _too_few("turntable", min_views, names, rejected,
                       f" at readings spanning >= {min_span_deg:g} deg"
                       + (f" (they span {span:.1f} deg)" if len(names) >= min_views else ""),
                       min_corners=min_corners)
    poses = {n: board_pose(dets[n], camera)[0] for n in names}
    ref = names[0]
    R0, t0 = poses[ref][:3, :3], poses[ref][:3, 3]
    th0 = angle_of[ref]

    # closed form: each relative rotation R_i R_0^T turns by (theta_i - theta_0) about the axis
    axes, weights = [], []
    for i, n in enumerate(names):
        for m in names[i + 1:]:
            d_deg = float(_wrap_deg(angle_of[m] - angle_of[n]))
            if not 5.0 < abs(d_deg) < 175.0:
                continue
            M = poses[m][:3, :3] @ poses[n][:3, :3].T
            rv = cv2.Rodrigues(M)[0].ravel()
            ang = float(np.degrees(np.linalg.norm(rv)))
            if abs(ang - abs(d_deg)) > 3.0:
                raise CalibrationError(
                    f"turntable: the board turned {ang:.1f} deg between {n} and {m}, but their "
                    f"readings differ by {abs(d_deg):.1f} deg (wrong angle_deg, or the board "
                    f"moved on the table)")
            ax = rv / np.linalg.norm(rv) * np.sign(d_deg)
            if axes and ax @ axes[0] < 0:
                raise CalibrationError(
                    f"turntable: the board turned the other way between {n} and {m} (readings "
                    f"{angle_of[n]:g} and {angle_of[m]:g} deg) than between the first frames "
                    f"(a reading of the wrong sign?)")
            axes.append(ax)
            weights.append(math.sin(math.radians(abs(d_deg))))
    if not axes:
        raise CalibrationError(f"turntable: no two usable frames are 5-175 deg apart (readings: "
                               f"{[angle_of[n] for n in names]})")
    a0 = np.average(np.array(axes), axis=0, weights=weights)
    a0 /= np.linalg.norm(a0)
    A, b = [], []
    for n in names:
        M = _axis_angle(a0, math.radians(angle_of[n] - th0))
        A.append(np.eye(3) - M)
        b.append(poses[n][:3, 3] - M @ t0)
    p0 = np.linalg.lstsq(np.vstack(A), np.concatenate(b), rcond=None)[0]
    e1, e2 = _tangent_basis(a0)

    # bundle adjustment over every corner: x = (alpha, beta, gamma, delta, rvec_0, tvec_0)
    obj = {n: dets[n].object_points for n in names}
    img = {n: dets[n].image_points for n in names}
    dth = {n: math.radians(angle_of[n] - th0) for n in names}

    def unpack(x):
        a = a0 + x[0] * e1 + x[1] * e2
        a /= np.linalg.norm(a)
        return a, p0 + x[2] * e1 + x[3] * e2, _rodrigues(x[4:7]), x[7:10]

    def residuals(x, per_view=False):
        a, p, R, t = unpack(x)
        out = {}
        for n in names:
            M = _axis_angle(a, dth[n])
            Rn = M @ R
            tn = M @ (t - p) + p
            proj, _ = cv2.projectPoints(obj[n], cv2.Rodrigues(Rn)[0], tn, camera.K, camera.dist)
            out[n] = (proj.reshape(-1, 2) - img[n]).ravel()
        return out if per_view else np.concatenate(list(out.values()))

    x0 = np.concatenate([[0, 0, 0, 0], cv2.Rodrigues(R0)[0].ravel(), t0])
    sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    a, p, R, t = unpack(sol.x)
    per = residuals(sol.x, per_view=True)
    r_all = np.concatenate(list(per.values()))
    dof = max(r_all.size - sol.x.size, 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * float(r_all @ r_all) / dof
        axis_std = float(np.degrees(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))))
    except np.linalg.LinAlgError:
        axis_std = float("nan")

    # the turntable frame at reading 0 (calibfile's conventions)
    M0 = _axis_angle(a, math.radians(-th0))
    Rb0 = M0 @ R
    w, h = board.size_mm
    centre = M0 @ (R @ [w / 2, h / 2, 0.0] + t - p) + p
    foot = p + np.dot(centre - p, a) * a
    origin = foot + board_height_mm * np.sign(np.dot(Rb0[:, 2], a) or 1.0) * a
    x_axis = Rb0[:, 0] - np.dot(Rb0[:, 0], a) * a
    if np.linalg.norm(x_axis) < 0.1:
        x_axis = Rb0[:, 1] - np.dot(Rb0[:, 1], a) * a
    x_axis /= np.linalg.norm(x_axis)
    T = _rigid(np.stack([x_axis, np.cross(a, x_axis), a], axis=1), origin)
    return TurntableResult(TurntablePose(a, origin, T), _rms(r_all),
                           {n: _rms(per[n]) for n in names}, {n: angle_of[n] for n in names},
                           rejected, axis_std, float(board_height_mm))


# -- 3. projector ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ProjectorResult:
    """The galvo ray model and its residuals [mm] at the board."""

    model: GalvoModel
    residual_rms_mm: float
    residual_max_mm: float
    residual_p95_mm: float
    spots_used: int
    spots_dropped: dict
    poses: dict
    per_pose_rms_mm: dict
    degree: int
    points: np.ndarray = field(repr=False, default=None)   # (N, 3) used spot points, camera
    steps: np.ndarray = field(repr=False, default=None)    # (N, 2) their galvo steps

    def report(self) -> dict:
        return {"residual_rms_mm": self.residual_rms_mm, "residual_max_mm": self.residual_max_mm,
                "residual_p95_mm": self.residual_p95_mm, "spots_used": self.spots_used,
                "spots_dropped": self.spots_dropped, "poses": self.poses,
                "per_pose_rms_mm": self.per_pose_rms_mm, "polynomial_degree": self.degree}


def _spot_points(poses, camera, board, black_level, saturation, min_corners, dropped):
    """3-D spot points ``(steps, points, pose index)``, per-pose board figures and the pose
    names (``poses`` is consumed once: one pose's frames in memory at a time)."""
    steps, points, which, info, names = [], [], [], {}, []
    for k, (pname, board_img, spots) in enumerate(poses):
        names.append(pname)
        spots = list(spots)
        det = detect_board(board_img, board)
        why = usable(det, board, min_corners)
        if why is not None:
            info[pname] = {"rejected": why}
            continue
        T, rms = board_pose(det, camera)
        R, t = T[:3, :3], T[:3, 3]
        n = R[:, 2]
        if len(spots) < 3:
            raise CalibrationError(f"galvo pose {pname}: need >= 3 spot frames (their median is "
                                   f"the background under the spots); got {len(spots)}")
        bg = background([img for _, _, img in spots])
        sd = noise_sigma(np.asarray(spots[0][2], np.float64) - bg)
        used = 0
        for _, step, img in spots:
            sp = locate_spot(img, board_img, bg, black_level=black_level, saturation=saturation,
                             noise=sd)
            if not sp.ok:
                dropped[sp.reason] = dropped.get(sp.reason, 0) + 1
                continue
            # the camera ray through the spot meets the board plane n . (X - t) = 0
            r = camera.rays(sp.xy[None])[0]
            X = r * float(n @ t) / float(n @ r)
            if not board.on_board((R.T @ (X - t))[None, :2])[0]:
                dropped["off board"] = dropped.get("off board", 0) + 1
                continue
            steps.append(step)
            points.append(X)
            which.append(k)
            used += 1
        info[pname] = {"board_rms_px": rms, "corners": det.n, "spots": used}
    return (np.asarray(steps, np.float64).reshape(-1, 2), np.asarray(points).reshape(-1, 3),
            np.asarray(which, int), info, names)


def _initial_galvo(steps, points, which, degree):
    """Straight lines through the points of each step seen at >= 2 poses, then their nearest
    common point (the origin) and a linear direction model (the rotation, a_1, b_1)."""
    lines = []
    for s in np.unique(steps, axis=0):
        sel = np.all(steps == s, axis=1)
        if len(set(which[sel])) < 2:
            continue
        P = points[sel]
        c = P.mean(axis=0)
        d = np.linalg.svd(P - c)[2][0]
        if d[2] < 0:
            d = -d
        lines.append((s, c, d))
    if len(lines) < 6:
        raise CalibrationError(f"galvo: need >= 6 galvo steps whose spot was found at >= 2 board "
                               f"poses; got {len(lines)}")
    # the point nearest all lines: sum_i (I - d_i d_i^T) (o - c_i) = 0
    A = sum(np.eye(3) - np.outer(d, d) for _, _, d in lines)
    b = sum((np.eye(3) - np.outer(d, d)) @ c for _, c, d in lines)
    origin = np.linalg.solve(A, b)
    u = (np.array([s for s, _, _ in lines]) - STEP_CENTER) / STEP_HALF_RANGE
    D = np.array([d for _, _, d in lines])
    G = np.column_stack([np.ones(len(u)), u])
    coef = np.linalg.lstsq(G, D, rcond=None)[0]  # d ~ d0 + du u + dw w
    z = coef[0] / np.linalg.norm(coef[0])
    x = coef[1] - (coef[1] @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    a1, b1 = float(coef[1] @ x), float(coef[2] @ y)
    return R, origin, [a1] + [0.0] * (degree - 1), [b1] + [0.0] * (degree - 1)


def _fit_galvo(steps, points, R, origin, e, ax, ay):
    deg = len(ax)

    def model(x):
        return GalvoModel(_rodrigues(x[0:3]), x[3:6], x[6], tuple(x[7:7 + deg]),
                          tuple(x[7 + deg:7 + 2 * deg]))

    def residuals(x):
        o, d = model(x).rays(steps)
        return point_ray_residual(points, o, d).ravel()

    x0 = np.concatenate([cv2.Rodrigues(R)[0].ravel(), origin, [e], ax, ay])
    sol = least_squares(residuals, x0, method="lm", x_scale="jac", max_nfev=4000)
    m = model(sol.x)
    o, d = m.rays(steps)
    return m, np.linalg.norm(point_ray_residual(points, o, d), axis=1)


def calibrate_projector(poses, camera: CameraModel, board: BoardSpec, *,
                        black_level: float = 0.0, saturation: float | None = None,
                        degree: int = 3, min_poses: int = 2, min_corners: int = MIN_CORNERS,
                        outlier_factor: float = 5.0) -> ProjectorResult:
    """The galvo ray model from laser spots on the board at two or more poses.

    Args:
        poses: an iterable of ``(name, board_image, spots)`` with ``spots`` an iterable of
            ``(name, (step_x, step_y), image)``: the lit board frame of the pose (laser off),
            and one frame per galvo step with the laser on (best in the dark:
            :mod:`~torchsss.capture.spots`). Consumed once, a pose at a time.
        camera: the calibrated camera.
        board: the board.
        black_level, saturation: of the sensor [counts].
        degree: of each axis's angle polynomial (1 = linear).
        min_poses: board poses with a usable board needed.
        outlier_factor: spot points farther than this times the median distance from their
            model ray are dropped (``spots_dropped["outlier"]``) and the model refitted.
    """
    if not 1 <= degree <= 9:
        raise CalibrationError(f"calibrate_projector(): degree must be in 1..9; got {degree}")
    dropped: dict[str, int] = {}
    steps, points, which, info, names = _spot_points(poses, camera, board, black_level,
                                                     saturation, min_corners, dropped)
    good = [n for n, v in info.items() if "rejected" not in v]
    if len(good) < min_poses:
        bad = {n: v["rejected"] for n, v in info.items() if "rejected" in v}
        rej = "; rejected: " + ", ".join(f"{n} ({r})" for n, r in bad.items()) if bad else ""
        raise CalibrationError(f"need >= {min_poses} galvo poses with a board of >= "
                               f"{min_corners} ChArUco corners; got {len(good)} (poses: "
                               f"{_names(good)}{rej})")
    R, origin, ax, ay = _initial_galvo(steps, points, which, degree)
    model, dist = _fit_galvo(steps, points, R, origin, 0.0, ax, ay)
    keep = dist <= max(outlier_factor * float(np.median(dist)), 1e-3)
    if not keep.all():
        dropped["outlier"] = dropped.get("outlier", 0) + int((~keep).sum())
        steps, points, which = steps[keep], points[keep], which[keep]
        m = model
        model, dist = _fit_galvo(steps, points, m.R_cam_from_projector, m.origin_mm,
                                 m.mirror_separation_mm, list(m.angle_x), list(m.angle_y))
    per_pose = {names[k]: float(np.sqrt(np.mean(dist[which == k] ** 2)))
                for k in sorted(set(which.tolist()))}
    return ProjectorResult(model, float(np.sqrt(np.mean(dist ** 2))), float(dist.max()),
                           float(np.percentile(dist, 95)), int(dist.size), dropped, info,
                           per_pose, degree, points, steps)


# -- the whole calibration ------------------------------------------------------------------

def calibrate_folder(manifest: FramesManifest, *, mesh_pose=None, degree: int = 3,
                     log=None) -> tuple[Calibration, dict]:
    """Calibrate from a ``frames.json`` folder: ``(Calibration, summary)``.

    Args:
        manifest: :func:`read_frames_manifest`'s result.
        mesh_pose: ``(4, 4)`` ``T_turntable_from_mesh`` given by the user (overrides the
            manifest's ``object``); None: the manifest's, else the identity.
        degree: the galvo angle polynomials' degree.
        log: a callable taking one line of progress (or None).
    """
    say = log or (lambda _line: None)
    root = manifest.root

    def frame(name):
        return load_frame(root / name)

    t0 = time.perf_counter()
    intr = calibrate_intrinsics([(n, frame(n)) for n in manifest.intrinsics], manifest.board)
    cam = intr.camera
    if manifest.image_size is not None and manifest.image_size != cam.image_size:
        raise CalibrationError(f"{manifest.path.name}: image_size is {list(manifest.image_size)} "
                               f"but the frames are {list(cam.image_size)}")
    say(f"camera: {len(intr.views)} views, reprojection {intr.rms_px:.3f} px, fx {cam.fx:.2f} "
        f"fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} px")
    tt_frames = [(n, frame(n), a) for n, a in manifest.turntable]
    _check_size([(n, f) for n, f, _ in tt_frames], cam.image_size, "turntable")
    tt = calibrate_turntable(tt_frames, cam, manifest.board,
                             board_height_mm=manifest.board_height_mm)
    del tt_frames
    say(f"turntable: {len(tt.views)} views, reprojection {tt.rms_px:.3f} px, axis "
        f"{np.round(tt.pose.axis_direction, 5).tolist()} (std {tt.axis_std_deg:.3f} deg)")

    def galvo_poses():
        for bfs, spots in manifest.galvo:
            imgs = [load_frame(root / b) for b in bfs]
            bimg = np.mean(imgs, axis=0) if len(imgs) > 1 else imgs[0]
            frames = [(f, st, load_frame(root / f)) for f, st in spots]
            _check_size([(bfs[0], bimg)] + [(f, img) for f, _, img in frames], cam.image_size,
                        "galvo")
            yield bfs[0], bimg, frames

    pj = calibrate_projector(galvo_poses(), cam, manifest.board,
                             black_level=manifest.black_level, saturation=manifest.saturation,
                             degree=degree)
    say(f"projector: {pj.spots_used} spots, residual rms {pj.residual_rms_mm:.4f} mm, max "
        f"{pj.residual_max_mm:.4f} mm" + (f", dropped {pj.spots_dropped}" if pj.spots_dropped
                                         else ""))
    if mesh_pose is not None:
        Tm, src = np.asarray(mesh_pose, np.float64), "user"
    elif manifest.T_turntable_from_mesh is not None:
        Tm, src = manifest.T_turntable_from_mesh, "user"
    else:
        Tm, src = np.eye(4), "default"
    from torchsss import __version__

    source = {"frames": str(manifest.path), "frames_sha256": manifest.sha256,
              "session_id": manifest.session_id, "created_unix": round(time.time(), 3),
              "torchsss_version": __version__}
    calib = Calibration(cam, tt.pose, pj.model, Tm, src, manifest.board,
                        {"camera": intr.report(), "turntable": tt.report(),
                         "projector": pj.report()}, source)
    summary = {"reprojection_px": intr.rms_px, "turntable_reprojection_px": tt.rms_px,
               "axis_std_deg": tt.axis_std_deg, "galvo_residual_mm": pj.residual_rms_mm,
               "galvo_residual_max_mm": pj.residual_max_mm, "spots_used": pj.spots_used,
               "spots_dropped": pj.spots_dropped, "intrinsics_rejected": intr.rejected,
               "turntable_rejected": tt.rejected, "seconds": time.perf_counter() - t0}
    return calib, summary

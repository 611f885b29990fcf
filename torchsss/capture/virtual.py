"""Rendered calibration frames with a known truth: the ChArUco board and laser spots as a camera
on the rig would see them (for tests, the calibration benchmark and the virtual rig).

The camera is :class:`~torchsss.capture.pinhole.CameraModel` (pinhole + OpenCV distortion). Each
pixel is integrated over its area (``supersample x supersample`` samples, a box filter: the
anti-aliasing): each sample's ray (exact inverse of the distortion) is intersected with the board
plane and reads the printed board (OpenCV's ``generateImage`` at ``px_per_mm``, bilinear). Then:

- radiance: ``ambient_dn * albedo * vignetting`` (a matte board under uniform light; albedo of
  the black and white print and of the background from :class:`Photometry`);
- a laser spot (in a dark room unless ``spot_ambient`` > 0): the Gaussian beam of std
  ``beam_sigma_mm`` along a ray (origin, direction) lights the board with irradiance
  ``exp(-d_perp^2 / (2 sigma^2)) |cos theta_i|`` (``d_perp``: the surface point's distance from
  the beam axis), times the albedo, scaled so albedo 1 at normal incidence peaks at
  ``spot_peak_dn``;
- the lens: a Gaussian blur of ``blur_px``;
- the sensor: shot noise (``gain_e_per_dn``), read noise, black level, quantization to whole
  counts and clipping at ``2**bit_depth - 1`` (12 bits by default, written as 16-bit PNG).

:func:`default_rig` is a rig's truth (camera 640 x 480, board, turntable, galvo projector);
:func:`write_calibration_set` writes the frames and ``frames.json`` that ``torchsss calibrate``
reads, with the truth beside them in ``truth.json``.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from torchsss.capture.board import BoardSpec, board_texture
from torchsss.capture.galvo import GalvoModel
from torchsss.capture.pinhole import CameraModel, distort
from torchsss.io.files import atomic_write, write_json

__all__ = [
    "Photometry", "VirtualRig", "default_rig", "rigid", "rot_x", "rot_y", "rot_z", "look_at",
    "board_on_turntable", "render_albedo", "render_frame", "spot_hit", "sensor",
    "intrinsics_poses", "galvo_board_poses", "galvo_grid", "write_calibration_set",
]


# -- rigid transforms (4 x 4, mm) ---------------------------------------------------------------

def rigid(R, t) -> np.ndarray:
    """The 4 x 4 transform ``[[R, t], [0, 1]]``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, np.float64).ravel()
    return T


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll_deg: float = 0.0) -> np.ndarray:
    """``T_view_from_world`` (4 x 4) of a camera (or projector) at ``eye`` whose z axis points at
    ``target``, x to the right and y down (OpenCV), turned by ``roll_deg`` about its z axis."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_from_view = np.stack([x, y, z], axis=1) @ rot_z(math.radians(roll_deg))
    R = R_world_from_view.T
    return rigid(R, -R @ eye)


def board_on_turntable(T_cam_from_turntable, angle_deg: float, T_turntable_from_board):
    """``T_cam_from_board`` of a board fixed on the turntable when it reads ``angle_deg``: the
    table turns its contents by +angle about its z axis (the rotation axis, right-handed)."""
    return (np.asarray(T_cam_from_turntable) @ rigid(rot_z(math.radians(angle_deg)), [0, 0, 0])
            @ np.asarray(T_turntable_from_board))


# -- photometry and the rig's truth ------------------------------------------------------------

@dataclass(frozen=True)
class Photometry:
    """Light, print and sensor of the rendered frames (DN: digital numbers, counts)."""

    ambient_dn: float = 2400.0      # DN of an albedo-1 surface at the image centre
    vignetting: float = 0.15        # relative fall-off of the light at the image corners
    board_black: float = 0.04       # albedo of the print's black
    board_white: float = 0.85       # albedo of the paper
    background: float = 0.03        # albedo behind the board (turntable, cloth)
    blur_px: float = 0.5            # lens blur, Gaussian std [px]
    gain_e_per_dn: float = 2.5      # electrons per DN (shot noise; full well 10k e-)
    read_noise_dn: float = 3.0      # read noise, DN RMS
    black_level_dn: float = 32.0    # the sensor's offset
    bit_depth: int = 12             # clip at 2**bit_depth - 1
    beam_sigma_mm: float = 0.3      # the laser beam's Gaussian std at the board
    spot_peak_dn: float = 3000.0    # DN of the spot's peak on albedo 1 at normal incidence
    spot_ambient: float = 0.0       # the ambient light in spot frames (0: a dark room)
    supersample: int = 4            # samples per pixel side (anti-aliasing)
    px_per_mm: float = 20.0         # resolution of the printed board image

    @property
    def saturation_dn(self) -> float:
        return float(2 ** self.bit_depth - 1)


@dataclass(frozen=True)
class VirtualRig:
    """The truth of a rig: camera, board, turntable pose, projector and where boards sit.

    Attributes:
        camera: the camera model.
        board: the printed ChArUco board.
        T_cam_from_turntable: ``(4, 4)`` the turntable frame (z: the axis, origin on the table
            top) when it reads 0 degrees, in the camera frame.
        T_turntable_from_board: ``(4, 4)`` where the board lies for the turntable frames (flat
            on the table, ``board_height_mm`` up: its thickness).
        board_height_mm: the board's surface above the table top.
        galvo: the projector's true ray model (camera frame).
        object_center_mm: ``(3,)`` the middle of the working volume, turntable frame.
        photometry: :class:`Photometry`.
    """

    camera: CameraModel
    board: BoardSpec
    T_cam_from_turntable: np.ndarray
    T_turntable_from_board: np.ndarray
    board_height_mm: float
    galvo: GalvoModel
    object_center_mm: np.ndarray
    photometry: Photometry = field(default_factory=Photometry)

    def to_dict(self) -> dict:
        """The truth as JSON (truth.json)."""
        T = self.T_cam_from_turntable
        return {"camera": self.camera.to_dict(), "board": self.board.to_dict(),
                "T_cam_from_turntable": T.tolist(),
                "axis_direction": T[:3, 2].tolist(), "axis_point_mm": T[:3, 3].tolist(),
                "T_turntable_from_board": np.asarray(self.T_turntable_from_board).tolist(),
                "board_height_mm": self.board_height_mm, "galvo": self.galvo.to_dict(),
                "object_center_mm": np.asarray(self.object_center_mm).tolist(),
                "photometry": asdict(self.photometry)}


def default_rig(*, focal_px: float = 1000.0, distance_mm: float = 210.0,
                **photometry) -> VirtualRig:
    """A plausible rig (the benchmark's and the tests' truth).

    Camera: 640 x 480 with ``fx = focal_px`` (1000: a 7.5 mm lens on 7.5 um pixels, a 134 mm
    wide field at 210 mm), ``fy`` 0.1 % larger, principal point a few pixels off centre, barrel
    distortion k1 = -0.11 with small k2 and tangential terms; ``distance_mm`` from the
    turntable axis, 40 degrees above the table, rolled 2 degrees. Board 9 x 7 squares of 10 mm,
    7.5 mm DICT_5X5_100 markers, 5 mm margin, 2 mm thick. Projector 70 mm right of and 20 mm
    below the camera, aimed at the working volume's centre (15 mm above the table), mirror
    separation 10 mm, deflections reaching +-35 mm x +-28 mm at the axis with mild cubic terms.
    """
    f = float(focal_px)
    camera = CameraModel(K=[[f, 0.0, 323.4], [0.0, 1.001 * f, 236.9], [0.0, 0.0, 1.0]],
                         dist=[-0.11, 0.09, 0.0006, -0.0004, 0.0], image_size=(640, 480))
    board = BoardSpec(9, 7, 10.0, 7.5, "DICT_5X5_100", margin_mm=5.0)
    center = np.array([0.0, 0.0, 15.0])
    el = math.radians(40.0)
    eye = distance_mm * np.array([math.cos(el), 0.0, math.sin(el)]) + center * [1, 1, 0]
    T_cam_tt = look_at(eye, center, roll_deg=2.0)
    w, h = board.size_mm
    board_height = 2.0
    # flat on the table, face up (board z into the table), centre 4 mm / -3 mm off the axis
    R_tb = np.diag([1.0, -1.0, -1.0])
    T_tt_board = rigid(R_tb, np.array([4.0, -3.0, board_height]) - R_tb @ [w / 2, h / 2, 0])
    # projector: 70 mm right of the camera, 20 mm below, aimed at the centre
    T_world_cam = np.linalg.inv(T_cam_tt)
    p_eye = T_world_cam[:3, :3] @ [70.0, 20.0, 0.0] + T_world_cam[:3, 3]
    T_proj_tt = look_at(p_eye, center, roll_deg=-1.0)
    T_cam_proj = T_cam_tt @ np.linalg.inv(T_proj_tt)
    reach = 35.0 / distance_mm  # rad of deflection that reaches 35 mm at the axis
    galvo = GalvoModel(T_cam_proj[:3, :3], T_cam_proj[:3, 3], 10.0,
                       (reach, 0.0015, -0.0012), (0.8 * reach, -0.001, 0.0009))
    return VirtualRig(camera, board, T_cam_tt, T_tt_board, board_height, galvo, center,
                      Photometry(**photometry))


# -- rendering ---------------------------------------------------------------------------------

@functools.lru_cache(maxsize=4)
def _sample_rays(K: tuple, dist: tuple, size: tuple, s: int):
    """Undistorted normalized coordinates of every sub-pixel sample: two ``(H*s, W*s)`` float32
    arrays (sample ``(i*s + a, j*s + b)`` lies in pixel ``(i, j)``), read-only.

    ``cv2.undistortPoints`` iterated to 1e-9 px, checked against the forward model
    (:func:`~torchsss.capture.pinhole.distort`) to 1e-6 px."""
    w, h = size
    offs = (np.arange(s) + 0.5) / s - 0.5
    u = (np.arange(w)[:, None] + offs[None, :]).ravel()
    v = (np.arange(h)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    Km = np.asarray(K, np.float64).reshape(3, 3)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    xy = cv2.undistortPoints(pts, Km, np.asarray(dist), criteria=crit).reshape(-1, 2)
    x, y = xy[:, 0].reshape(uu.shape), xy[:, 1].reshape(uu.shape)
    xd, yd = distort(x, y, np.asarray(dist))
    err = np.maximum(np.abs(xd * Km[0, 0] + Km[0, 2] - uu), np.abs(yd * Km[1, 1] + Km[1, 2] - vv))
    if not np.nanmax(err) < 1e-6:
        raise ValueError(f"render: the distortion is not invertible over the whole image "
                         f"(worst inverse error {np.nanmax(err):.3g} px)")
    x, y = x.astype(np.float32), y.astype(np.float32)
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def _rays(camera: CameraModel, s: int):
    return _sample_rays(tuple(camera.K.ravel().tolist()), tuple(camera.dist.tolist()),
                        tuple(camera.image_size), int(s))


def _board_points(camera, T_cam_board, s, window=None):
    """Board-plane coordinates ``(bx, by)`` [mm] hit by each sample ray, and the hit points'
    camera-frame positions ``(X, Y, Z)``; samples whose ray misses the plane get NaN.

    Ray ``r = (x', y', 1)``; plane through ``t`` with normal ``n`` (the board's z axis):
    ``lambda = n.t / n.r``, ``X = lambda r``, ``b = R^T (X - t)``.
    """
    xs, ys = _rays(camera, s)
    if window is not None:
        r0, r1, c0, c1 = window
        xs, ys = xs[r0 * s:r1 * s, c0 * s:c1 * s], ys[r0 * s:r1 * s, c0 * s:c1 * s]
    T = np.asarray(T_cam_board, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    n = R[:, 2]
    denom = n[0] * xs + n[1] * ys + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ t) / denom
    lam = np.where(lam > 0, lam, np.nan).astype(np.float32)
    X, Y, Z = lam * xs, lam * ys, lam
    dX, dY, dZ = X - t[0], Y - t[1], Z - t[2]
    bx = R[0, 0] * dX + R[1, 0] * dY + R[2, 0] * dZ
    by = R[0, 1] * dX + R[1, 1] * dY + R[2, 1] * dZ
    return bx, by, (X, Y, Z)


def _albedo_samples(board: BoardSpec, phot: Photometry, bx, by):
    tex, ppm = board_texture(board, phot.px_per_mm)
    albedo_tex = _albedo_texture(board, phot.px_per_mm, phot.board_black, phot.board_white)
    m = board.margin_mm
    mx = np.nan_to_num((bx + m) * ppm - 0.5, nan=-1e6).astype(np.float32)
    my = np.nan_to_num((by + m) * ppm - 0.5, nan=-1e6).astype(np.float32)
    del tex
    return cv2.remap(albedo_tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float(phot.background))


@functools.lru_cache(maxsize=4)
def _albedo_texture(board, px_per_mm, black, white):
    tex, _ = board_texture(board, px_per_mm)
    a = (black + (white - black) * (tex.astype(np.float32) / 255.0)).astype(np.float32)
    a.setflags(write=False)
    return a


def _box(a, s):
    h, w = a.shape[0] // s, a.shape[1] // s
    return a.reshape(h, s, w, s).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def _vignetting(camera: CameraModel, phot: Photometry, window=None):
    w, h = camera.image_size
    r0, r1, c0, c1 = window if window is not None else (0, h, 0, w)
    u = np.arange(c0, c1, dtype=np.float32)[None, :] - camera.cx
    v = np.arange(r0, r1, dtype=np.float32)[:, None] - camera.cy
    rmax2 = max(camera.cx, w - camera.cx) ** 2 + max(camera.cy, h - camera.cy) ** 2
    return 1.0 - phot.vignetting * (u * u + v * v) / rmax2


def render_albedo(camera: CameraModel, board: BoardSpec, T_cam_board,
                  phot: Photometry | None = None) -> np.ndarray:
    """``(H, W)`` float32: each pixel's mean albedo (board print or background) over its area."""
    phot = phot or Photometry()
    s = int(phot.supersample)
    bx, by, _ = _board_points(camera, T_cam_board, s)
    return _box(_albedo_samples(board, phot, bx, by), s)


def spot_hit(board: BoardSpec, T_cam_board, origin, direction):
    """Where a laser ray meets the board: ``(hit (3,) camera frame [mm], board_xy (2,) [mm],
    cos_theta)`` or None when it misses the printed board (margin included) or hits from behind
    the camera. ``cos_theta = |n . d|``, the cosine of the incidence angle."""
    T = np.asarray(T_cam_board, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    n = R[:, 2]
    nd = float(n @ d)
    if abs(nd) < 1e-9:
        return None
    s = float(n @ (t - o)) / nd
    if s <= 0:
        return None
    hit = o + s * d
    bxy = (R.T @ (hit - t))[:2]
    if not board.on_board(bxy)[0]:
        return None
    return hit, bxy, abs(nd)


def _spot_signal(camera, board, phot, T_cam_board, origin, direction):
    """The laser spot's radiance [DN] on a window of the image: ``(window, array)`` or None."""
    h = spot_hit(board, T_cam_board, origin, direction)
    if h is None:
        return None
    hit, _, cos_t = h
    w_img, h_img = camera.image_size
    px = camera.project(hit[None])[0]
    if not np.all(np.isfinite(px)):
        return None
    r = math.ceil(4.5 * phot.beam_sigma_mm / max(cos_t, 0.2) * camera.fx / hit[2]
                  + 3 * phot.blur_px) + 3
    c0, c1 = max(int(px[0]) - r, 0), min(int(px[0]) + r + 2, w_img)
    r0, r1 = max(int(px[1]) - r, 0), min(int(px[1]) + r + 2, h_img)
    if c0 >= c1 or r0 >= r1:
        return None
    win = (r0, r1, c0, c1)
    s = int(phot.supersample)
    bx, by, (X, Y, Z) = _board_points(camera, T_cam_board, s, win)
    alb = _albedo_samples(board, phot, bx, by)
    on = board.on_board(np.stack([np.nan_to_num(bx, nan=1e9).ravel(),
                                  np.nan_to_num(by, nan=1e9).ravel()], axis=1)).reshape(bx.shape)
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    # irradiance of a Gaussian beam: exp(-d_perp^2 / (2 sigma^2)) |cos theta_i|
    vx, vy, vz = X - o[0], Y - o[1], Z - o[2]
    along = vx * d[0] + vy * d[1] + vz * d[2]
    d2 = vx * vx + vy * vy + vz * vz - along * along
    E = np.exp(-d2 / (2 * phot.beam_sigma_mm ** 2)) * cos_t
    sig = np.where(on, np.nan_to_num(E * alb), 0.0).astype(np.float32)
    return win, _box(sig, s) * phot.spot_peak_dn


def sensor(signal_dn, phot: Photometry, rng: np.random.Generator) -> np.ndarray:
    """The camera's reading of a noiseless image [DN]: shot noise (Poisson, in the normal
    approximation, ``var = signal / gain``), read noise, black level, rounding and clipping."""
    s = np.maximum(np.asarray(signal_dn, np.float32), 0.0)
    noise = rng.standard_normal(s.shape, dtype=np.float32)
    img = s + phot.black_level_dn + noise * np.sqrt(s / phot.gain_e_per_dn
                                                    + phot.read_noise_dn ** 2)
    return np.clip(np.rint(img), 0.0, phot.saturation_dn).astype(np.float32)


def render_frame(camera: CameraModel, board: BoardSpec, T_cam_board,
                 phot: Photometry | None = None, *, rng: np.random.Generator | None = None,
                 laser=None, base_signal=None, noiseless: bool = False):
    """One camera frame of the board, optionally with a laser spot.

    Args:
        camera, board, T_cam_board: the camera, the board and its pose (``(4, 4)``, board ->
            camera).
        phot: :class:`Photometry` (default one).
        rng: the noise generator (default: seeded 0).
        laser: None, or ``(origin (3,), direction (3,))`` of the laser ray, camera frame [mm].
        base_signal: the noiseless board image of this pose returned by an earlier call, to
            render many spots of one pose quickly.
        noiseless: return the noiseless (blurred) signal instead of a sensor reading.

    Returns:
        ``(frame, base_signal)``: the frame ``(H, W)`` float32 [DN], and the noiseless blurred
        board image without the spot (pass it back as ``base_signal``).
    """
    phot = phot or Photometry()
    rng = rng if rng is not None else np.random.default_rng(0)
    if base_signal is None:
        alb = render_albedo(camera, board, T_cam_board, phot)
        base_signal = phot.ambient_dn * alb * _vignetting(camera, phot)
        if phot.blur_px > 0:
            base_signal = cv2.GaussianBlur(base_signal, (0, 0), phot.blur_px)
        base_signal.setflags(write=False)
    signal = base_signal
    if laser is not None:
        signal = base_signal * np.float32(phot.spot_ambient)
        spot = _spot_signal(camera, board, phot, T_cam_board, laser[0], laser[1])
        if spot is not None:
            (r0, r1, c0, c1), add = spot
            add = add * _vignetting(camera, phot, (r0, r1, c0, c1))
            if phot.blur_px > 0:
                # the spot's window is padded by more than 3 blur sigmas: zero outside is exact
                add = cv2.GaussianBlur(add, (0, 0), phot.blur_px, borderType=cv2.BORDER_CONSTANT)
            signal[r0:r1, c0:c1] += add
    frame = signal.astype(np.float32) if noiseless else sensor(signal, phot, rng)
    return frame, base_signal


# -- poses of a calibration session ----------------------------------------------------------

def intrinsics_poses(rig: VirtualRig, n: int = 16, seed: int = 0) -> list[np.ndarray]:
    """``n`` board poses (``T_cam_from_board``) for intrinsics: the board's centre spread over
    the image on a 3 x 3 grid (20 %, 50 %, 80 % of each side; then again), 0.85-1.15 times the
    working distance away, tilted 20-45 degrees about alternating axes and turned up to 20
    degrees in its plane."""
    rng = np.random.default_rng(seed)
    cam = rig.camera
    w, h = cam.image_size
    bw, bh = rig.board.size_mm
    dist = float(np.linalg.norm((rig.T_cam_from_turntable @ np.append(rig.object_center_mm,
                                                                        1.0))[:3]))
    grid = [(fx, fy) for fy in (0.2, 0.5, 0.8) for fx in (0.2, 0.5, 0.8)]
    poses = []
    for k in range(n):
        gx, gy = grid[k % len(grid)]
        u = gx * w + rng.uniform(-0.04, 0.04) * w
        v = gy * h + rng.uniform(-0.04, 0.04) * h
        z = dist * rng.uniform(0.85, 1.15)
        c = cam.rays([[u, v]])[0]
        c = c / c[2] * z
        tilt = math.radians(rng.uniform(20.0, 45.0)) * (1 if k % 2 else -1)
        tilt2 = math.radians(rng.uniform(-10.0, 10.0))
        spin = math.radians(rng.uniform(-20.0, 20.0))
        R = (rot_x(tilt) @ rot_y(tilt2)) if k % 4 < 2 else (rot_y(tilt) @ rot_x(tilt2))
        R = R @ rot_z(spin)
        poses.append(rigid(R, c - R @ [bw / 2, bh / 2, 0.0]))
    return poses


def galvo_board_poses(rig: VirtualRig, n: int = 3) -> list[np.ndarray]:
    """``n`` board poses for the projector calibration: facing the camera, centred on the
    working volume's centre and moved from -30 to +30 mm along the projector's beam (a different
    tilt each), so each galvo step is seen at ``n`` depths."""
    cam_c = rig.T_cam_from_turntable @ np.append(rig.object_center_mm, 1.0)
    beam = rig.galvo.rays([[2047.5, 2047.5]])[1][0]
    bw, bh = rig.board.size_mm
    offsets = np.linspace(-30.0, 30.0, n) if n > 1 else np.zeros(1)
    poses = []
    for k, off in enumerate(offsets):
        c = cam_c[:3] + off * beam
        R = rot_y(math.radians(12.0 * (k - (n - 1) / 2))) @ rot_x(math.radians(-15.0 + 8.0 * k))
        poses.append(rigid(R, c - R @ [bw / 2, bh / 2, 0.0]))
    return poses


def galvo_grid(n: int = 7, lo: int = 300, hi: int = 3795) -> np.ndarray:
    """``(n * n, 2)`` galvo steps on a regular grid, x fastest."""
    g = np.rint(np.linspace(lo, hi, n)).astype(int)
    return np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1).reshape(-1, 2)


# -- a calibration session's frames on disk ------------------------------------------------

def _write_png(path: Path, frame: np.ndarray, bit_depth: int) -> None:
    dtype = np.uint8 if bit_depth <= 8 else np.uint16
    ok, buf = cv2.imencode(".png", frame.astype(dtype))
    if not ok:  # pragma: no cover
        raise OSError(f"cannot encode {path}")
    with atomic_write(path, "wb", fsync=False) as f:
        f.write(buf.tobytes())


def write_calibration_set(out_dir, rig: VirtualRig | None = None, *, seed: int = 0,
                          n_intrinsics: int = 16, turntable_angles_deg=None,
                          n_galvo_poses: int = 3, galvo_steps=None) -> Path:
    """Render a whole calibration session and write it as ``torchsss calibrate`` reads it.

    Writes ``out_dir/intrinsics/NN.png``, ``turntable/NN.png``, ``galvo/PP/board.png`` +
    ``galvo/PP/SSSS.png`` (one spot each), ``frames.json`` and ``truth.json`` (the rig's truth:
    :meth:`VirtualRig.to_dict`, the board poses). Returns the path of ``frames.json``.

    Args:
        rig: the truth (default :func:`default_rig`).
        seed: the noise seed.
        n_intrinsics: board frames for intrinsics (:func:`intrinsics_poses`).
        turntable_angles_deg: table readings of the turntable frames (default 0, 40, ..., 320).
        n_galvo_poses: board poses of the projector calibration (:func:`galvo_board_poses`).
        galvo_steps: ``(N, 2)`` galvo steps shot at each pose (default :func:`galvo_grid`).
    """
    rig = rig or default_rig()
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    phot = rig.photometry
    angles = (np.arange(0.0, 360.0, 40.0) if turntable_angles_deg is None
              else np.asarray(turntable_angles_deg, np.float64))
    steps = galvo_grid() if galvo_steps is None else np.asarray(galvo_steps, int).reshape(-1, 2)
    manifest = {"format": "torchsss-calibration-frames", "version": 1,
                "board": rig.board.to_dict(), "image_size": list(rig.camera.image_size),
                "black_level": phot.black_level_dn, "saturation": phot.saturation_dn,
                "intrinsics": [], "turntable": {"board_height_mm": rig.board_height_mm,
                                                "frames": []},
                "galvo": {"poses": []}}
    truth = rig.to_dict()
    truth["intrinsics_poses"] = []
    truth["galvo_poses"] = []
    for k, T in enumerate(intrinsics_poses(rig, n_intrinsics, seed)):
        name = f"intrinsics/{k:02d}.png"
        frame, _ = render_frame(rig.camera, rig.board, T, phot, rng=rng)
        _write_png(out / name, frame, phot.bit_depth)
        manifest["intrinsics"].append(name)
        truth["intrinsics_poses"].append(T.tolist())
    for k, a in enumerate(angles):
        name = f"turntable/{k:02d}.png"
        T = board_on_turntable(rig.T_cam_from_turntable, float(a), rig.T_turntable_from_board)
        frame, _ = render_frame(rig.camera, rig.board, T, phot, rng=rng)
        _write_png(out / name, frame, phot.bit_depth)
        manifest["turntable"]["frames"].append({"file": name, "angle_deg": float(a)})
    origins, dirs = rig.galvo.rays(steps)
    for p, T in enumerate(galvo_board_poses(rig, n_galvo_poses)):
        base_name = f"galvo/{p:02d}/board.png"
        frame, base = render_frame(rig.camera, rig.board, T, phot, rng=rng)
        _write_png(out / base_name, frame, phot.bit_depth)
        spots = []
        for i, st in enumerate(steps):
            name = f"galvo/{p:02d}/{i:04d}.png"
            frame, _ = render_frame(rig.camera, rig.board, T, phot, rng=rng,
                                    laser=(origins[i], dirs[i]), base_signal=base)
            _write_png(out / name, frame, phot.bit_depth)
            spots.append({"file": name, "step": [int(st[0]), int(st[1])]})
        manifest["galvo"]["poses"].append({"board": base_name, "spots": spots})
        truth["galvo_poses"].append(T.tolist())
    write_json(out / "truth.json", json.loads(json.dumps(truth)))
    write_json(out / "frames.json", manifest)
    return out / "frames.json"


def with_photometry(rig: VirtualRig, **kw) -> VirtualRig:
    """``rig`` with some :class:`Photometry` fields changed."""
    return replace(rig, photometry=replace(rig.photometry, **kw))

"""The camera model of calibration and resampling: OpenCV's pinhole camera with lens distortion.

Frames and units: the camera frame is OpenCV's (x right, y down, z forward), lengths in mm. Pixel
coordinates are OpenCV's too: the centre of pixel ``(row i, column j)`` is at ``(u, v) = (j, i)``,
so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

A point ``X = (x, y, z)`` (camera frame, ``z > 0``) maps to normalized coordinates
``(x', y') = (x / z, y / z)``, then through the distortion (``dist``: OpenCV's ``k1 k2 p1 p2
[k3 [k4 k5 k6]]``; Brown 1966, Conrady 1919)::

    r^2 = x'^2 + y'^2
    R   = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x'' = x' R + 2 p1 x' y' + p2 (r^2 + 2 x'^2)
    y'' = y' R + p1 (r^2 + 2 y'^2) + 2 p2 x' y'

and the intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``: ``u = fx x'' + cx``,
``v = fy y'' + cy``. :func:`distort` is the forward map (equal to ``cv2.projectPoints``);
:func:`undistort` inverts it by Newton's method to 1e-12 (``cv2.undistortPoints`` stops after 5
fixed-point steps, which is not exact enough to render calibration frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchsss.capture.errors import CalibrationError

__all__ = ["CameraModel", "distort", "undistort", "check_dist"]

#: distortion vector lengths understood here (OpenCV's 4, 5 and 8 coefficient models)
DIST_LENGTHS = (4, 5, 8)


def check_dist(fn: str, dist) -> np.ndarray:
    """``dist`` as a float64 ``(8,)`` vector (missing coefficients 0); a one-line error else."""
    d = np.asarray(dist, dtype=np.float64).ravel()
    if d.size not in DIST_LENGTHS or not np.all(np.isfinite(d)):
        raise CalibrationError(f"{fn}: dist must be {DIST_LENGTHS} finite numbers (OpenCV's k1 k2 "
                               f"p1 p2 [k3 [k4 k5 k6]]); got {d.tolist()}")
    out = np.zeros(8)
    out[: d.size] = d
    return out


def _radial(r2, d):
    """Radial factor R(r^2) and its derivative dR/d(r^2) of the rational model."""
    k1, k2, _, _, k3, k4, k5, k6 = d
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    return num / den, (dnum * den - num * dden) / (den * den)


def distort(xn, yn, dist):
    """Normalized undistorted ``(x', y')`` -> distorted ``(x'', y'')`` (arrays of one shape)."""
    d = check_dist("distort()", dist)
    x = np.asarray(xn, np.float64)
    y = np.asarray(yn, np.float64)
    r2 = x * x + y * y
    R, _ = _radial(r2, d)
    p1, p2 = d[2], d[3]
    return (x * R + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * R + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort(xd, yd, dist, *, max_iter: int = 30, tol: float = 1e-13, start=None):
    """Invert :func:`distort`: distorted normalized ``(x'', y'')`` -> ``(x', y')``.

    Newton's method on the 2x2 system per point, started at ``start`` (a pair of arrays, a close
    guess) or at ``(x'', y'')``. Points where it does not converge (outside the region where the
    distortion is invertible) are NaN.
    """
    d = check_dist("undistort()", dist)
    xd = np.asarray(xd, np.float64)
    yd = np.asarray(yd, np.float64)
    if start is None:
        x, y = xd.copy(), yd.copy()
    else:
        x = np.array(np.broadcast_to(start[0], xd.shape), np.float64)
        y = np.array(np.broadcast_to(start[1], yd.shape), np.float64)
    p1, p2 = d[2], d[3]
    for _ in range(max_iter):
        r2 = x * x + y * y
        R, dR = _radial(r2, d)
        fx = x * R + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * R + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        # Jacobian of the distortion map (d r^2 / dx = 2x)
        a = R + 2 * x * x * dR + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dR + 2 * p1 * x + 2 * p2 * y
        c = b
        e = R + 2 * y * y * dR + 6 * p1 * y + 2 * p2 * x
        det = a * e - b * c
        dx = (e * fx - b * fy) / det
        dy = (a * fy - c * fx) / det
        x -= dx
        y -= dy
        if np.nanmax(np.abs(dx), initial=0.0) < tol and np.nanmax(np.abs(dy), initial=0.0) < tol:
            break
    ex, ey = distort(x, y, d)
    bad = ~(np.abs(ex - xd) < 1e-9) | ~(np.abs(ey - yd) < 1e-9)
    if np.any(bad):
        x = np.where(bad, np.nan, x)
        y = np.where(bad, np.nan, y)
    return x, y


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K (3, 3)``, distortion ``dist`` (OpenCV order) and ``image_size (W, H)``."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self):
        K = np.asarray(self.K, np.float64)
        fn = "CameraModel()"
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CalibrationError(f"{fn}: K must be a finite 3x3 matrix; got {K.tolist()}")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0 and K[1, 0] == 0
                and np.array_equal(K[2], [0, 0, 1])):
            raise CalibrationError(f"{fn}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                                   f"fx, fy > 0; got {K.tolist()}")
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0 or (w, h) != tuple(self.image_size):
            raise CalibrationError(f"{fn}: image_size must be two positive ints (W, H); got "
                                   f"{self.image_size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", np.asarray(self.dist, np.float64).ravel().copy())
        check_dist(fn, self.dist)
        object.__setattr__(self, "image_size", (w, h))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def project(self, points_mm) -> np.ndarray:
        """``(N, 3)`` camera-frame points [mm] -> ``(N, 2)`` pixel coordinates (NaN for z <= 0)."""
        X = np.asarray(points_mm, np.float64).reshape(-1, 3)
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 0, X[:, 0] / z, np.nan)
            yn = np.where(z > 0, X[:, 1] / z, np.nan)
        xd, yd = distort(xn, yn, self.dist)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    def normalized(self, pixels) -> np.ndarray:
        """``(N, 2)`` pixel coordinates -> ``(N, 2)`` undistorted normalized ``(x/z, y/z)``."""
        p = np.asarray(pixels, np.float64).reshape(-1, 2)
        x, y = undistort((p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy, self.dist)
        return np.stack([x, y], axis=1)

    def rays(self, pixels) -> np.ndarray:
        """``(N, 2)`` pixel coordinates -> ``(N, 3)`` unit ray directions in the camera frame."""
        n = self.normalized(pixels)
        r = np.concatenate([n, np.ones((len(n), 1))], axis=1)
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    def to_dict(self) -> dict:
        return {"image_size": list(self.image_size), "K": self.K.tolist(),
                "dist": self.dist.tolist()}

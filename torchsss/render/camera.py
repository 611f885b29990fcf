"""The pinhole camera of a relit image and the pixel-to-texel map it gives on an atlas.

:class:`Camera` (position, look-at point, field of view, image size [px]) makes one ray per
pixel; :class:`CameraView` records where those rays land in the texel grid (bilinear footprint
over valid texels, the exit cosine). :func:`torchsss.render.relight.view` computes a
``CameraView`` by ray casting and :func:`torchsss.render.relight.render` applies it per frame.

Imports numpy and ``torchsss.render.vectors``; never torch, onnxruntime, the other render
modules, ``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from torchsss.render.vectors import RelightError, look_at_frame, vec3

__all__ = ["Camera", "CameraView"]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        position_mm: ``(3,)`` eye [mm].
        look_at_mm: ``(3,)`` the point at the image centre [mm].
        fov_deg: full horizontal field of view [degrees].
        width_px, height_px: image size [pixels].
        up: ``(3,)`` up direction.
    """

    position_mm: tuple
    look_at_mm: tuple
    fov_deg: float = 30.0
    width_px: int = 256
    height_px: int = 256
    up: tuple = (0.0, 0.0, 1.0)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(origins (N, 3), unit directions (N, 3))``, row-major pixels, row 0 at the top."""
        fn = "Camera.rays"
        if not (int(self.width_px) >= 1 and int(self.height_px) >= 1
                and 0 < float(self.fov_deg) < 180):
            raise RelightError(f"{fn}(): width_px, height_px must be >= 1 and fov_deg in (0, "
                               f"180); got {self.width_px}, {self.height_px}, {self.fov_deg}")
        eye = vec3(fn, "position_mm", self.position_mm)
        f, r, u = look_at_frame(fn, eye, vec3(fn, "look_at_mm", self.look_at_mm), self.up)
        w, h = int(self.width_px), int(self.height_px)
        t = math.tan(math.radians(self.fov_deg) / 2)
        sx = ((np.arange(w) + 0.5) / w * 2 - 1) * t
        sy = (1 - (np.arange(h) + 0.5) / h * 2) * t * h / w
        yy, xx = np.meshgrid(sy, sx, indexing="ij")
        d = f[None] + xx.reshape(-1, 1) * r[None] + yy.reshape(-1, 1) * u[None]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(eye, d.shape).copy(), d


@dataclass(frozen=True)
class CameraView:
    """Where each pixel of a camera lands in the texel grid (computed once, reused per frame).

    Attributes:
        hit: ``(h, w)`` bool, the pixel sees the object.
        texel: ``(N_hit, 4)`` int64 flat texel indices of the bilinear footprint.
        weight: ``(N_hit, 4)`` float32 bilinear weights over valid texels (rows sum to 1; 0 for
            a pixel whose footprint has no valid texel).
        cos_o: ``(N_hit,)`` cosine between the surface normal and the direction to the eye.
        camera: the :class:`Camera`.
    """

    hit: np.ndarray
    texel: np.ndarray
    weight: np.ndarray
    cos_o: np.ndarray
    camera: Camera


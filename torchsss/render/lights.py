"""Lights for relighting, as frozen dataclasses, and the per-texel illumination they produce.

:class:`PointLight` (isotropic), :class:`SpotLight` (a cone with a smooth edge),
:class:`LaserSpot` (a collimated Gaussian beam) and :class:`ProjectedPattern` (a pinhole
projector whose intensity is an image, see :func:`make_pattern`) describe a light in mm, W and
W sr^-1; :func:`torchsss.render.relight.illuminate` turns one into an :class:`Illumination` of
an atlas. The dataclasses hold values only; the checks run where they are used.

Imports numpy, PIL (for pattern image files, on use) and ``torchsss.render.vectors``; never
torch, onnxruntime, the other render modules, ``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchsss.render.vectors import RelightError

__all__ = [
    "PointLight",
    "SpotLight",
    "LaserSpot",
    "ProjectedPattern",
    "make_pattern",
    "Illumination",
]


@dataclass(frozen=True)
class PointLight:
    """An isotropic point light.

    Attributes:
        position_mm: ``(3,)`` position [mm].
        intensity_w_sr: radiant intensity [W sr^-1], one number or one per channel.
    """

    position_mm: tuple
    intensity_w_sr: object = 1.0
    kind: str = field(default="point", init=False)


@dataclass(frozen=True)
class SpotLight:
    """A point light limited to a cone, with a smooth edge.

    Attributes:
        position_mm: ``(3,)`` position [mm].
        direction: ``(3,)`` axis of the cone (where it points).
        intensity_w_sr: on-axis radiant intensity [W sr^-1] (number or per channel).
        cone_deg: half-angle where the intensity reaches zero [degrees].
        falloff_deg: width of the smooth (smoothstep) edge inside ``cone_deg`` [degrees].
    """

    position_mm: tuple
    direction: tuple
    intensity_w_sr: object = 1.0
    cone_deg: float = 20.0
    falloff_deg: float = 5.0
    kind: str = field(default="spot", init=False)


@dataclass(frozen=True)
class LaserSpot:
    """A collimated Gaussian beam (a laser pointer).

    Attributes:
        origin_mm: ``(3,)`` a point on the beam axis before the object [mm].
        direction: ``(3,)`` beam direction.
        power_w: beam power [W] (number or per channel).
        radius_mm: ``1/e^2`` beam radius ``w`` [mm].
    """

    origin_mm: tuple
    direction: tuple
    power_w: object = 1e-3
    radius_mm: float = 0.5
    kind: str = field(default="laser", init=False)


@dataclass(frozen=True)
class ProjectedPattern:
    """A pinhole projector: a point light whose intensity is an image.

    Attributes:
        position_mm: ``(3,)`` projector centre [mm].
        look_at_mm: ``(3,)`` the point the optical axis passes through [mm].
        pattern: ``(h, w)`` or ``(C, h, w)`` array of values in [0, 1] (row 0 at the top).
        intensity_w_sr: radiant intensity of a pattern value of 1 [W sr^-1].
        fov_deg: full horizontal field of view [degrees].
        up: ``(3,)`` the image's up direction.
    """

    position_mm: tuple
    look_at_mm: tuple
    pattern: np.ndarray
    intensity_w_sr: object = 1.0
    fov_deg: float = 30.0
    up: tuple = (0.0, 0.0, 1.0)
    kind: str = field(default="pattern", init=False)


def make_pattern(spec: str, size: int = 256) -> np.ndarray:
    """A projector pattern by name: ``checker:N`` (N x N squares), ``stripes:N`` (N vertical
    bars), ``dots:N`` (an N x N grid of discs), or a path to an image file (grey, in [0, 1]).

    Returns:
        ``(size, size)`` float32 (files: their own size, ``(3, h, w)`` for colour images).
    """
    fn = "make_pattern"
    name, _, arg = str(spec).partition(":")
    if name in ("checker", "stripes", "dots"):
        try:
            n = int(arg) if arg else 8
        except ValueError:
            raise RelightError(f"{fn}(): spec must be NAME:N with an integer N; got "
                               f"{spec!r}") from None
        if n < 1:
            raise RelightError(f"{fn}(): N must be >= 1; got {spec!r}")
        t = (np.arange(size) + 0.5) / size * n
        ii, jj = np.meshgrid(t, t, indexing="ij")
        if name == "checker":
            p = ((np.floor(ii) + np.floor(jj)) % 2 == 0)
        elif name == "stripes":
            p = np.floor(jj) % 2 == 0
        else:
            p = ((ii % 1 - 0.5) ** 2 + (jj % 1 - 0.5) ** 2) < 0.3**2
        return p.astype(np.float32)
    path = Path(spec)
    if not path.is_file():
        raise RelightError(f"{fn}(): spec must be checker:N, stripes:N, dots:N or an image file; "
                           f"got {spec!r}")
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    return np.ascontiguousarray(img.transpose(2, 0, 1))


@dataclass(frozen=True)
class Illumination:
    """Per-texel illumination of an atlas.

    Attributes:
        irradiance: ``(C, H, W)`` float32 irradiance on the surface ``E_s`` [W mm^-2] (cosine and
            shadowing included; 0 outside the mask).
        cos_i: ``(H, W)`` float32 cosine of the incidence angle (0 where unlit or back-facing);
            over a texel's footprint, the irradiance-weighted mean.
        samples: ``None`` (``irradiance`` and ``cos_i`` are all there is), or the footprint
            samples the texel means were made of, ``(texel (N,) int64 flat index, weight (C, N)
            float64, cos (N,) float64)``: texel ``t``'s irradiance is the sum of ``weight`` over
            its samples, and the flux entering it ``A_t sum weight F_t(cos)``, so the Fresnel
            term follows the incidence angle within the footprint (lit samples only).
    """

    irradiance: np.ndarray
    cos_i: np.ndarray
    samples: tuple | None = None


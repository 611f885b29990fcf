"""render: relighting with an exported transfer model, in onnxruntime.

- ``lights``: :class:`PointLight`, :class:`SpotLight`, :class:`LaserSpot`,
  :class:`ProjectedPattern`, :func:`make_pattern`, :class:`Illumination`.
- ``camera``: :class:`Camera` (pinhole) and :class:`CameraView` (its pixel-to-texel map).
- ``relight``: the chain -- :func:`illuminate` (irradiance per texel, shadow rays),
  :func:`entering_flux` (entry Fresnel), :func:`view` and :func:`render` (camera lookup, exit
  Fresnel), :func:`relight` (all of it, written as EXR/PNG/GIF/JSON) and their helpers.
- ``runtime``: :class:`OnnxTransfer`, the exported model in onnxruntime.
- ``vectors``: the checked 3-vectors and look-at frame the others share, :class:`RelightError`.

Stage ``render`` is above ``deploy`` (it reads what the export writes, through
``torchsss.deploy.runtime`` and ``torchsss.deploy.sidecar``); it never imports ``torchsss.demo``
or ``torchsss.cli``, and never runs the model in torch.
"""

from __future__ import annotations

from torchsss.render.camera import Camera, CameraView
from torchsss.render.lights import (
    Illumination,
    LaserSpot,
    PointLight,
    ProjectedPattern,
    SpotLight,
    make_pattern,
)
from torchsss.render.relight import (
    atlas_bounds,
    default_camera,
    default_light_position,
    entering_flux,
    exit_radiance_factor,
    flux_summary,
    illuminate,
    load_atlas_for_mesh,
    orbit,
    rel_l2,
    relight,
    render,
    scene_mesh,
    to_display,
    view,
    write_gif,
)
from torchsss.render.runtime import OnnxTransfer
from torchsss.render.vectors import RelightError

__all__ = [
    "PointLight",
    "SpotLight",
    "LaserSpot",
    "ProjectedPattern",
    "Illumination",
    "Camera",
    "CameraView",
    "OnnxTransfer",
    "RelightError",
    "make_pattern",
    "scene_mesh",
    "atlas_bounds",
    "illuminate",
    "entering_flux",
    "flux_summary",
    "exit_radiance_factor",
    "default_camera",
    "default_light_position",
    "view",
    "render",
    "rel_l2",
    "orbit",
    "load_atlas_for_mesh",
    "relight",
    "to_display",
    "write_gif",
]

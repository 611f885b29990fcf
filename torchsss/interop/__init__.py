"""The fitted material in other renderers: Mitsuba 3, Blender (Cycles / EEVEE), pbrt-v4.

``torchsss interop MODEL --to mitsuba|blender|pbrt --out DIR`` (docs/interop.md). What is
carried over is the physical prior of the fitted model -- the per-texel ``sigma_a``,
``sigma_s'`` maps [mm^-1] and ``eta`` (:mod:`torchsss.interop.maps`) -- not its learned
corrections. One module per target: :mod:`~torchsss.interop.mitsuba` (heterogeneous medium in a
dielectric), :mod:`~torchsss.interop.blender` (Principled BSDF subsurface textures by the
Christensen-Burley inversion, bpy script), :mod:`~torchsss.interop.pbrt` (``subsurface``
material with image textures).

Stage: above ``torchsss.deploy`` and ``torchsss.render`` (reads the export, uses relight's
default light and camera), below ``torchsss.demo`` and ``torchsss.cli``.
"""

from __future__ import annotations

from torchsss.interop.maps import (
    FittedMaterial,
    InteropError,
    homogeneous_material,
    load_material,
    maps_path,
    material_from_checkpoint,
    read_maps_exr,
    write_maps_exr,
)

__all__ = [
    "TARGETS",
    "FittedMaterial",
    "InteropError",
    "homogeneous_material",
    "load_material",
    "maps_path",
    "material_from_checkpoint",
    "read_maps_exr",
    "write_maps_exr",
    "write_target",
]

TARGETS = ("mitsuba", "blender", "pbrt")


def write_target(target: str, material: FittedMaterial, out_dir, **options) -> dict:
    """Write ``material`` for ``target`` (one of :data:`TARGETS`) into ``out_dir``; returns the
    target writer's dict (``scene``, ``files``, ...). ``options``: ``light_position_mm``,
    ``intensity_w_sr``, ``camera``, ``spp`` (mitsuba, pbrt), ``voxel_mm``, ``light_radius_mm``
    (mitsuba)."""
    if target not in TARGETS:
        raise InteropError(f"write_target(): target must be one of {list(TARGETS)}; got "
                           f"{target!r}")
    if target == "mitsuba":
        from torchsss.interop.mitsuba import write_mitsuba_scene

        return write_mitsuba_scene(material, out_dir, **options)
    if target == "pbrt":
        from torchsss.interop.pbrt import write_pbrt_scene

        options = {k: v for k, v in options.items() if k not in ("voxel_mm", "light_radius_mm")}
        return write_pbrt_scene(material, out_dir, **options)
    from torchsss.interop.blender import write_blender

    return write_blender(material, out_dir)

"""Mitsuba 3: the fitted maps as a heterogeneous medium inside a dielectric boundary.

The scene (``NAME.xml``, Mitsuba 3 scene format 3.0.0) is in **millimetres**: the mesh
(``NAME.ply``, mm, with UVs and smooth normals), the medium coefficients in mm^-1 (the medium's
``scale`` is 1), the light and the camera in mm, radiance in W mm^-2 sr^-1 for a light given in
W sr^-1 (the same units as ``torchsss relight``).

- **Medium**: ``heterogeneous`` with ``sigma_t`` and ``albedo`` ``gridvolume`` files
  (``NAME_sigma_t.vol``, ``NAME_albedo.vol``, Mitsuba's binary ``.vol`` format, 3 channels,
  float32) over the mesh's bounding box padded by one voxel. The maps live on the surface; the
  grid is filled by **extrusion along the nearest surface texel**: each voxel takes the
  ``sigma_a``, ``sigma_s'`` of the valid texel whose 3-D centre (``atlas.position``) is
  closest to the voxel centre. Phase function isotropic (``g = 0``), so ``sigma_s = sigma_s'``;
  ``sigma_t = sigma_a + sigma_s'``, ``albedo = sigma_s' / sigma_t``. Channel c of the model is
  RGB channel c (635 nm -> R, 532 nm -> G, 476 nm -> B for the shipped example); a 1-channel
  model is repeated on R, G, B; other channel counts are refused.
- **Boundary**: ``dielectric`` with ``int_ior`` = the fitted ``eta``, ``ext_ior`` = 1 (the
  relative index the fit used), the medium as the shape's interior.
- **Light**: Mitsuba's ``volpath`` cannot connect a delta light through a smooth dielectric
  (next-event estimation from inside the medium is blocked by the interface), so a point light
  of intensity ``I`` [W sr^-1] at ``p`` becomes a spherical area light of radius ``r`` centred at
  ``p`` with radiance ``I / (pi r^2)``: outside the sphere its irradiance on any surface that
  sees all of it equals the point light's ``I cos / d^2`` exactly; the Fresnel transmittance is
  averaged over the sphere's angular extent instead of taken at one angle.
- **Integrator**: ``volpath``, ``max_depth = -1`` (unbounded; Russian roulette from depth 5).

Imports numpy, scipy, ``torchsss.io.files`` and the render room's light / camera defaults;
``mitsuba`` only on use (:func:`check_variant`, :func:`render_scene`).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from torchsss.interop.maps import FittedMaterial, InteropError, write_ply

__all__ = ["DEFAULT_VARIANT", "voxelize", "write_vol", "read_vol", "write_mitsuba_scene",
           "check_variant", "render_scene"]

DEFAULT_VARIANT = "scalar_rgb"
MAX_VOXELS = 256**3


def _rgb(material: FittedMaterial, fn: str) -> tuple[np.ndarray, np.ndarray]:
    C = material.channels
    if C not in (1, 3):
        raise InteropError(f"{fn}(): Mitsuba's RGB variants need a 1- or 3-channel model; got "
                           f"{C} channels")
    sa, ss = material.sigma_a, material.sigma_s_prime
    if C == 1:
        sa, ss = np.repeat(sa, 3, 0), np.repeat(ss, 3, 0)
    return sa, ss


def voxelize(material: FittedMaterial, voxel_mm: float | None = None):
    """The medium grid: ``(sigma_t, albedo, lo, hi)`` with ``(Z, Y, X, 3)`` float32 grids and the
    box corners [mm]; each voxel takes its nearest valid texel's coefficients.

    ``voxel_mm`` defaults to the median texel pitch (``sqrt`` of the texel area), at least
    1/128 of the largest extent.
    """
    from scipy.spatial import cKDTree

    fn = "voxelize"
    sa, ss = _rgb(material, fn)
    atlas = material.atlas
    m = material.mask
    pts = np.asarray(atlas.position, np.float64)[m]
    if len(pts) == 0:
        raise InteropError(f"{fn}(): the atlas has no valid texels")
    v = np.asarray(atlas.vertices, np.float64)
    ext = v.max(0) - v.min(0)
    if voxel_mm is None:
        voxel_mm = max(float(np.median(np.sqrt(np.asarray(atlas.area_mm2)[m]))),
                       float(ext.max()) / 128)
    if not (isinstance(voxel_mm, (int, float)) and math.isfinite(voxel_mm) and voxel_mm > 0):
        raise InteropError(f"{fn}(): voxel_mm must be a finite number > 0; got {voxel_mm!r}")
    lo = v.min(0) - voxel_mm
    n = np.maximum(np.ceil((v.max(0) + voxel_mm - lo) / voxel_mm).astype(int), 2)
    if int(np.prod(n)) > MAX_VOXELS:
        raise InteropError(f"{fn}(): voxel_mm {voxel_mm:g} gives {n[0]}x{n[1]}x{n[2]} voxels, "
                           f"more than {MAX_VOXELS}; pass a larger --voxel-mm")
    hi = lo + n * voxel_mm
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * voxel_mm for k in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    centres = np.stack([xx, yy, zz], -1).reshape(-1, 3)
    _, nearest = cKDTree(pts).query(centres)
    sa_t = sa[:, m].T[nearest]  # (n_vox, 3)
    ss_t = ss[:, m].T[nearest]
    st = sa_t + ss_t
    shape = (n[2], n[1], n[0], 3)
    return (st.reshape(shape).astype(np.float32), (ss_t / st).reshape(shape).astype(np.float32),
            lo, hi)


def write_vol(path, data: np.ndarray, lo, hi) -> Path:
    """Mitsuba's binary ``.vol``: ``VOL`` + version 3, encoding 1 (float32), x/y/z resolution,
    channels, the bounding box (6 float32), then the values, x fastest; ``data`` is
    ``(Z, Y, X, C)``."""
    from torchsss.io.files import atomic_write

    Z, Y, X, C = data.shape
    with atomic_write(path, "wb") as fh:
        fh.write(b"VOL" + bytes([3]))
        fh.write(struct.pack("<iiiii", 1, X, Y, Z, C))
        fh.write(struct.pack("<6f", *[float(t) for t in lo], *[float(t) for t in hi]))
        fh.write(np.ascontiguousarray(data, "<f4").tobytes())
    return Path(path)


def read_vol(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a ``.vol`` written by :func:`write_vol`: ``(data (Z, Y, X, C), lo, hi)``."""
    fn = "read_vol"
    raw = Path(path).read_bytes()
    if raw[:3] != b"VOL" or raw[3] != 3:
        raise InteropError(f"{fn}(): {str(path)!r} must be a version-3 Mitsuba .vol file")
    enc, X, Y, Z, C = struct.unpack_from("<iiiii", raw, 4)
    if enc != 1:
        raise InteropError(f"{fn}(): {str(path)!r} must hold float32 data; encoding {enc}")
    box = np.array(struct.unpack_from("<6f", raw, 24), np.float64)
    data = np.frombuffer(raw, "<f4", X * Y * Z * C, 48).reshape(Z, Y, X, C)
    return data, box[:3], box[3:]


def _v(x) -> str:
    return ", ".join(f"{float(t):.9g}" for t in x)


def write_mitsuba_scene(material: FittedMaterial, out_dir, *, light_position_mm=None,
                        intensity_w_sr=1.0, light_radius_mm: float | None = None, camera=None,
                        spp: int = 256, voxel_mm: float | None = None) -> dict:
    """Write ``NAME.xml``, ``NAME.ply``, ``NAME_sigma_t.vol``, ``NAME_albedo.vol`` into
    ``out_dir``; returns ``{"scene": path, "files": [...], "voxels": [X, Y, Z], ...}``.

    Args:
        light_position_mm, intensity_w_sr: the point light of ``torchsss relight --light point``
            (default: its default position, 1 W sr^-1).
        light_radius_mm: radius of the sphere light that stands in for it (default 0.35 x the
            light's distance to the object's centre, at most what keeps the sphere outside the
            object's bounding sphere).
        camera: a :class:`torchsss.render.Camera` (default ``torchsss relight``'s).
        spp: samples per pixel (the scene's ``$spp`` default; ``mitsuba -D spp=N`` overrides).
    """
    from torchsss.render.relight import atlas_bounds, default_camera, default_light_position

    fn = "write_mitsuba_scene"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atlas = material.atlas
    name = material.name
    st, al, lo, hi = voxelize(material, voxel_mm)
    pos = np.asarray(default_light_position(atlas) if light_position_mm is None
                     else light_position_mm, np.float64)
    centre, _ = atlas_bounds(atlas)
    r_obj = float(np.linalg.norm(np.asarray(atlas.mesh_vertices) - centre, axis=1).max())
    dist = float(np.linalg.norm(pos - centre))
    if light_radius_mm is None:
        light_radius_mm = min(0.35 * dist, 0.9 * (dist - r_obj))
    if not (light_radius_mm > 0 and dist - light_radius_mm > r_obj):
        raise InteropError(f"{fn}(): the sphere light (radius {light_radius_mm:.4g} mm at "
                           f"{dist:.4g} mm from the centre) must lie outside the object's "
                           f"bounding sphere (radius {r_obj:.4g} mm); move the light out")
    inten = np.broadcast_to(np.asarray(intensity_w_sr, np.float64).reshape(-1), (3,)) \
        if np.size(intensity_w_sr) in (1, 3) else None
    if inten is None:
        raise InteropError(f"{fn}(): intensity_w_sr must be one number or 3; got "
                           f"{intensity_w_sr!r}")
    radiance = inten / (math.pi * light_radius_mm**2)
    cam = camera or default_camera(atlas)
    files = [write_ply(out / f"{name}.ply", atlas),
             write_vol(out / f"{name}_sigma_t.vol", st, lo, hi),
             write_vol(out / f"{name}_albedo.vol", al, lo, hi)]
    ext = hi - lo
    tw = (f'<transform name="to_world"><scale value="{_v(ext)}"/>'
          f'<translate value="{_v(lo)}"/></transform>')
    q = quoteattr
    xml = f"""<?xml version="1.0" encoding="utf-8"?>
<!-- torchsss interop: {q(material.source)[1:-1]}. Units: mm (lengths), mm^-1 (coefficients),
     W sr^-1 (light intensity), W mm^-2 sr^-1 (radiance). Medium: the fitted maps extruded
     along the nearest surface texel; g = 0 so sigma_s = sigma_s'. -->
<scene version="3.0.0">
    <default name="spp" value="{int(spp)}"/>
    <integrator type="volpath">
        <integer name="max_depth" value="-1"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="{float(cam.fov_deg):.9g}"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="{_v(cam.position_mm)}" target="{_v(cam.look_at_mm)}" up="{_v(cam.up)}"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="{int(cam.width_px)}"/>
            <integer name="height" value="{int(cam.height_px)}"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <!-- the point light (intensity {_v(inten)} W/sr) as a sphere light of the same intensity -->
    <shape type="sphere" id="light">
        <point name="center" value="{_v(pos)}"/>
        <float name="radius" value="{light_radius_mm:.9g}"/>
        <emitter type="area">
            <rgb name="radiance" value="{_v(radiance)}"/>
        </emitter>
    </shape>
    <medium type="heterogeneous" id="fitted">
        <volume type="gridvolume" name="sigma_t">
            <string name="filename" value={q(f"{name}_sigma_t.vol")}/>
            {tw}
        </volume>
        <volume type="gridvolume" name="albedo">
            <string name="filename" value={q(f"{name}_albedo.vol")}/>
            {tw}
        </volume>
        <float name="scale" value="1"/>
        <phase type="isotropic"/>
    </medium>
    <shape type="ply" id="object">
        <string name="filename" value={q(f"{name}.ply")}/>
        <bsdf type="dielectric">
            <float name="int_ior" value="{material.eta:.9g}"/>
            <float name="ext_ior" value="1"/>
        </bsdf>
        <ref name="interior" id="fitted"/>
    </shape>
</scene>
"""
    from torchsss.io.files import write_text

    scene = out / f"{name}.xml"
    write_text(scene, xml)
    return {"scene": str(scene), "files": [str(scene)] + [str(f) for f in files],
            "voxels": [int(st.shape[2]), int(st.shape[1]), int(st.shape[0])],
            "voxel_mm": float((hi - lo)[0] / st.shape[2]), "light_radius_mm": light_radius_mm,
            "units": "mm"}


def check_variant(variant: str):
    """Import mitsuba and select ``variant``; returns the module. One-line errors."""
    fn = "check_variant"
    try:
        import mitsuba as mi
    except ImportError:
        raise InteropError(f"{fn}(): mitsuba is not installed (pip install mitsuba); needed for "
                           f"variant {variant!r}") from None
    have = list(mi.variants())
    if variant not in have:
        raise InteropError(f"{fn}(): variant must be one of the installed Mitsuba variants "
                           f"{have}; got {variant!r}")
    try:
        mi.set_variant(variant)
    except Exception as exc:  # llvm/cuda variants without their backend
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InteropError(f"{fn}(): Mitsuba variant {variant!r} cannot run here ({first}); "
                           f"use {DEFAULT_VARIANT!r}") from None
    return mi


def render_scene(scene_path, *, variant: str = DEFAULT_VARIANT, spp: int | None = None,
                 seed: int = 0) -> np.ndarray:
    """Render ``NAME.xml`` with Mitsuba; returns the ``(3, h, w)`` float64 radiance image."""
    mi = check_variant(variant)
    kw = {} if spp is None else {"spp": str(int(spp))}
    scene = mi.load_file(str(scene_path), **kw)
    img = np.array(mi.render(scene, seed=int(seed)), np.float64)
    return np.moveaxis(img[..., :3], -1, 0)

"""``torchsss relight``: light an object with an exported model in onnxruntime, write images."""

from __future__ import annotations

import argparse
import os
import sys

from torchsss.cli import CLIError, print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, staged_dir, writing

# the largest image side [px]: the camera view casts one ray per pixel and keeps a few float
# arrays per pixel (4096 x 4096 is ~17 M rays, a few GB)
MAX_SIZE_PX = 4096


def _light(args, atlas, channels):
    import numpy as np

    from torchsss import render as R

    center = R.atlas_bounds(atlas)[0]
    pos = np.asarray(args.pos, float) if args.pos else R.default_light_position(atlas)
    target = np.asarray(args.target, float) if args.target else center
    direction = target - pos
    if args.light == "point":
        return R.PointLight(tuple(pos), args.intensity)
    if args.light == "spot":
        return R.SpotLight(tuple(pos), tuple(direction), args.intensity, cone_deg=args.cone_deg,
                           falloff_deg=min(args.falloff_deg, args.cone_deg))
    if args.light == "laser":
        return R.LaserSpot(tuple(pos), tuple(direction), args.power_w, radius_mm=args.radius_mm)
    return R.ProjectedPattern(tuple(pos), tuple(target), R.make_pattern(args.pattern),
                              args.intensity, fov_deg=args.fov_deg)


def run(args) -> int:
    from tqdm import tqdm

    from torchsss import render as R
    from torchsss.io.files import sha256_file

    refuse_existing(args, ("--out", args.out))
    try:
        model = R.OnnxTransfer(args.model, threads=args.threads)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    meta = model.meta
    if meta.get("mesh_sha256") and not args.allow_other_mesh:
        got = sha256_file(args.mesh) if os.path.isfile(args.mesh) else None
        if got is not None and got != meta["mesh_sha256"]:
            raise CLIError(f"--mesh {args.mesh!r} is not the mesh this model was fitted on "
                           f"(sha256 {got[:12]}... != {meta['mesh_sha256'][:12]}... in the "
                           f"sidecar); pass --allow-other-mesh to use it anyway")
    atlas_path = args.atlas
    if atlas_path is None and model.atlas_path is not None and model.atlas_path.is_file():
        atlas_path = model.atlas_path
    atlas = R.load_atlas_for_mesh(args.mesh, atlas_path, meta["texture_size"])
    H, W = atlas.mask.shape
    if (H, W) != tuple(meta["texture_size"]):
        raise CLIError(f"the model expects input E of shape (batch, {meta['channels']}, "
                       f"{meta['texture_size'][0]}, {meta['texture_size'][1]}) but the atlas "
                       f"of {args.mesh!r} has {H}x{W} texels; use the mesh/atlas the model was "
                       f"exported with")
    eta = args.eta if args.eta is not None else model.eta
    if eta is None:
        raise CLIError("the sidecar has no eta; pass --eta")
    light = _light(args, atlas, model.channels)
    w, h = args.size
    camera = R.default_camera(atlas, w, h)
    if args.camera_pos:
        camera = R.Camera(tuple(args.camera_pos), camera.look_at_mm, camera.fov_deg, w, h)
    # steps: illuminate, model, render (+ orbit), then the files moved into place
    bar = tqdm(total=5 if args.frames else 4, desc="relight", file=sys.stderr,
               disable=args.quiet)

    def step(msg):
        bar.set_postfix_str(msg)
        bar.update(1)

    # written into a hidden sibling folder renamed to --out at the end: a full disk, an error
    # or Ctrl-C leaves no half-written --out (and an --overwrite'n one as it was)
    try:
        with writing(args.out), staged_dir(args.out) as tmp:
            res = R.relight(model, atlas, light, tmp, camera=camera, eta=eta,
                            frames=args.frames, shadows=not args.no_shadows, progress=step)
        step("written")
    finally:
        bar.close()
    if args.json:
        print_json(res)
    else:
        print(f"wrote {args.out}/image.png, image.exr, exitance.exr, flux.exr"
              + (", orbit.gif" if args.frames else "") + ", relight.json "
              f"({R.flux_summary(res)}, model "
              f"{res['timings_s']['model_s'] * 1e3:.1f} ms)")
    return 0


def _size(s: str):
    """``--size WxH``: a usage error (one line, exit 2) unless 1 <= W, H <= MAX_SIZE_PX."""
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WxH pixels (e.g. 256x256); got {s!r}") from None
    if not (1 <= w <= MAX_SIZE_PX and 1 <= h <= MAX_SIZE_PX):
        raise argparse.ArgumentTypeError(f"width and height must lie in [1, {MAX_SIZE_PX}] "
                                         f"pixels; got {s!r}")
    return w, h


def register(sub) -> None:
    p = sub.add_parser(
        "relight", help="relight an object with an exported model (onnxruntime)",
        description="Compute the irradiance on the mesh's texels for a light (ray-cast shadows, "
        "Fresnel transmission at entry), run the exported model in onnxruntime, apply the exit "
        "Fresnel term and write EXR + PNG images (and an orbit GIF with --frames). Units: mm, "
        "W, sr.")
    p.add_argument("model", help="exported model NAME.onnx (its sidecar NAME.json next to it)")
    p.add_argument("--mesh", required=True, help="the mesh with UVs the model was fitted on "
                   "(atlas.npz next to it is used when present)")
    p.add_argument("--atlas", help="atlas.npz of the texel grid (default: the sidecar's "
                   "atlas_file next to the model, else atlas.npz next to the mesh)")
    p.add_argument("--light", choices=["point", "spot", "laser", "pattern"], default="point",
                   help="light type (default point)")
    p.add_argument("--pos", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="light position / laser origin [mm] (default: up and to the side)")
    p.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="where a spot, laser or projector points [mm] (default: the centre)")
    p.add_argument("--intensity", type=float, nargs="+", default=[1.0],
                   help="radiant intensity [W/sr], one or one per channel (point/spot/pattern)")
    p.add_argument("--power-w", type=float, nargs="+", default=[1e-3],
                   help="laser power [W] (default 1e-3)")
    p.add_argument("--radius-mm", type=float, default=0.5, help="laser 1/e^2 radius [mm]")
    p.add_argument("--cone-deg", type=float, default=20.0, help="spot half-angle [deg]")
    p.add_argument("--falloff-deg", type=float, default=5.0, help="spot soft edge [deg]")
    p.add_argument("--pattern", default="checker:8",
                   help="projector pattern: checker:N, stripes:N, dots:N or an image file")
    p.add_argument("--fov-deg", type=float, default=30.0, help="projector field of view [deg]")
    p.add_argument("--eta", type=float, help="index of refraction (default: the sidecar's)")
    p.add_argument("--size", type=_size, default=(256, 256),
                   help=f"image WxH pixels, each at most {MAX_SIZE_PX} (default 256x256)")
    p.add_argument("--camera-pos", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="camera position [mm] (default: framing the object)")
    p.add_argument("--frames", type=int, default=0,
                   help="also write orbit.gif with the light circling in N frames")
    p.add_argument("--no-shadows", action="store_true", help="skip the shadow rays")
    p.add_argument("--allow-other-mesh", action="store_true",
                   help="use a mesh whose hash differs from the sidecar's")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    p.add_argument("--out", required=True, help="output folder (absent or empty, or "
                   "--overwrite; written whole or not at all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print relight.json")
    add_overwrite(p)
    p.set_defaults(func=run)

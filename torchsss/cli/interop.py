"""``torchsss interop``: the fitted material as a Mitsuba 3, Blender or pbrt-v4 scene."""

from __future__ import annotations

import sys
from pathlib import Path

from torchsss.cli import CLIError, print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, staged_dir, writing

TARGETS = ("mitsuba", "blender", "pbrt")


def _size(s: str):
    import argparse

    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WxH pixels (e.g. 128x128); got {s!r}") from None
    if not (1 <= w <= 4096 and 1 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"width and height must lie in [1, 4096]; got {s!r}")
    return w, h


def run(args) -> int:
    if args.to not in TARGETS:
        raise CLIError(f"--to must be one of {list(TARGETS)}; got {args.to!r}")
    if args.to != "mitsuba" and (args.render or args.variant):
        raise CLIError(f"--render and --variant are for --to mitsuba; got --to {args.to}")
    if args.spp < 1:
        raise CLIError(f"--spp must be >= 1; got {args.spp}")
    refuse_existing(args, ("--out", args.out))
    variant = args.variant or "scalar_rgb"
    from torchsss.interop import InteropError, load_material, write_target
    from torchsss.render.relight import default_camera

    try:
        if args.to == "mitsuba" and (args.render or args.variant):
            from torchsss.interop.mitsuba import check_variant

            check_variant(variant)  # before any work: a bad variant writes nothing
        say = None if args.quiet else (lambda s: print(s, file=sys.stderr))
        mat, info = load_material(args.model, checkpoint=args.checkpoint, log=say)
        cam = default_camera(mat.atlas, *args.size)
        if args.camera_pos:
            from torchsss.render import Camera

            cam = Camera(tuple(args.camera_pos), cam.look_at_mm, cam.fov_deg, *args.size)
        opts = {"light_position_mm": args.pos, "intensity_w_sr": args.intensity,
                "camera": cam, "spp": args.spp}
        if args.to == "mitsuba":
            opts.update(voxel_mm=args.voxel_mm, light_radius_mm=args.light_radius_mm)
        with writing(args.out), staged_dir(args.out) as tmp:
            res = write_target(args.to, mat, tmp, **opts)
            if args.render:
                import numpy as np
                import torch

                from torchsss.interop.mitsuba import render_scene
                from torchsss.io.exr import write_exr

                img = render_scene(Path(tmp) / Path(res["scene"]).name, variant=variant,
                                   spp=args.spp)
                write_exr(Path(tmp) / f"{mat.name}_mitsuba.exr",
                          torch.from_numpy(img.astype(np.float32)), ["R", "G", "B"],
                          attrs={"units": "W mm^-2 sr^-1", "variant": variant,
                                 "spp": int(args.spp)})
                res["render"] = {"image": f"{mat.name}_mitsuba.exr", "variant": variant,
                                 "mean_radiance": img.mean(axis=(1, 2)).tolist()}
    except InteropError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.out)
    res["files"] = [str(out / Path(f).name) for f in res["files"]]
    res["scene"] = str(out / Path(res["scene"]).name)
    res.update(target=args.to, maps=info["maps_path"], maps_written=info["maps_written"],
               eta=mat.eta, source=mat.source)
    if args.json:
        print_json(res)
    else:
        extra = f"; wrote {info['maps_path']}" if info["maps_written"] else ""
        print(f"wrote {res['scene']} and {len(res['files']) - 1} more file(s) in {out} "
              f"({args.to}, units mm, eta {mat.eta:.4g}){extra}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "interop", help="write the fitted material as a Mitsuba 3, Blender or pbrt-v4 scene",
        description="Write the fitted sigma_a / sigma_s' maps [mm^-1] and eta of a model as a "
        "scene for another renderer (docs/interop.md): mitsuba (heterogeneous medium inside a "
        "dielectric, volpath, units mm), blender (Principled BSDF subsurface textures by the "
        "Christensen-Burley inversion + a bpy script) or pbrt (subsurface material with image "
        "textures, units mm). Only the physical prior is carried over, not the learned "
        "corrections. An export needs NAME.maps.exr beside it; --checkpoint writes it once.")
    p.add_argument("model", help="exported NAME.onnx (or NAME.json), or a fit checkpoint model.pt")
    p.add_argument("--to", required=True, help="target: mitsuba, blender or pbrt")
    p.add_argument("--out", required=True, help="output folder (absent or empty, or --overwrite)")
    p.add_argument("--checkpoint", help="the model.pt the export was made from (writes the "
                   "missing NAME.maps.exr beside the export)")
    p.add_argument("--pos", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="point light position [mm] (default: relight's)")
    p.add_argument("--intensity", type=float, nargs="+", default=[1.0],
                   help="point light intensity [W/sr], 1 or 3 values")
    p.add_argument("--light-radius-mm", type=float,
                   help="mitsuba: radius of the sphere light standing in for the point light")
    p.add_argument("--size", type=_size, default=(128, 128), help="image WxH [px]")
    p.add_argument("--camera-pos", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="camera position [mm] (default: relight's)")
    p.add_argument("--spp", type=int, default=256, help="samples per pixel in the scene")
    p.add_argument("--voxel-mm", type=float, help="mitsuba: medium voxel size [mm] "
                   "(default: the texel pitch)")
    p.add_argument("--variant", help="mitsuba: variant to check / render with "
                   "(default scalar_rgb)")
    p.add_argument("--render", action="store_true",
                   help="mitsuba: also render the scene (NAME_mitsuba.exr)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)

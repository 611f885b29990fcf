"""``torchsss simulate``: simulated laser impulses on an object -> an impulse dataset v1 folder."""

from __future__ import annotations

import argparse

from torchsss.cli._outputs import add_overwrite, replacing


def _floats(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated numbers, e.g. 635,532,476; got {text!r}"
        ) from None
    if not vals:
        raise argparse.ArgumentTypeError(f"must list at least one wavelength; got {text!r}")
    return vals


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate laser impulse responses (diffusion ground truth + HDR camera) into an "
             "impulse dataset folder",
        description=(
            "Voxelize OBJECT, fill it with the material field PRESET, shine IMPULSES laser hits "
            "per wavelength (blue noise over the visible surface), solve the diffusion equation "
            "(Robin boundary) for each, add HDR camera noise and write an impulse dataset v1 "
            "folder (manifest.json, mesh.ply, atlas.npz, impulses/*.exr, truth/, preview.png). "
            "Killed runs resume when started again with the same arguments. Units: mm, W."
        ),
    )
    p.add_argument("--object", default="sphere", metavar="NAME|MESH",
                   help="built-in shape (sphere, rounded_box, torus, thin_slab, plate) or a closed "
                        "mesh file in mm (default sphere)")
    p.add_argument("--material", default="marble-veined", metavar="PRESET",
                   help="material field preset (default marble-veined); 'list' prints them")
    p.add_argument("--impulses", type=int, default=64, metavar="N",
                   help="laser hits per wavelength (default 64)")
    p.add_argument("--out", metavar="DIR", help="dataset folder (created, or resumed when it "
                   "holds the same simulation; --overwrite starts it afresh)")
    p.add_argument("--seed", type=int, default=0, help="seed of field, hits and noise (default 0)")
    p.add_argument("--size-mm", type=float, default=30.0,
                   help="largest extent of a built-in object [mm] (default 30)")
    p.add_argument("--faces", type=int, default=5000,
                   help="triangle count of a built-in object (default 5000)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply a mesh file's coordinates by this to get mm (default 1)")
    p.add_argument("--voxel-mm", type=float, default=0.5,
                   help="diffusion grid pitch [mm] (default 0.5)")
    p.add_argument("--texels-per-mm", type=float, default=1.0,
                   help="atlas texel density (default 1)")
    p.add_argument("--wavelengths", type=_floats, default=[635.0, 532.0, 476.0],
                   metavar="NM,NM,...", help="channels in nm (default 635,532,476)")
    p.add_argument("--flux-w", type=float, default=1e-3,
                   help="flux entering per impulse [W] (default 1e-3)")
    p.add_argument("--full-well", type=float, default=1e6,
                   help="HDR camera electrons at saturation (default 1e6)")
    p.add_argument("--dynamic-range", type=float, default=1e6,
                   help="saturation / noise floor (default 1e6)")
    p.add_argument("--headroom", type=float, default=1.25,
                   help="saturation as a multiple of each impulse's brightest texel "
                        "(default 1.25)")
    p.add_argument("--near-field", choices=["analytic", "voxel"], default="analytic",
                   help="analytic (default): the hit resolved exactly (Robin half-space "
                        "solution plus a voxel-solved remainder, texels as footprint means); "
                        "voxel: the plain voxel solve")
    p.add_argument("--workers", type=int, default=1,
                   help="wavelengths solved in parallel processes (default 1)")
    p.add_argument("--no-preview", action="store_true", help="skip preview.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchsss.cli import CLIError, print_json
    from torchsss.simulate import HDRCamera, preset_names, simulate_dataset

    if args.material == "list":
        names = preset_names()
        if args.json:
            print_json(names)
        else:
            print("\n".join(names))
        return 0
    if not args.out:
        raise CLIError("--out DIR is required")
    if args.workers < 1:
        raise CLIError(f"--workers must be >= 1; got {args.workers}")
    cam = HDRCamera(full_well_e=args.full_well, dynamic_range=args.dynamic_range,
                    headroom=args.headroom)
    try:
        with replacing(args.overwrite, args.out):
            summary = _simulate(args, cam, simulate_dataset)
    except ValueError as exc:
        if "out_dir must be empty" in str(exc):  # name the way out the CLI offers
            raise CLIError(f"{exc}; pass --overwrite to start afresh") from None
        raise
    if args.json:
        print_json(summary)
    else:
        H, W = summary["texture_size"]
        t = summary["timings"]
        print(f"dataset: {summary['root']}: {summary['impulses']} impulses "
              f"({summary['written']} written now), texture {H}x{W} "
              f"({summary['valid_texels']} valid, {summary['visible_texels']} visible), "
              f"{summary['voxels']} voxels, {t['total_s']:.1f} s")
    return 0


def _simulate(args, cam, simulate_dataset):
    return simulate_dataset(
        args.out, object=args.object, material=args.material, impulses=args.impulses,
        seed=args.seed, size_mm=args.size_mm, n_faces=args.faces, mesh_scale=args.scale,
        voxel_mm=args.voxel_mm, texels_per_mm=args.texels_per_mm,
        wavelengths_nm=args.wavelengths, flux_w=args.flux_w, camera=cam,
        preview=not args.no_preview, progress=not args.quiet, workers=args.workers,
        near_field=args.near_field,
    )

"""``torchsss resample``: a rig capture session -> an impulse dataset v1 (docs/capture.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchsss.cli import CLIError
from torchsss.cli._outputs import add_overwrite, replacing, writing


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "resample",
        help="turn a rig capture session into an impulse dataset (HDR merge, laser hits, "
             "texels, fusion)",
        description=(
            "Resample the exposure brackets of a rig capture SESSION into the texture atlas of "
            "the object's MESH: per bracket an HDR merge (dark frames subtracted, noise sigma "
            "per pixel), the laser hit (the calibrated galvo ray on the mesh, checked against "
            "the spot in the image), the texel values (footprints projected into the image and "
            "integrated) in W mm^-2 with the radiometry, the flux entering (laser power x "
            "Fresnel transmittance at the incidence angle); hits in one texel fused by inverse "
            "variance. Writes an impulse dataset v1 folder (manifest.json, mesh.ply, atlas.npz, "
            "impulses/*.exr, resample.json). A killed run started again with the same inputs "
            "continues; a finished dataset is refused unless --overwrite. Skipped brackets are "
            "counted by reason."
        ),
    )
    p.add_argument("session", metavar="SESSION", help="the rig capture session folder")
    p.add_argument("--calibration", required=True, metavar="CALIBRATION.json",
                   help="the rig's calibration (torchsss calibrate)")
    p.add_argument("--mesh", required=True, metavar="MESH",
                   help="the object's mesh (mm, the frame of the calibration's mesh pose)")
    p.add_argument("--atlas", required=True, metavar="ATLAS.npz",
                   help="the mesh's texture atlas (torchsss atlas MESH --out ATLAS.npz)")
    p.add_argument("--radiometry", required=True, metavar="RADIOMETRY.json",
                   help="sensor noise, camera scale and laser power per wavelength "
                        "(docs/capture.md)")
    p.add_argument("--out", required=True, metavar="DATASET", help="the dataset folder to write")
    p.add_argument("--eta", type=float, default=1.4,
                   help="the object's refractive index for the entry Fresnel term (default 1.4)")
    p.add_argument("--supersample", type=int, default=8, metavar="S",
                   help="rays per pixel side for the texel footprints (default 8)")
    p.add_argument("--max-view-deg", type=float, default=80.0,
                   help="texels seen more obliquely are left out (default 80)")
    p.add_argument("--max-incidence-deg", type=float, default=75.0,
                   help="laser hits more oblique than this are dropped (default 75)")
    p.add_argument("--spot-tolerance-px", type=float, default=0.0,
                   help="largest distance between the spot and the hit's projection [px] "
                        "(default 0: 1.5 px + the hit texel's width)")
    p.add_argument("--allow-other-session", action="store_true",
                   help="accept a calibration made from another session's frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchsss.capture.resample import RESAMPLE_FILE, ResampleOptions, resample_session
    from torchsss.cli import print_json

    out = Path(args.out)
    if (out / "manifest.json").exists() and not args.overwrite:
        raise CLIError(f"--out {str(out)!r} holds a finished dataset; pass --overwrite to replace "
                       "it")
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {str(out)!r} is a file, not a dataset folder")
    for flag, path in (("SESSION", args.session), ("--calibration", args.calibration),
                       ("--mesh", args.mesh), ("--atlas", args.atlas),
                       ("--radiometry", args.radiometry)):
        if not Path(path).exists():
            raise CLIError(f"{flag} {str(path)!r} does not exist")
    opt = ResampleOptions(eta=args.eta, supersample=args.supersample,
                          max_view_deg=args.max_view_deg,
                          max_incidence_deg=args.max_incidence_deg,
                          spot_tolerance_px=args.spot_tolerance_px,
                          allow_other_session=args.allow_other_session)
    resuming = (out / RESAMPLE_FILE).is_file() and not args.overwrite
    if resuming and not args.json:
        print(f"[resample] continuing the unfinished resampling in {out}", file=sys.stderr)
    log = None if args.json else (lambda line: print(f"[resample] {line}", file=sys.stderr))
    with replacing(args.overwrite and out.exists(), out), writing(out):
        summary = resample_session(args.session, args.calibration, args.mesh, args.atlas,
                                   args.radiometry, out, options=opt,
                                   progress=not (args.quiet or args.json), log=log)
    if args.json:
        print_json(summary)
        return 0
    fps = summary.get("frames_per_s")
    print(f"resampled {summary['brackets_used']} of {summary['brackets']} brackets into "
          f"{summary['impulses']} impulses ({summary['fused_impulses']} fused from several "
          f"views)" + (f", {fps:.1f} frames/s" if fps else ""))
    for reason, n in sorted(summary["skipped"].items(), key=lambda kv: -kv[1]):
        first = summary["skipped_detail"][reason][0]
        print(f"  skipped {n} bracket{'s' if n != 1 else ''}: {reason} (first: "
              f"{first['angle_deg']:g} deg, {first['wavelength_nm']} nm, galvo "
              f"{tuple(first['point'])}{': ' + first['detail'] if first['detail'] else ''})")
    for what in ("missing", "unreadable"):
        if summary.get(f"frames_{what}"):
            print(f"  {summary[f'frames_{what}']} frames {what} (their brackets merged from the "
                  "other exposures, or skipped when none was left; darks: the bracket falls back "
                  "to radiometry.json's dark level)")
    if summary.get("hit_texel_unmeasured"):
        print(f"  {summary['hit_texel_unmeasured']} views left their hit texel unmeasured "
              "(clipped in every exposure)")
    print(f"wrote {out}")
    return 0

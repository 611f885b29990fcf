"""``torchsss calibrate``: camera, turntable axis and galvo projector from ChArUco board frames,
written as one ``calibration.json`` (docs/capture.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchsss.cli import CLIError
from torchsss.cli._outputs import add_overwrite, refuse_existing, writing


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the rig (camera, turntable axis, galvo projector) from board frames",
        description=(
            "Calibrate the rig from frames of a ChArUco board: camera intrinsics and distortion "
            "(the 'intrinsics' frames), the turntable axis (the board lying on the table at "
            "several readings) and the galvo projector's ray model (laser spots on the board at "
            "two or more poses). FRAMES is a folder holding frames.json (which frame is which, "
            "with the table readings and galvo steps; docs/capture.md), that frames.json, or a "
            "rig session whose calibration/ folder holds them. Writes one versioned "
            "calibration.json (lengths mm, angles rad) and prints the fit's figures."
        ),
    )
    p.add_argument("frames", metavar="FRAMES_DIR_OR_SESSION",
                   help="folder with frames.json, the frames.json file, or a rig session")
    p.add_argument("--out", required=True, metavar="CALIBRATION.json", help="output file")
    p.add_argument("--board", metavar="SPEC", default=None,
                   help="the board, overriding frames.json's: SXxSY:SQUARE_MM:MARKER_MM[:DICT]"
                   "[:margin=MM][:legacy], e.g. 9x7:10:7.5:DICT_5X5_100:margin=5")
    p.add_argument("--mesh-pose", metavar="FILE|16 NUMBERS", default=None,
                   help="the object's mesh pose on the table, T_turntable_from_mesh (4x4, mm): a "
                   "JSON file holding the matrix (or {\"T_turntable_from_mesh\": ...}), or 16 "
                   "numbers row-major separated by commas; default frames.json's object, else "
                   "the identity (mesh coordinates are turntable coordinates)")
    p.add_argument("--galvo-degree", type=int, default=3, metavar="N",
                   help="degree of each galvo axis's angle polynomial (default 3)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)


def _mesh_pose(text: str):
    from torchsss.capture.frames import check_mesh_pose

    path = Path(text)
    if path.is_file():
        try:
            v = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CLIError(f"--mesh-pose {text!r}: not a JSON file ({exc})") from None
        if isinstance(v, dict):
            if "T_turntable_from_mesh" not in v:
                raise CLIError(f"--mesh-pose {text!r}: an object must hold "
                               f"T_turntable_from_mesh")
            v = v["T_turntable_from_mesh"]
        return check_mesh_pose(v, f"--mesh-pose {text!r}")
    try:
        nums = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise CLIError(f"--mesh-pose must be a JSON file or 16 numbers; got {text!r} (no such "
                       f"file, and not numbers)") from None
    if len(nums) != 16:
        raise CLIError(f"--mesh-pose must be 16 numbers (4x4, row-major); got {len(nums)}")
    return check_mesh_pose(nums, "--mesh-pose")


def run(args: argparse.Namespace) -> int:
    from torchsss.capture.board import BoardSpec
    from torchsss.capture.calibfile import write_calibration
    from torchsss.capture.calibrate import calibrate_folder
    from torchsss.capture.frames import read_frames_manifest
    from torchsss.cli import print_json

    refuse_existing(args, ("--out", args.out))
    board = BoardSpec.parse(args.board) if args.board else None
    mesh_pose = _mesh_pose(args.mesh_pose) if args.mesh_pose else None
    manifest = read_frames_manifest(args.frames, board)
    log = None if args.json else (lambda line: print(f"[calibrate] {line}", file=sys.stderr))
    calib, summary = calibrate_folder(manifest, mesh_pose=mesh_pose, degree=args.galvo_degree,
                                      log=log)
    with writing(args.out):
        write_calibration(args.out, calib)
    summary = {"out": args.out, **summary, "mesh_pose_source": calib.mesh_pose_source}
    if args.json:
        print_json(summary)
    else:
        cam = calib.camera
        print(f"camera {cam.image_size[0]}x{cam.image_size[1]}: fx {cam.fx:.3f} fy {cam.fy:.3f} "
              f"cx {cam.cx:.3f} cy {cam.cy:.3f} px, dist {[round(float(v), 5) for v in cam.dist]}, "
              f"reprojection {summary['reprojection_px']:.3f} px")
        a = calib.turntable.axis_direction
        print(f"turntable axis {[round(float(v), 5) for v in a]} through "
              f"{[round(float(v), 2) for v in calib.turntable.axis_point_mm]} mm (std "
              f"{summary['axis_std_deg']:.3f} deg), reprojection "
              f"{summary['turntable_reprojection_px']:.3f} px")
        print(f"projector: {summary['spots_used']} spots, residual "
              f"{summary['galvo_residual_mm']:.4f} mm rms, {summary['galvo_residual_max_mm']:.4f}"
              f" mm max" + (f"; dropped {summary['spots_dropped']}" if summary['spots_dropped']
                           else ""))
        for what in ("intrinsics", "turntable"):
            for name, why in summary[f"{what}_rejected"].items():
                print(f"  {what} frame {name} left out: {why}")
        print(f"mesh pose: {calib.mesh_pose_source}" + (" (identity: mesh coordinates are "
                                                        "turntable coordinates)"
                                                        if calib.mesh_pose_source == "default"
                                                        else ""))
        print(f"wrote {args.out}")
    return 0

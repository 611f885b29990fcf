"""``torchsss export``: a fitted checkpoint -> NAME.onnx + NAME.json, verified in onnxruntime."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from torchsss.cli import CLIError, print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, writing


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".onnx":
        raise CLIError(f"--out must end in .onnx; got {args.out!r}")
    outputs = [("--out", out), ("--out", out.with_suffix(".json"))]
    if args.copy_assets:
        outputs += [("--copy-assets", p) for p in sorted(out.parent.glob(f"{out.stem}.mesh.*"))]
        outputs.append(("--copy-assets", out.with_name(f"{out.stem}.atlas.npz")))
    refuse_existing(args, *outputs)
    t0 = time.perf_counter()
    from torchsss.deploy import export_checkpoint

    with writing(out):
        res = export_checkpoint(args.checkpoint, out, mesh=args.mesh, atlas=args.atlas,
                                tol=args.tol, opset=args.opset, fold=not args.no_fold,
                                copy_assets=args.copy_assets,
                                log=None if args.quiet else (lambda s: print(s, file=sys.stderr)))
    meta = res.sidecar
    if args.json:
        print_json({"onnx": str(res.onnx_path), "sidecar": str(res.sidecar_path), **meta})
    else:
        print(f"wrote {res.onnx_path} ({meta['onnx_bytes'] / 1e6:.1f} MB) and "
              f"{res.sidecar_path}: parity max_rel_err {meta['parity']['max_rel_err']:.2e} "
              f"(tolerance {meta['parity']['tolerance']:g}) in {time.perf_counter() - t0:.1f} s")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "export", help="export a fitted model to ONNX (+ JSON sidecar), verified in onnxruntime",
        description="Export the HierarchicalTransfer of a `torchsss fit` checkpoint to "
        "NAME.onnx (input E (batch, C, H, W) flux entering per texel [W], output B, exitant "
        "radiant exitance per texel [W mm^-2]; dynamic batch axis; opset >= 17; one file) and "
        "the sidecar NAME.json. onnxruntime is checked against torch on random and impulse "
        "inputs first; if they differ by more than --tol nothing is written. An existing "
        "NAME.onnx or NAME.json is refused unless --overwrite; a failed export (parity, full "
        "disk, Ctrl-C) leaves the previous files as they were.")
    p.add_argument("checkpoint", help="model.pt written by torchsss fit")
    p.add_argument("--out", required=True, help="NAME.onnx to write")
    p.add_argument("--mesh", help="mesh file to hash (default: the one the checkpoint names)")
    p.add_argument("--atlas", help="atlas.npz (default: the one the checkpoint names)")
    p.add_argument("--copy-assets", action="store_true",
                   help="copy the mesh and atlas next to the model (NAME.mesh.*, NAME.atlas.npz)")
    p.add_argument("--tol", type=float, help="largest allowed parity error (default 1e-5)")
    p.add_argument("--opset", type=int, help="ONNX opset (default 18; >= 17)")
    p.add_argument("--no-fold", action="store_true",
                   help="keep the parameter-only subgraph instead of folding it once")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true", help="print the sidecar as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)

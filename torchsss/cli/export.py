"""``torchsss export``: a fitted checkpoint -> NAME.onnx + NAME.json, verified in onnxruntime."""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

from torchsss.cli import CLIError, print_json


def export_checkpoint(ckpt_path, out, *, mesh=None, atlas=None, tol=None, opset=None,
                      fold: bool = True, copy_assets: bool = False, log=None):
    """Export the model of a ``torchsss fit`` checkpoint; returns the ``ExportResult``.

    The mesh and atlas default to the ones the checkpoint names (``ckpt["data"]``); with
    ``copy_assets`` they are copied next to the model as ``NAME.mesh<ext>`` and
    ``NAME.atlas.npz`` so the folder is self-contained.
    """
    from torchsss import deploy as X
    from torchsss.fit import model_from_checkpoint, read_checkpoint

    say = log or (lambda s: None)
    ckpt = read_checkpoint(ckpt_path)
    model = model_from_checkpoint(ckpt).eval()
    data = ckpt.get("data") or {}
    root = Path(data["root"]) if data.get("root") else None
    if mesh is None and root is not None and data.get("mesh"):
        mesh = root / data["mesh"]
    if atlas is None and root is not None and data.get("atlas"):
        atlas = root / data["atlas"]
    mesh = Path(mesh) if mesh is not None and Path(mesh).is_file() else None
    atlas = Path(atlas) if atlas is not None and Path(atlas).is_file() else None
    out = Path(out)
    if copy_assets:
        out.parent.mkdir(parents=True, exist_ok=True)
        if mesh is not None:
            dst = out.with_name(f"{out.stem}.mesh{mesh.suffix}")
            shutil.copyfile(mesh, dst)
            mesh = dst
        if atlas is not None:
            dst = out.with_name(f"{out.stem}.atlas.npz")
            shutil.copyfile(atlas, dst)
            atlas = dst
    say(f"exporting {ckpt_path} ({model.channels} channels, {model.texture_size[0]}x"
        f"{model.texture_size[1]} texels)")
    kw = {}
    if tol is not None:
        kw["tol"] = tol
    if opset is not None:
        kw["opset"] = opset
    return X.export_onnx(model, out, mesh=mesh, atlas=atlas,
                         wavelengths_nm=data.get("wavelengths_nm"), fold=fold,
                         metadata={"checkpoint": Path(ckpt_path).name,
                                   "checkpoint_step": int(ckpt.get("step", 0)),
                                   "fit_data_manifest_sha256": data.get("manifest_sha256")},
                         **kw)


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".onnx":
        raise CLIError(f"--out must end in .onnx; got {args.out!r}")
    t0 = time.perf_counter()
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
        "inputs first; if they differ by more than --tol nothing is written.")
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
    p.set_defaults(func=run)

"""Export the model of a ``torchsss fit`` checkpoint: ``model.pt`` -> ``NAME.onnx`` + ``NAME.json``.

The one place that joins the fit's checkpoint (its model, the mesh and atlas it names, its
provenance) with :func:`torchsss.deploy.onnx.export_onnx`. ``torchsss export`` (the CLI) and
``torchsss.demo`` both call :func:`export_checkpoint`.

Imports ``torchsss.fit`` (checkpoint reading; on call, so a renderer that imports
``torchsss.deploy`` does not load the fit) and the deploy modules; never ``torchsss.render``,
``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from torchsss.deploy.onnx import ExportResult, export_onnx

__all__ = ["export_checkpoint"]


def export_checkpoint(ckpt_path, out, *, mesh=None, atlas=None, tol=None, opset=None,
                      fold: bool = True, copy_assets: bool = False, log=None) -> ExportResult:
    """Export the model of a ``torchsss fit`` checkpoint; returns the ``ExportResult``.

    The mesh and atlas default to the ones the checkpoint names (``ckpt["data"]``); with
    ``copy_assets`` they are copied next to the model as ``NAME.mesh<ext>`` and
    ``NAME.atlas.npz`` so the folder is self-contained.

    Args:
        ckpt_path: ``model.pt`` written by ``torchsss fit``.
        out: ``.../NAME.onnx`` to write (the sidecar is ``.../NAME.json``).
        mesh, atlas: override the mesh / ``atlas.npz`` the checkpoint names (a path that is not
            an existing file is dropped).
        tol, opset: passed to :func:`~torchsss.deploy.onnx.export_onnx` (``None``: its
            defaults).
        fold: passed to ``export_onnx``.
        copy_assets: copy the mesh and atlas next to the model.
        log: optional callable ``(str)`` told what is being exported.
    """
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
    copied = []  # assets this call created (none there before): removed if the export fails
    try:
        if copy_assets:
            out.parent.mkdir(parents=True, exist_ok=True)
            if mesh is not None:
                mesh = _copy_atomic(mesh, out.with_name(f"{out.stem}.mesh{mesh.suffix}"), copied)
            if atlas is not None:
                atlas = _copy_atomic(atlas, out.with_name(f"{out.stem}.atlas.npz"), copied)
        return _export(model, ckpt, ckpt_path, out, mesh, atlas, data, tol, opset, fold, say)
    except BaseException:
        for p in copied:
            p.unlink(missing_ok=True)
        raise


def _copy_atomic(src: Path, dst: Path, copied: list) -> Path:
    """Copy ``src`` to ``dst`` through a temporary file (a full disk leaves no partial copy)."""
    from torchsss.io.files import atomic_path

    if dst.resolve() == src.resolve():
        return dst
    new = not dst.exists()
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    if new:
        copied.append(dst)
    return dst


def _export(model, ckpt, ckpt_path, out, mesh, atlas, data, tol, opset, fold, say):
    say(f"exporting {ckpt_path} ({model.channels} channels, {model.texture_size[0]}x"
        f"{model.texture_size[1]} texels)")
    kw = {}
    if tol is not None:
        kw["tol"] = tol
    if opset is not None:
        kw["opset"] = opset
    return export_onnx(model, out, mesh=mesh, atlas=atlas,
                       wavelengths_nm=data.get("wavelengths_nm"), fold=fold,
                       metadata={"checkpoint": Path(ckpt_path).name,
                                 "prior": _prior_description(ckpt),
                                 "checkpoint_step": int(ckpt.get("step", 0)),
                                 "fit_data_manifest_sha256": data.get("manifest_sha256")},
                       **kw)


def _prior_description(ckpt) -> dict:
    """Which physical prior made the model: ``local`` (a profile evaluated with the coefficients
    of a path's two ends) or ``diffusion`` (the far throughput from the solves of a fitted
    volume), with the profile and, for the volume, its voxels and reference medium."""
    m = (ckpt.get("config") or {}).get("model") or {}
    out = {"kind": m.get("prior", "local"), "profile": m.get("profile")}
    vol = (ckpt.get("history") or {}).get("volume")
    if out["kind"] == "diffusion" and vol:
        out.update({k: vol.get(k) for k in ("voxels", "voxel_mm", "reference", "eta", "file")})
    return out

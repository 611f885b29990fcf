"""Ship a transfer model out of torch: ONNX export that verifies itself in onnxruntime.

The exported graph follows the transfer model contract (NOTES.md): input ``E`` ``(B, C, H, W)``
float32, the flux entering per texel [W] (after the entry Fresnel term), output ``B`` of the same
shape, the exitant radiant exitance per texel [W mm^-2]; the batch axis is dynamic.

:func:`export_onnx` exports with the dynamo exporter (``torch.export``), opset 18 by default, the
weights inside the ``.onnx`` (``external_data=False``: one file), rewrites the graph
(:mod:`torchsss.deploy.graph_passes`), then runs it in onnxruntime against eager torch on random
inputs and on unit impulses. Only when the error is within tolerance are ``NAME.onnx`` and
``NAME.json`` (:mod:`torchsss.deploy.sidecar`) renamed into place; otherwise :class:`ParityError`
is raised and nothing is written under the final names.

Relative error measure (:func:`relative_error`): for every test input ``b`` and channel ``c``
the largest absolute difference over the texels, divided by the peak magnitude of the torch output
on that plane, ``max_hw |y_ort - y_torch| / max_hw |y_torch|``; where a plane is all zero the
peak of the whole sample is used (and 1 where that is zero too). The figure reported as
``max_rel_err`` is the largest over all inputs and channels. Normalizing by the plane's peak, not
per texel, keeps the measure meaningful for impulse responses that fall to (near) zero far from
the hit, where a per-texel ratio would be dominated by float32 round-off of tiny values. The
relative L2 error ``||y_ort - y_torch||_2 / ||y_torch||_2`` over everything is reported too.

Imports torch, numpy, onnx, onnxruntime, ``torchsss._checks``, ``torchsss.io.files``,
``torchsss.model`` (to recognise a ``HierarchicalTransfer``) and the other deploy modules; any
other module following the contract is read through its attributes (``texture_size``,
``channels``, ``mask``, ``eta``). Never ``torchsss.fit``, ``torchsss.render``, ``torchsss.demo``
or ``torchsss.cli``.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import io
import logging
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.deploy.frozen import FrozenTransfer
from torchsss.deploy.graph_passes import bypass_batch_expand, fold_constants, narrow_indices
from torchsss.deploy.runtime import ort_session, run_onnx
from torchsss.deploy.sidecar import SIDECAR_FORMAT, SIDECAR_VERSION, UNITS, validate_sidecar
from torchsss.io.files import disk_full_cause, sha256_file, write_json
from torchsss.model import HierarchicalTransfer

__all__ = [
    "ExportError",
    "ParityError",
    "ExportResult",
    "export_onnx",
    "relative_error",
    "parity_inputs",
]

INPUT_NAME = "E"
OUTPUT_NAME = "B"
DEFAULT_OPSET = 18
DEFAULT_TOL = 1e-5




class ExportError(TorchSSSValueError):
    """The model could not be exported (the message names the step and the cause)."""


class ParityError(ExportError):
    """onnxruntime disagrees with torch beyond the tolerance; nothing was written."""


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_onnx` wrote.

    Attributes:
        onnx_path: the final ``NAME.onnx``.
        sidecar_path: the final ``NAME.json``.
        sidecar: the sidecar's contents (a dict, as written).
    """

    onnx_path: Path
    sidecar_path: Path
    sidecar: dict

    @property
    def max_rel_err(self) -> float:
        return float(self.sidecar["parity"]["max_rel_err"])


# ---------------------------------------------------------------------------------------------
# parity


def relative_error(y, y_ref) -> tuple[float, float]:
    """Peak-normalized max error and relative L2 error of ``y`` against ``y_ref``.

    Args:
        y, y_ref: ``(B, C, H, W)`` arrays or tensors (any float dtype; compared in float64).

    Returns:
        ``(max_rel_err, rel_l2)``: ``max_{b,c} max_hw |y - y_ref| / peak_{b,c}`` with ``peak_{b,c}
        = max_hw |y_ref[b, c]|`` (the sample's peak over all channels where that plane is zero, 1
        where the sample is zero), and ``||y - y_ref||_2 / ||y_ref||_2`` (the absolute L2 norm
        of the difference when ``y_ref`` is all zero). Non-finite values give ``inf``.
    """
    a = np.asarray(y.detach().cpu() if isinstance(y, torch.Tensor) else y, dtype=np.float64)
    r = np.asarray(y_ref.detach().cpu() if isinstance(y_ref, torch.Tensor) else y_ref,
                   dtype=np.float64)
    if a.shape != r.shape or a.ndim != 4:
        raise TorchSSSValueError(f"relative_error(): y and y_ref must both have shape "
                                 f"(B, C, H, W); got {a.shape} and {r.shape}")
    if not (np.isfinite(a).all() and np.isfinite(r).all()):
        return float("inf"), float("inf")
    d = np.abs(a - r)
    peak = np.abs(r).max(axis=(2, 3))  # (B, C)
    sample_peak = peak.max(axis=1, keepdims=True)
    sample_peak = np.where(sample_peak > 0, sample_peak, 1.0)
    peak = np.where(peak > 0, peak, sample_peak)
    max_rel = float((d.max(axis=(2, 3)) / peak).max()) if d.size else 0.0
    nr = float(np.linalg.norm(r))
    rel_l2 = float(np.linalg.norm(d)) / (nr if nr > 0 else 1.0)
    return max_rel, rel_l2


def parity_inputs(shape, *, mask=None, n_random: int = 3, n_impulses: int = 8,
                  seed: int = 0) -> dict[str, torch.Tensor]:
    """The test inputs used to verify an export.

    Args:
        shape: ``(C, H, W)`` of one texture.
        mask: optional ``(H, W)`` bool of valid texels; random inputs are zero outside it and
            impulses hit only valid texels.
        n_random: batch size of uniform [0, 1) random flux textures.
        n_impulses: batch size of unit impulses (1 W at one texel of one channel; channels
            cycle, texels drawn at random without replacement).
        seed: RNG seed (the inputs are reproducible).

    Returns:
        ``{"random": (n_random, C, H, W), "impulse": (n_impulses, C, H, W)}`` float32 tensors.
    """
    C, H, W = (int(s) for s in shape)
    g = torch.Generator().manual_seed(seed)
    m = (torch.ones(H, W, dtype=torch.bool) if mask is None
         else torch.as_tensor(np.asarray(mask), dtype=torch.bool))
    if m.shape != (H, W):
        raise TorchSSSValueError(f"parity_inputs(): mask must have shape ({H}, {W}); got "
                                 f"{tuple(m.shape)}")
    valid = torch.nonzero(m.reshape(-1)).reshape(-1)
    if len(valid) == 0:
        raise TorchSSSValueError("parity_inputs(): mask must have at least one valid texel; "
                                 "got none")
    out = {}
    if n_random > 0:
        out["random"] = torch.rand(n_random, C, H, W, generator=g) * m
    if n_impulses > 0:
        pick = valid[torch.randperm(len(valid), generator=g)[:n_impulses]]
        if len(pick) < n_impulses:
            pick = pick.repeat((n_impulses + len(pick) - 1) // len(pick))[:n_impulses]
        imp = torch.zeros(n_impulses, C, H * W)
        imp[torch.arange(n_impulses), torch.arange(n_impulses) % C, pick] = 1.0
        out["impulse"] = imp.view(n_impulses, C, H, W)
    return out



# ---------------------------------------------------------------------------------------------
# export


def _model_attr(model, *names):
    for n in names:
        v = getattr(model, n, None)
        if v is not None:
            return v
    return None


def _model_mask(model, H: int, W: int):
    """The model's valid-texel mask, from a ``mask`` (H, W) or a ``valid_index`` (flat indices)."""
    mask = _model_attr(model, "mask")
    if isinstance(mask, torch.Tensor) and tuple(mask.shape) == (H, W):
        return mask.detach().cpu().bool()
    vi = _model_attr(model, "valid_index")
    if isinstance(vi, torch.Tensor) and vi.ndim == 1 and len(vi):
        m = torch.zeros(H * W, dtype=torch.bool)
        m[vi.detach().cpu().long()] = True
        return m.view(H, W)
    return None


def _model_eta(model) -> float | None:
    """The model's (fitted) index of refraction, from ``eta`` or ``prior.eta``, if it has one."""
    for obj in (model, getattr(model, "prior", None)):
        v = getattr(obj, "eta", None) if obj is not None else None
        if callable(v) and not isinstance(v, torch.Tensor):
            try:
                with torch.no_grad():
                    v = v()
            except TypeError:
                continue
        if isinstance(v, torch.Tensor) and v.numel() == 1:
            return float(v.detach())
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    return None


def _resolve_shape(model, example_input, texture_size, channels) -> tuple[int, int, int]:
    fn = "export_onnx"
    if example_input is not None:
        if not isinstance(example_input, torch.Tensor) or example_input.ndim != 4:
            raise ExportError(f"{fn}(): example_input must be a (B, C, H, W) tensor; got "
                              f"{getattr(example_input, 'shape', type(example_input).__name__)}")
        return tuple(int(s) for s in example_input.shape[1:])
    if texture_size is None:
        texture_size = _model_attr(model, "texture_size")
    if channels is None:
        channels = _model_attr(model, "channels", "n_channels", "C")
    if texture_size is None or channels is None:
        raise ExportError(f"{fn}(): example_input, or texture_size and channels, must be given "
                          f"(the model has no texture_size/channels attributes); got "
                          f"texture_size={texture_size!r}, channels={channels!r}")
    H, W = (int(v) for v in texture_size)
    return int(channels), H, W


# the dynamo exporter's op registry logs one warning per torchvision op when torchvision (which
# torchsss does not use) is not installed; only those records are dropped
_REGISTRY_LOGGER = "torch.onnx._internal.exporter._registration"


def _no_torchvision_notice(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith("torchvision is not installed")


def _export_graph(model, x, path: str, opset: int, exporter: str,
                  external: bool = False) -> list[str]:
    """Run the exporter; returns the warnings it raised (as text).

    A full disk while the exporter writes ``path`` is re-raised as ``OSError(ENOSPC, ..., path)``
    (the exporter reports it as a conversion failure otherwise)."""
    log = io.StringIO()
    reg_log = logging.getLogger(_REGISTRY_LOGGER)
    reg_log.addFilter(_no_torchvision_notice)
    try:
        return _run_exporter(model, x, path, opset, exporter, log, external)
    finally:
        reg_log.removeFilter(_no_torchvision_notice)


def _run_exporter(model, x, path: str, opset: int, exporter: str, log,
                  external: bool = False) -> list[str]:
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(log):
        warnings.simplefilter("always")
        try:
            if exporter == "dynamo":
                batch = torch.export.Dim("batch")
                torch.onnx.export(model, (x,), path, dynamo=True, external_data=external,
                                  opset_version=opset, input_names=[INPUT_NAME],
                                  output_names=[OUTPUT_NAME], dynamic_shapes=({0: batch},),
                                  verbose=False)
            else:
                torch.onnx.export(model, (x,), path, dynamo=False, opset_version=opset,
                                  input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                  dynamic_axes={INPUT_NAME: {0: "batch"},
                                                OUTPUT_NAME: {0: "batch"}})
        except Exception as exc:
            full = disk_full_cause(exc)
            if full is not None:
                raise OSError(full.errno, full.strerror or os.strerror(full.errno),
                              path) from exc
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            cause = exc.__cause__
            detail = f" (cause: {type(cause).__name__}: {str(cause).splitlines()[0][:300]})" \
                if cause is not None and str(cause) else ""
            raise ExportError(
                f"export_onnx(): the model must be exportable by torch.export ({exporter} "
                f"exporter); it failed: {first[:300]}{detail}. Data-dependent control flow "
                f"(Python if/for on tensor values), torch.sparse and index_add in forward are "
                f"the usual causes") from exc
    return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


# protobuf cannot serialize a message past 2 GiB: a model whose weights come near it keeps them
# in one side file ``NAME.onnx.data`` (ONNX external data; onnxruntime reads it from the
# model's folder); the margin covers the graph itself and the int32 rewrite's transients
EXTERNAL_DATA_BYTES = 1_800_000_000


def data_file_name(name: str) -> str:
    """The external-data file of the model file ``name`` (``NAME.onnx.data``)."""
    return f"{name}.data"


def _weight_bytes(module: torch.nn.Module) -> int:
    """Bytes of a module's parameters and buffers (what the exported initializers hold)."""
    seen, total = set(), 0
    for t in list(module.parameters()) + list(module.buffers()):
        if id(t) not in seen:
            seen.add(id(t))
            total += t.numel() * t.element_size()
    return total


def _save_proto(proto, path: Path, external: bool) -> None:
    import onnx

    if not external:
        onnx.save(proto, str(path))
        return
    data = path.parent / data_file_name(path.name)
    if data.exists():
        data.unlink()  # onnx appends to an existing data file
    onnx.save(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
              location=data.name, size_threshold=1024)


def _load_proto(path: Path):
    import onnx

    return onnx.load(str(path))  # external data (if any) is read from the model's folder


def _check_files(tmpdir: Path, name: str, external: bool) -> None:
    """The export is ``name`` alone (weights inline) or, for a model past protobuf's limit,
    ``name`` and its one data file ``NAME.onnx.data``; the ONNX checker passes."""
    import onnx
    from onnx.external_data_helper import uses_external_data

    allowed = {name, data_file_name(name)} if external else {name}
    extra = sorted(p.name for p in tmpdir.iterdir() if p.name not in allowed)
    if extra:
        what = "one .onnx file and its data file" if external else "one self-contained .onnx file"
        raise ExportError(f"export_onnx(): the export must be {what}; the exporter also wrote "
                          f"{extra}")
    m = onnx.load(str(tmpdir / name), load_external_data=False)
    ext = [t for t in m.graph.initializer if uses_external_data(t)]
    if ext and not external:
        raise ExportError(f"export_onnx(): the export must hold its weights inline; "
                          f"{len(ext)} initializers reference external data "
                          f"({[t.name for t in ext[:3]]})")
    locations = {e.value for t in ext for e in t.external_data if e.key == "location"}
    if locations - {data_file_name(name)}:
        raise ExportError(f"export_onnx(): external data must live in "
                          f"{data_file_name(name)!r}; the model names {sorted(locations)}")
    onnx.checker.check_model(str(tmpdir / name))


def _release_memory() -> None:
    """Collect garbage and hand freed heap pages back to the system (glibc ``malloc_trim``):
    after a multi-GB protobuf is dropped its pages otherwise stay in this process's RSS and add
    to the next phase's peak. A no-op where glibc is absent."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


def export_onnx(model: torch.nn.Module, out_path, *, example_input: torch.Tensor | None = None,
                texture_size=None, channels: int | None = None, wavelengths_nm=None,
                mesh=None, atlas=None, mask=None, eta: float | None = None,
                opset: int = DEFAULT_OPSET, tol: float = DEFAULT_TOL, n_random: int = 3,
                n_impulses: int = 8, seed: int = 0,
                exporter: str = "dynamo", fold: bool | None = None, freeze: bool = True,
                metadata: dict | None = None, threads: int | None = None) -> ExportResult:
    """Export a transfer model to ``NAME.onnx`` + ``NAME.json``, verified in onnxruntime.

    The model must follow the transfer contract: ``forward(E)`` with ``E`` ``(B, C, H, W)``
    flux entering per texel [W] returning ``(B, C, H, W)`` exitant radiant exitance [W mm^-2].
    It is exported in float32 (a copy is cast; the caller's model is untouched) in eval mode.

    Args:
        model: the module.
        out_path: ``.../NAME.onnx``; the sidecar is ``.../NAME.json``.
        example_input: a ``(B, C, H, W)`` tensor fixing C, H, W; or give ``texture_size``
            ``(H, W)`` and ``channels`` (read from the model's attributes of those names when
            omitted).
        wavelengths_nm: one wavelength per channel (default: the model's ``wavelengths_nm``).
        mesh: path of the mesh (with UVs) the texel grid belongs to; its SHA-256 goes in the
            sidecar so a renderer can check it has the right mesh.
        atlas: path of the ``atlas.npz`` of the texel grid (name and SHA-256 recorded).
        mask: ``(H, W)`` bool valid texels for the parity inputs (default: the model's ``mask``
            or ``valid_index``).
        eta: the object's index of refraction, recorded for the renderer's Fresnel terms
            (default: the model's ``eta`` or ``prior.eta``; ``null`` in the sidecar if neither).
        opset: ONNX opset (>= 17).
        tol: the largest allowed ``max_rel_err`` (see :func:`relative_error`).
        n_random, n_impulses, seed: the parity inputs (see :func:`parity_inputs`); run as two
            batches of those sizes plus one batch-1 input, which exercises the dynamic batch axis.
        exporter: ``"dynamo"`` (``torch.export``; the default and the supported path) or
            ``"torchscript"`` (the legacy tracer, kept so its known failures can be tested).
        freeze: when the model is a ``HierarchicalTransfer``, export its inference form
            ``FrozenTransfer(model)`` (every parameter-derived weight evaluated once into
            buffers, see :class:`torchsss.deploy.frozen.FrozenTransfer`) instead of the live
            forward; the parity check still compares onnxruntime with the *live* model.
        fold: evaluate the input-independent part of the graph once (see
            :func:`fold_constants`); the parity check runs on the folded graph. Default
            (``None``): fold unless the model was frozen (a frozen graph has nothing to fold).
        metadata: extra JSON-able entries for the sidecar (under ``"metadata"``).
        threads: onnxruntime intra-op threads for the check.

    Returns:
        :class:`ExportResult`.

    Raises:
        ExportError: the exporter failed or wrote more than one file.
        ParityError: onnxruntime and torch differ by more than ``tol``; nothing is written under
            the final names (an older export there stays as it was).
    """
    import onnxruntime

    from torchsss import __version__

    fn = "export_onnx"
    if not isinstance(model, torch.nn.Module):
        raise ExportError(f"{fn}(): model must be a torch.nn.Module; got {type(model).__name__}")
    out = Path(out_path)
    if out.suffix != ".onnx":
        raise ExportError(f"{fn}(): out_path must end in .onnx; got {str(out_path)!r}")
    if not (isinstance(opset, int) and opset >= 17):
        raise ExportError(f"{fn}(): opset must be an int >= 17; got {opset!r}")
    if exporter not in ("dynamo", "torchscript"):
        raise ExportError(f"{fn}(): exporter must be 'dynamo' or 'torchscript'; got "
                          f"{exporter!r}")
    if not (isinstance(tol, (int, float)) and tol > 0):
        raise ExportError(f"{fn}(): tol must be a number > 0; got {tol!r}")
    C, H, W = _resolve_shape(model, example_input, texture_size, channels)
    if wavelengths_nm is None:
        wavelengths_nm = _model_attr(model, "wavelengths_nm")
    if wavelengths_nm is not None:
        wavelengths_nm = [float(v) for v in (wavelengths_nm.tolist() if hasattr(
            wavelengths_nm, "tolist") else wavelengths_nm)]
        if len(wavelengths_nm) != C:
            raise ExportError(f"{fn}(): wavelengths_nm must have one entry per channel ({C}); "
                              f"got {wavelengths_nm}")
    if mask is None:
        mask = _model_mask(model, H, W)
    if isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    if eta is None:
        eta = _model_eta(model)
    mesh_sha = None
    if mesh is not None:
        if not Path(mesh).is_file():
            raise ExportError(f"{fn}(): mesh must name an existing file; got {str(mesh)!r}")
        mesh_sha = sha256_file(mesh)

    atlas_sha = None
    if atlas is not None:
        if not Path(atlas).is_file():
            raise ExportError(f"{fn}(): atlas must name an existing file; got {str(atlas)!r}")
        atlas_sha = sha256_file(atlas)

    # a float32 HierarchicalTransfer is frozen and read in place, never written (it has no
    # train/eval-dependent layer): a copy of a DISCO-size model would hold another 7 GB
    in_place = freeze and isinstance(model, HierarchicalTransfer) and all(
        t.dtype == torch.float32 for t in (*model.parameters(), *model.buffers())
        if t.is_floating_point())
    m = model if in_place else copy.deepcopy(model).float().eval()
    frozen = None
    if freeze and isinstance(m, HierarchicalTransfer):
        with torch.no_grad():
            frozen = FrozenTransfer(m, torch.float32).eval()
    if fold is None or frozen is not None:
        fold = frozen is None  # a frozen graph has nothing to fold
    graph_model = m if frozen is None else frozen
    is_frozen = frozen is not None
    del frozen  # graph_model holds it until the graph is on disk
    # a batch of 2: with a batch-1 example torch.export may specialize the batch axis to 1
    x = (example_input.detach().float()[:1].expand(2, -1, -1, -1).clone()
         if example_input is not None
         else torch.rand(2, C, H, W, generator=torch.Generator().manual_seed(seed)))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{out.stem}.", suffix=".export", dir=out.parent))
    try:
        tmp_onnx = tmpdir / out.name
        tmp_data = tmpdir / data_file_name(out.name)
        external = _weight_bytes(graph_model) > EXTERNAL_DATA_BYTES
        t0 = time.perf_counter()
        export_warnings = _export_graph(graph_model, x, str(tmp_onnx), opset, exporter,
                                        external)
        if not external and tmp_data.exists():  # the exporter's own size rule went external
            external = True
        _check_files(tmpdir, out.name, external)
        n_int32 = 0
        if is_frozen:
            # the graph is on disk: the frozen buffers (5 GB at DISCO size) are not needed
            # again, the reference below is the live model
            graph_model = None
            proto, n_int32 = narrow_indices(_load_proto(tmp_onnx))
            proto, n_bypass = bypass_batch_expand(proto)
            if n_int32 or n_bypass:
                _save_proto(proto, tmp_onnx, external)
                _check_files(tmpdir, out.name, external)
            del proto
        n_folded = 0
        if fold:
            proto, n_folded = fold_constants(_load_proto(tmp_onnx))
            if n_folded:
                _save_proto(proto, tmp_onnx, external)
                _check_files(tmpdir, out.name, external)
            del proto
        _release_memory()  # the protos' pages back to the system before the parity check
        t1 = time.perf_counter()

        # parity: the same inputs through eager torch, then onnxruntime (the reference first,
        # so that its temporaries and the session's copy of the weights are never held at once)
        inputs = {"example": x[:1], **parity_inputs((C, H, W), mask=mask, n_random=n_random,
                                                n_impulses=n_impulses, seed=seed + 1)}
        per = {}
        worst, worst_l2 = 0.0, 0.0
        with torch.no_grad():
            # the reference is the model as given; a frozen one's live forward re-derives
            # every weight per call and is batch-independent, so it runs once on all inputs
            groups = ([torch.cat(list(inputs.values()))] if is_frozen
                      else list(inputs.values()))
            refs = []
            for grp in groups:
                r = m(grp)
                if tuple(r.shape) != tuple(grp.shape):
                    raise ExportError(f"{fn}(): model output must have the input's shape "
                                      f"{tuple(grp.shape)}; got {tuple(r.shape)}")
                refs.append(r)
            refs = torch.cat(refs).split([int(v.shape[0]) for v in inputs.values()])
            del groups
            _release_memory()
            sess = ort_session(tmp_onnx, threads)
            for (name, inp), ref in zip(inputs.items(), refs, strict=True):
                # a model past protobuf's limit runs one row at a time: onnxruntime's arena
                # keeps the largest batch's intermediates ((B, C, N, k^2) gathers: 1.5 GB per
                # row at 1e6 texels); a smaller model checks the dynamic batch axis as well
                got = (np.concatenate([run_onnx(sess, inp[i:i + 1]) for i in range(inp.shape[0])])
                       if external else run_onnx(sess, inp))
                e_max, e_l2 = relative_error(got, ref)
                per[name] = {"batch": int(inp.shape[0]), "max_rel_err": e_max,
                             "rel_l2_err": e_l2}
                worst, worst_l2 = max(worst, e_max), max(worst_l2, e_l2)
        t2 = time.perf_counter()
        if not worst <= tol:
            hint = [w for w in export_warnings if "duplicated" in w or "incorrect" in w]
            raise ParityError(
                f"{fn}(): onnxruntime must match torch within max_rel_err <= {tol:g}; got "
                f"{worst:.3g} (" + ", ".join(f"{k}: {v['max_rel_err']:.3g}"
                                             for k, v in per.items()) + ")"
                + (f"; the exporter warned: {hint[0]}" if hint else "")
                + f". Nothing was written to {str(out)!r}")
        del sess
        sidecar = {
            "format": SIDECAR_FORMAT,
            "version": SIDECAR_VERSION,
            "onnx_file": out.name,
            "onnx_sha256": sha256_file(tmp_onnx),
            "onnx_bytes": tmp_onnx.stat().st_size,
            # a model past protobuf's 2 GiB keeps its weights in one side file next to it
            "onnx_data_file": tmp_data.name if external else None,
            "onnx_data_sha256": sha256_file(tmp_data) if external else None,
            "onnx_data_bytes": tmp_data.stat().st_size if external else None,
            "input": {"name": INPUT_NAME, "shape": ["batch", C, H, W], "dtype": "float32",
                      "quantity": "flux entering the surface per texel, after the entry "
                                  "Fresnel term", "unit": UNITS["input"]},
            "output": {"name": OUTPUT_NAME, "shape": ["batch", C, H, W], "dtype": "float32",
                       "quantity": "exitant radiant exitance per texel, before the exit "
                                   "Fresnel term", "unit": UNITS["output"]},
            "texture_size": [H, W],
            "channels": C,
            "wavelengths_nm": wavelengths_nm,
            "units": dict(UNITS),
            "eta": None if eta is None else float(eta),
            "texel_convention": "texel (i, j) centre at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H",
            "mesh_file": Path(mesh).name if mesh is not None else None,
            "mesh_sha256": mesh_sha,
            "atlas_file": Path(atlas).name if atlas is not None else None,
            "atlas_sha256": atlas_sha,
            "torchsss_version": __version__,
            "torch_version": torch.__version__,
            "onnxruntime_version": onnxruntime.__version__,
            "opset": opset,
            "exporter": exporter,
            "folded_nodes": n_folded,
            "frozen": is_frozen,
            "int32_index_buffers": n_int32,
            "parity": {
                "max_rel_err": worst,
                "rel_l2_err": worst_l2,
                "tolerance": float(tol),
                "measure": "max over inputs and channels of max_hw |ort - torch| / "
                           "max_hw |torch| (float32, CPUExecutionProvider)",
                "inputs": per,
                "seed": seed,
            },
            "export_s": round(t1 - t0, 3),
            "verify_s": round(t2 - t1, 3),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        if metadata:
            sidecar["metadata"] = metadata
        validate_sidecar(sidecar)
        js = out.with_suffix(".json")
        write_json(tmpdir / js.name, sidecar)  # created 0o666 & ~umask, like any open()
        # the data file, the .onnx, then its sidecar: a sidecar never names a model that is not
        # there, nor a model its weights
        if external:
            os.chmod(tmp_data, tmp_onnx.stat().st_mode & 0o777)  # readable like the model
            os.replace(tmp_data, out.parent / tmp_data.name)
        os.replace(tmp_onnx, out)
        os.replace(tmpdir / js.name, js)
        return ExportResult(onnx_path=out, sidecar_path=js, sidecar=sidecar)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)

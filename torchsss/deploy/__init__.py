"""deploy: a fitted transfer model shipped out of torch, to ``NAME.onnx`` + ``NAME.json``.

- ``frozen``: ``FrozenTransfer``, the inference form (every parameter-derived weight evaluated
  once into buffers) that the export writes.
- ``onnx``: :func:`export_onnx`, which exports, rewrites and verifies the graph in onnxruntime
  against eager torch before anything is written (:func:`relative_error`,
  :func:`parity_inputs`, :class:`ExportError`, :class:`ParityError`, :class:`ExportResult`).
- ``graph_passes``: value-preserving ONNX rewrites (:func:`fold_constants`,
  :func:`narrow_indices`, :func:`bypass_batch_expand`).
- ``sidecar``: the JSON sidecar's format, :func:`validate_sidecar`, :func:`read_sidecar`.
- ``runtime``: :func:`ort_session`, :func:`run_onnx` (the parity check and the renderer use them).
- ``checkpoint_export``: :func:`export_checkpoint`, a ``torchsss fit`` checkpoint to ONNX.

Stage ``deploy`` imports ``torchsss.model`` and ``torchsss.fit`` (lower stages); never
``torchsss.render``, ``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

from torchsss.deploy.checkpoint_export import export_checkpoint
from torchsss.deploy.frozen import FrozenTransfer  # (issue 11) FrozenTransfer lives here
from torchsss.deploy.graph_passes import bypass_batch_expand, fold_constants, narrow_indices
from torchsss.deploy.onnx import (
    ExportError,
    ExportResult,
    ParityError,
    export_onnx,
    parity_inputs,
    relative_error,
)
from torchsss.deploy.runtime import ort_session, run_onnx
from torchsss.deploy.sidecar import SIDECAR_FORMAT, read_sidecar, validate_sidecar

__all__ = [
    "FrozenTransfer",
    "SIDECAR_FORMAT",
    "ExportError",
    "ParityError",
    "ExportResult",
    "export_onnx",
    "export_checkpoint",
    "fold_constants",
    "narrow_indices",
    "bypass_batch_expand",
    "relative_error",
    "parity_inputs",
    "ort_session",
    "run_onnx",
    "read_sidecar",
    "validate_sidecar",
]

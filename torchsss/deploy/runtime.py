"""onnxruntime for an exported transfer model: the CPU session and the shape-checked run.

Used by :func:`torchsss.deploy.onnx.export_onnx` for its parity check and by the renderer
(``torchsss.render.runtime.OnnxTransfer`` wraps these two), so it lives here, in the lower room.
onnxruntime is imported on first use.

Imports numpy, torch (only to accept tensors) and ``torchsss._checks``; never
``torchsss.render``, ``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError

__all__ = ["ort_session", "run_onnx"]


def ort_session(path, threads: int | None = None):
    """An onnxruntime ``InferenceSession`` on the CPU provider (``threads``: intra-op threads;
    default: onnxruntime's choice). A file onnxruntime cannot load (truncated, not ONNX) raises
    ``TorchSSSValueError`` naming it."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts,
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's pybind errors (InvalidProtobuf, Fail, ...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TorchSSSValueError(
            f"ort_session(): path must be a complete ONNX model that onnxruntime can load; "
            f"{str(path)!r} is not ({type(exc).__name__}: {first[:200]}); export it again"
        ) from None


def run_onnx(session, E) -> np.ndarray:
    """Run an exported transfer model: ``E`` ``(B, C, H, W)`` flux entering [W] -> ``(B, C, H, W)``
    exitant radiant exitance [W mm^-2] (float32 numpy).

    The input's shape is checked against the graph's before running, so a wrong texture size or
    channel count gives ``TorchSSSValueError`` naming both shapes rather than an onnxruntime
    stack trace.
    """
    x = np.ascontiguousarray(
        E.detach().cpu().numpy() if isinstance(E, torch.Tensor) else np.asarray(E),
        dtype=np.float32)
    inp = session.get_inputs()[0]
    want = list(inp.shape)
    if x.ndim != len(want) or any(isinstance(w, int) and w != s
                                  for w, s in zip(want, x.shape, strict=True)):
        shown = ["batch" if not isinstance(w, int) else w for w in want]
        raise TorchSSSValueError(
            f"run_onnx(): E must have shape ({', '.join(map(str, shown))}) (batch, channels, H, "
            f"W texels) for this model; got {tuple(x.shape)}")
    return session.run(None, {inp.name: x})[0]

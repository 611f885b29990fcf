"""The renderer's model: an exported transfer model (``NAME.onnx`` + sidecar) run in onnxruntime.

:class:`OnnxTransfer` reads and validates the sidecar (``torchsss.deploy.sidecar.read_sidecar``,
which also checks the model's SHA-256), opens a CPU session and maps flux entering per texel [W]
to exitant radiant exitance [W mm^-2]. The session and the shape-checked run are
``torchsss.deploy.runtime``'s (the export's parity check uses the same two), so this module only
wraps them for the relight chain; torch never runs the model here.

Imports numpy and ``torchsss.deploy`` (on use); never ``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["OnnxTransfer"]


class OnnxTransfer:
    """An exported transfer model run in onnxruntime (CPU).

    Args:
        path: ``NAME.onnx`` (its sidecar ``NAME.json`` is read and validated).
        threads: intra-op threads (default: onnxruntime's choice).

    Attributes:
        meta: the sidecar dict; ``texture_size``, ``channels``, ``eta`` from it.
    """

    def __init__(self, path, threads: int | None = None):
        from torchsss.deploy.runtime import ort_session
        from torchsss.deploy.sidecar import read_sidecar

        self.meta, self.path = read_sidecar(path)
        af = self.meta.get("atlas_file")
        self.atlas_path = self.path.parent / af if af else None
        self.session = ort_session(self.path, threads)
        self.texture_size = tuple(self.meta["texture_size"])
        self.channels = int(self.meta["channels"])
        self.eta = self.meta.get("eta")

    def __call__(self, flux) -> np.ndarray:
        """``(C, H, W)`` or ``(B, C, H, W)`` flux entering [W] -> exitance [W mm^-2], same
        shape; a wrong shape raises ``TorchSSSValueError`` naming the model's shape."""
        from torchsss.deploy.runtime import run_onnx

        x = np.asarray(flux, np.float32)
        if x.ndim == 3:
            return run_onnx(self.session, x[None])[0]
        return run_onnx(self.session, x)

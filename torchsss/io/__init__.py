"""File primitives every stage uses: atomic writes and digests (``files``, torch-free: ``rig``
imports it too), EXR images and PNG previews (``exr``).

The lowest room: imports nothing of torchsss but ``torchsss._checks`` (and ``files`` not even
that). Submodules are imported on first use, so ``import torchsss.io.files`` loads no torch.
"""

from __future__ import annotations

import importlib

_SUBMODULES = {"files", "exr"}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_SUBMODULES)

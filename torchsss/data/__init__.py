"""Impulse datasets (format v1): the validating reader and the lazy torch ``Dataset``
(``dataset``), impulse rows read on demand through a bounded cache (``stream``) and their
packed, memory-mapped copy (``packed``, written by ``torchsss pack``).

Imports ``torchsss.io`` and ``torchsss.geometry`` (the atlas); never simulate, model or later.
Submodules are imported on first use (``torchsss.data.dataset``, ``.stream``, ``.packed``).
"""

from __future__ import annotations

import importlib

_SUBMODULES = {"dataset", "stream", "packed"}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_SUBMODULES)

"""Surfaces and texture space: meshes (load, validate, built-ins), the UV atlas with its texel
maps, and the sparse operators between texels and vertices (P, Q, seam tables, vertex pairs).

Imports only ``torchsss._checks``, ``torchsss.io`` and ``torchsss.physics``; never data, simulate
or any later stage. Submodules are imported on first use (``torchsss.geometry.atlas``).
"""

from __future__ import annotations

import importlib

_SUBMODULES = {"mesh", "atlas", "operators"}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_SUBMODULES)

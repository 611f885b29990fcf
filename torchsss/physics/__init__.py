"""Physics of homogeneous media: Fresnel terms, diffusion profiles, the BSSRDF, measured
presets, the Monte Carlo reference and profile fitting.

Imports only ``torchsss._checks`` and ``torchsss.io``; never geometry, data or any later stage.
Submodules are imported on first use (``torchsss.physics.dipole``).
"""

from __future__ import annotations

import importlib

_SUBMODULES = {"optics", "dipole", "bssrdf", "materials", "montecarlo", "profile_fit"}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_SUBMODULES)

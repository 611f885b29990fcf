"""The transfer model: DISCO's hierarchical local/global model with a physical (dipole) prior.

``B = rho (.) P T Q E + L(E)``, one idea per file:

- ``prior``: ``PhysicalPrior`` (coefficient maps, eta, radial correction, the split radius) and
  ``footprint_rd``.
- ``texel_space``: the valid-texel base of the terms and their input checks.
- ``global_term``: ``GlobalTransfer`` (``P T Q`` on vertex pairs), ``ModulationTexture`` (``rho``).
- ``local_term``: ``LocalTransfer`` (per-texel kernels with a seam gather).
- ``hierarchical``: ``HierarchicalTransfer``, their sum.
- ``build``: ``build_transfer`` and ``texel_geometry_from_atlas`` (on an ``Atlas``).

Imports ``torchsss._checks``, ``torchsss.physics`` and ``torchsss.geometry``; never fit, deploy or
anything above (the inference form, ``FrozenTransfer``, lives in ``torchsss.deploy.frozen``).
"""

from torchsss.model.build import build_transfer, texel_geometry_from_atlas
from torchsss.model.global_term import GlobalTransfer, ModulationTexture
from torchsss.model.hierarchical import HierarchicalTransfer
from torchsss.model.local_term import LocalTransfer
from torchsss.model.prior import PhysicalPrior, footprint_rd

__all__ = [
    "PhysicalPrior",
    "GlobalTransfer",
    "ModulationTexture",
    "LocalTransfer",
    "HierarchicalTransfer",
    "footprint_rd",
    "build_transfer",
    "texel_geometry_from_atlas",
]

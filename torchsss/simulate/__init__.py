"""Simulated captures with a known truth: material fields, a diffusion solver, a camera model and
the impulse dataset writer.

- :mod:`~torchsss.simulate.fields`: procedural sigma_a(x), sigma_s'(x) per wavelength
  (:func:`make_field`, :func:`preset_names`).
- :mod:`~torchsss.simulate.diffusion`: :class:`VoxelGrid`, :class:`DiffusionSolver`
  (finite-volume diffusion with the Robin boundary, solved by multigrid-preconditioned CG).
- :mod:`~torchsss.simulate.surface`: :class:`SurfaceSimulator`, flux entering per texel ->
  exitance per texel on an atlas (``response(E)``, ``impulse_responses(...)``).
- :mod:`~torchsss.simulate.camera`: :class:`HDRCamera`, :func:`visible_texels`,
  :func:`blue_noise_texels`.
- :mod:`~torchsss.simulate.capture`: :func:`simulate_dataset` (resumable, atomic) and
  :func:`ground_truth` (the simulator behind a simulated dataset).
"""

from torchsss.simulate.camera import HDRCamera, blue_noise_texels, turntable_views, visible_texels
from torchsss.simulate.capture import ground_truth, load_object, simulate_dataset
from torchsss.simulate.diffusion import DiffusionSolver, VoxelGrid, nested_dissection
from torchsss.simulate.fields import (
    DEFAULT_WAVELENGTHS_NM,
    HomogeneousField,
    InclusionsField,
    LayeredField,
    MarbleField,
    MaterialField,
    Medium,
    Spectrum,
    make_field,
    preset_names,
)
from torchsss.simulate.surface import SurfaceSimulator

__all__ = [
    "DEFAULT_WAVELENGTHS_NM", "DiffusionSolver", "HDRCamera", "HomogeneousField",
    "InclusionsField", "LayeredField", "MarbleField", "MaterialField", "Medium", "Spectrum",
    "SurfaceSimulator", "VoxelGrid", "blue_noise_texels", "ground_truth", "load_object",
    "make_field", "nested_dissection", "preset_names",
    "simulate_dataset", "turntable_views", "visible_texels",
]

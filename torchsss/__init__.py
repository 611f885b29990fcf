"""torchsss: learned-plus-physical subsurface light transport for translucent objects.

Glossary (units: lengths in mm, coefficients in mm^-1, angles in radians):

==================  ==========================================================================
``sigma_a``         absorption coefficient [mm^-1]
``sigma_s``         scattering coefficient [mm^-1]
``g``               Henyey-Greenstein anisotropy (mean cosine of scattering), dimensionless
``sigma_s_prime``   reduced scattering coefficient sigma_s (1 - g) [mm^-1]
``sigma_t_prime``   reduced extinction coefficient sigma_a + sigma_s' [mm^-1]
``alpha_prime``     reduced albedo sigma_s' / sigma_t'
``sigma_tr``        effective transport coefficient sqrt(3 sigma_a sigma_t') [mm^-1]
``eta``             relative index of refraction n_medium / n_outside
``F_dr``            diffuse (hemispherical) Fresnel reflectance, internal
``A``               boundary factor (1 + F_dr) / (1 - F_dr)
``z_r``, ``z_v``    depths of the real and virtual dipole sources [mm]
``R_d(r)``          diffuse reflectance profile [mm^-2 per unit flux entering]
``S_d``             diffuse BSSRDF (1/pi) F_t R_d F_t [mm^-2 sr^-1]
==================  ==========================================================================

Subpackages, one per stage of the flow (imported on first use; a lower stage never imports a
higher one): ``io`` (atomic writes, EXR) -> ``physics`` (Fresnel, profiles, BSSRDF, presets, Monte
Carlo) -> ``geometry`` (mesh, atlas, operators) -> ``data`` (impulse datasets) -> ``simulate``
(ground truth) -> ``model`` (the hierarchical transfer) -> ``fit`` -> ``deploy`` (frozen form,
ONNX) -> ``render`` (lights, relighting in onnxruntime) -> ``demo``, ``cli``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "io",
    "physics",
    "geometry",
    "data",
    "simulate",
    "capture",
    "model",
    "fit",
    "deploy",
    "render",
    "demo",
}


def __getattr__(name: str):
    if name in _LAZY:
        return importlib.import_module(f"torchsss.{name}")
    raise AttributeError(f"module 'torchsss' has no attribute {name!r}")


__all__ = ["__version__", *sorted(_LAZY)]

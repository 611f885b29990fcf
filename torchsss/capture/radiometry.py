"""``radiometry.json``: the camera's and the laser's radiometric calibration, validated on read.

``calibration.json`` holds the geometry; this file holds what turns counts into physical units
(the resampling's second input beside it):

- ``sensor``: ``gain_e_per_count`` (shot noise: a signal of ``S`` counts has variance
  ``S / gain``), ``read_noise_counts`` (RMS), optionally ``dark_level_counts`` (the offset to
  subtract when a session has no dark frames);
- ``channels``: per laser wavelength, ``counts_per_ms_per_radiance``: the camera's counts per ms
  of exposure for a radiance of 1 W mm^-2 sr^-1 (through the lens at that wavelength, the flat
  field assumed uniform), and ``laser_power_scale``: the power that reaches the object per unit
  of the power set on the projector (W per W).

So a texel whose image reads ``r`` counts per ms has the radiance ``L = r / k`` and, taken as a
Lambertian emitter, the exitant radiant exitance ``M = pi L`` [W mm^-2]; the flux entering at
a hit is ``P_set * laser_power_scale * F_t(theta_i, eta)`` [W]. On a real rig these come from
a reference target of known reflectance (e.g. Spectralon) and a power meter; the virtual rig
(:mod:`~torchsss.capture.virtual_scene`) writes its own truth.

::

    {"format": "torchsss-radiometry", "version": 1,
     "units": {"radiance": "W mm^-2 sr^-1", "counts_per_ms_per_radiance":
               "counts per ms per (W mm^-2 sr^-1)", "laser_power_scale": "W per W set"},
     "sensor": {"gain_e_per_count": 1.0, "read_noise_counts": 3.0, "dark_level_counts": 100.0},
     "channels": [{"wavelength_nm": 635, "counts_per_ms_per_radiance": 2.1e9,
                   "laser_power_scale": 1.0}]}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from torchsss.capture.errors import CalibrationError
from torchsss.capture.hdr import SensorNoise
from torchsss.io.files import write_json

__all__ = ["Radiometry", "ChannelRadiometry", "read_radiometry", "write_radiometry",
           "validate_radiometry", "RADIOMETRY_FORMAT", "RADIOMETRY_VERSION"]

RADIOMETRY_FORMAT = "torchsss-radiometry"
RADIOMETRY_VERSION = 1
UNITS = {"radiance": "W mm^-2 sr^-1",
         "counts_per_ms_per_radiance": "counts per ms per (W mm^-2 sr^-1)",
         "laser_power_scale": "W per W set"}


@dataclass(frozen=True)
class ChannelRadiometry:
    """One laser wavelength: the camera's scale and the laser's delivered power fraction."""

    wavelength_nm: float
    counts_per_ms_per_radiance: float
    laser_power_scale: float = 1.0


@dataclass(frozen=True)
class Radiometry:
    """``radiometry.json`` (module docstring)."""

    noise: SensorNoise
    channels: tuple[ChannelRadiometry, ...]
    dark_level_counts: float | None = None
    source: dict = field(default_factory=dict)

    def channel(self, wavelength_nm: float, where: str = "radiometry.json") -> ChannelRadiometry:
        for c in self.channels:
            if abs(c.wavelength_nm - float(wavelength_nm)) < 0.5:
                return c
        have = ", ".join(f"{c.wavelength_nm:g}" for c in self.channels)
        raise CalibrationError(f"{where} has no channel for {float(wavelength_nm):g} nm (it has "
                               f"{have} nm)")

    def to_dict(self) -> dict:
        sensor = {"gain_e_per_count": self.noise.gain_e_per_count,
                  "read_noise_counts": self.noise.read_noise_counts}
        if self.dark_level_counts is not None:
            sensor["dark_level_counts"] = self.dark_level_counts
        return {"format": RADIOMETRY_FORMAT, "version": RADIOMETRY_VERSION, "units": dict(UNITS),
                "sensor": sensor,
                "channels": [{"wavelength_nm": c.wavelength_nm,
                              "counts_per_ms_per_radiance": c.counts_per_ms_per_radiance,
                              "laser_power_scale": c.laser_power_scale} for c in self.channels],
                "source": dict(self.source)}


def _num(where, name, v, *, positive=True):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (positive and v <= 0) or (not positive and v < 0):
        raise CalibrationError(f"{where}: {name} must be a finite number "
                               f"{'> 0' if positive else '>= 0'}; got {v!r}")
    return float(v)


def validate_radiometry(d, where: str = "radiometry.json") -> Radiometry:
    """Check a ``radiometry.json`` document; one-line :class:`CalibrationError` naming the field."""
    if not isinstance(d, dict):
        raise CalibrationError(f"{where} must hold a JSON object; got {type(d).__name__}")
    known = {"format", "version", "units", "sensor", "channels", "source"}
    extra = sorted(set(d) - known)
    if extra:
        raise CalibrationError(f"{where}: unknown key {extra[0]!r} (known: {sorted(known)})")
    for k in ("format", "version", "sensor", "channels"):
        if k not in d:
            raise CalibrationError(f"{where}: {k} is missing")
    if d["format"] != RADIOMETRY_FORMAT:
        raise CalibrationError(f"{where}: format must be {RADIOMETRY_FORMAT!r}; got "
                               f"{d['format']!r}")
    if d["version"] != RADIOMETRY_VERSION or isinstance(d["version"], bool):
        raise CalibrationError(f"{where}: version must be {RADIOMETRY_VERSION}; got "
                               f"{d['version']!r}")
    if "units" in d and d["units"] != UNITS:
        raise CalibrationError(f"{where}: units must be {UNITS}; got {d['units']!r}")
    s = d["sensor"]
    if not isinstance(s, dict):
        raise CalibrationError(f"{where}: sensor must be an object; got {s!r}")
    extra = sorted(set(s) - {"gain_e_per_count", "read_noise_counts", "dark_level_counts"})
    if extra:
        raise CalibrationError(f"{where}: sensor has an unknown key {extra[0]!r}")
    for k in ("gain_e_per_count", "read_noise_counts"):
        if k not in s:
            raise CalibrationError(f"{where}: sensor.{k} is missing")
    noise = SensorNoise(_num(where, "sensor.gain_e_per_count", s["gain_e_per_count"]),
                        _num(where, "sensor.read_noise_counts", s["read_noise_counts"]))
    dark = s.get("dark_level_counts")
    if dark is not None:
        dark = _num(where, "sensor.dark_level_counts", dark, positive=False)
    chans = d["channels"]
    if not isinstance(chans, list) or not chans:
        raise CalibrationError(f"{where}: channels must be a non-empty list; got {chans!r}")
    out = []
    for i, c in enumerate(chans):
        if not isinstance(c, dict) or not {"wavelength_nm", "counts_per_ms_per_radiance"} <= set(c):
            raise CalibrationError(f"{where}: channels[{i}] must hold wavelength_nm and "
                                   f"counts_per_ms_per_radiance; got {c!r}")
        extra = sorted(set(c) - {"wavelength_nm", "counts_per_ms_per_radiance",
                                 "laser_power_scale"})
        if extra:
            raise CalibrationError(f"{where}: channels[{i}] has an unknown key {extra[0]!r}")
        out.append(ChannelRadiometry(
            _num(where, f"channels[{i}].wavelength_nm", c["wavelength_nm"]),
            _num(where, f"channels[{i}].counts_per_ms_per_radiance",
                 c["counts_per_ms_per_radiance"]),
            _num(where, f"channels[{i}].laser_power_scale", c.get("laser_power_scale", 1.0))))
    wls = [round(c.wavelength_nm) for c in out]
    if len(set(wls)) != len(wls):
        raise CalibrationError(f"{where}: channels must have distinct wavelengths; got {wls}")
    src = d.get("source", {})
    if not isinstance(src, dict):
        raise CalibrationError(f"{where}: source must be an object; got {src!r}")
    return Radiometry(noise, tuple(out), dark, dict(src))


def read_radiometry(path) -> Radiometry:
    """Read and validate ``radiometry.json``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"radiometry file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"cannot read {str(path)!r}: {exc}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path.name} is not valid JSON: {exc.msg} at line {exc.lineno}"
                               ) from None
    return validate_radiometry(d, path.name)


def write_radiometry(path, radiometry: Radiometry) -> None:
    """Validate and write ``radiometry.json`` atomically."""
    d = json.loads(json.dumps(radiometry.to_dict()))
    validate_radiometry(d, Path(path).name)
    write_json(path, d)

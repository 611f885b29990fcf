"""Cameras behind one interface: an emulated camera and GenICam cameras through harvesters.

A camera is opened, given an exposure, triggered, and asked for the frame with a timeout::

    with EmulatedCamera(scene) as cam:
        frame = cam.grab(exposure_ms=10.0, timeout_s=1.0)   # Frame.data: (H, W) float32 counts

Frames are linear sensor counts (no response curve applied) with the level at which the sensor
clips, so :func:`rig.hdr.merge_brackets` can combine brackets.

The emulated camera renders a synthetic scene from the emulators' state file, or, when
``scene`` names a rendered virtual scene (a ``scene.json`` that
``torchsss.capture.virtual_scene`` writes: what the calibrated rig's camera sees of a simulated
object for each turntable reading, laser and galvo point of a plan), reads its pre-rendered
noiseless images (:class:`VirtualScene`) and adds the sensor's noise, dark level, clipping and
quantization. rig never imports torch: the rendering happens in torchsss, the camera only reads
numpy files.
"""

from __future__ import annotations

import abc
import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._checks import check_float, check_int
from .errors import CameraError, CameraTimeout


@dataclass(frozen=True)
class Frame:
    """One exposure.

    Attributes:
        data: ``(H, W)`` float32, linear counts.
        exposure_ms: the exposure the camera reports having used.
        timestamp_s: host clock (``time.time()``) when the frame arrived.
        device_timestamp_ns: the camera's own timestamp, if it has one.
        saturation: counts at (and above) which a pixel is clipped.
    """

    data: np.ndarray
    exposure_ms: float
    timestamp_s: float
    device_timestamp_ns: int | None
    saturation: float


class Camera(abc.ABC):
    """The camera interface. Subclasses implement the five abstract methods below."""

    width: int
    height: int
    saturation: float
    exposure_range_ms: tuple[float, float] = (0.001, 60000.0)

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the camera and make it ready for :meth:`set_exposure` and :meth:`trigger`."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the camera (safe to call twice)."""

    @abc.abstractmethod
    def set_exposure(self, exposure_ms: float) -> None:
        """Use ``exposure_ms`` (within ``exposure_range_ms``) for the next trigger."""

    @abc.abstractmethod
    def trigger(self) -> None:
        """Start one exposure."""

    @abc.abstractmethod
    def fetch(self, timeout_s: float) -> Frame:
        """The triggered frame; :class:`CameraTimeout` if none arrives within ``timeout_s``."""

    def grab(self, exposure_ms: float, timeout_s: float) -> Frame:
        self.set_exposure(exposure_ms)
        self.trigger()
        return self.fetch(timeout_s)

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


VIRTUAL_SCENE_FORMAT = "rig-virtual-scene"


class VirtualScene:
    """A rendered virtual scene (``scene.json`` + one ``.npy`` image window per frame).

    ``scene.json``: ``{"format": "rig-virtual-scene", "version": 1, "state": PATH (the
    emulators' scene file, relative to scene.json's folder), "image_size": [W, H], "sensor":
    {"gain_e_per_count", "read_noise_counts", "dark_level_counts"}, "frames": [{"angle_deg",
    "wavelength_nm", "x", "y", "file" (a float32 .npy of counts per mW per ms of exposure above
    the dark level, or null: the laser misses the object), "window": [r0, r1, c0, c1]}, ...]}``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            d = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CameraError(f"camera: no virtual scene {str(self.path)!r}") from None
        except (OSError, ValueError) as exc:
            raise CameraError(f"camera: virtual scene {str(self.path)!r} cannot be read ({exc})"
                              ) from None
        if not isinstance(d, dict) or d.get("format") != VIRTUAL_SCENE_FORMAT or \
                d.get("version") != 1:
            raise CameraError(f"camera: {str(self.path)!r} is not a {VIRTUAL_SCENE_FORMAT} "
                              "version 1 file")
        try:
            self.width, self.height = (int(v) for v in d["image_size"])
            sensor = d["sensor"]
            self.gain = float(sensor["gain_e_per_count"])
            self.read_noise = float(sensor["read_noise_counts"])
            self.dark_level = float(sensor["dark_level_counts"])
            state = Path(d["state"])
            self.state_path = state if state.is_absolute() else self.path.parent / state
            self.frames = {}
            for f in d["frames"]:
                key = (round(float(f["angle_deg"]) % 360.0, 3), int(f["wavelength_nm"]),
                       int(f["x"]), int(f["y"]))
                self.frames[key] = (f.get("file"), tuple(int(v) for v in f.get("window") or ()))
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(f"camera: virtual scene {str(self.path)!r} is malformed ({exc})"
                              ) from None
        if not self.gain > 0:
            raise CameraError(f"camera: virtual scene {str(self.path)!r}: sensor gain must be > 0")
        self._cache: dict[tuple, np.ndarray] = {}

    def signal(self, state: dict, exposure_ms: float, out: np.ndarray) -> None:
        """Add the noiseless signal [counts] of ``state`` (laser on) to ``out`` ``(H, W)``."""
        key = (round(state["angle_deg"] % 360.0, 3), int(round(state["wavelength_nm"])),
               int(round(state["galvo_x"])), int(round(state["galvo_y"])))
        if key not in self.frames:
            raise CameraError(f"camera: the virtual scene {self.path.name} has no frame for "
                              f"{key[0]:g} deg, {key[1]} nm, galvo ({key[2]}, {key[3]}) (render "
                              "the plan's readings and points into it)")
        name, win = self.frames[key]
        if name is None:
            return
        img = self._cache.get(key)
        if img is None:
            img = np.load(self.path.parent / name, allow_pickle=False).astype(np.float32)
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[key] = img
        r0, r1, c0, c1 = win
        out[r0:r1, c0:c1] += img * np.float32(state["power_mw"] * exposure_ms)


# Mean free path of the emulated material per wavelength, as a fraction of the image width
# (red light travels furthest in skin, marble and wax).
_FALLOFF_FRACTION = {635: 0.030, 532: 0.018, 476: 0.012}


class EmulatedCamera(Camera):
    """A software camera that renders a laser impulse response from a :class:`SceneState`.

    The object is an ellipse of textured albedo that turns with the turntable over a nearly black
    background; where the beam (galvo position mapped onto the image) hits it, the response is a
    bright spot with an exponential falloff whose length depends on the wavelength, scaled by the
    laser power and the exposure, plus shot and read noise, a dark level, clipping and
    quantization to whole counts.

    With a virtual scene (``scene`` a path ending in ``.json``: :class:`VirtualScene`) the
    image is the scene's pre-rendered signal for the state (laser power times exposure), with
    the scene's sensor (gain, read noise, dark level) in place of ``dark_level`` and
    ``read_noise``.

    Args:
        scene: the emulators' shared state (or a path to its file), or a virtual scene's
            ``scene.json``.
        width, height: image size in pixels.
        saturation: full-well level in counts.
        dark_level: mean counts with no light.
        read_noise: read noise, counts RMS.
        counts_per_mw_ms: peak counts per mW and ms of exposure on a white surface.
        frame_rate_hz: with ``pace=True`` frames come no faster than this (and never before the
            exposure ends); without it the camera is as fast as the renderer.
        drop_rate: probability that a triggered frame never arrives (a fault to test timeouts).
    """

    def __init__(self, scene, *, width: int = 640, height: int = 480,
                 saturation: float = 65535.0, dark_level: float = 100.0, read_noise: float = 3.0,
                 counts_per_mw_ms: float = 4000.0, frame_rate_hz: float = 15.0, pace: bool = False,
                 drop_rate: float = 0.0, seed: int = 0):
        from .emulators import SceneState

        self.virtual = None
        if isinstance(scene, (str, os.PathLike)) and str(scene).endswith(".json"):
            self.virtual = VirtualScene(scene)
            scene = self.virtual.state_path
        self.scene = scene if isinstance(scene, SceneState) else SceneState(scene)
        self.width = check_int("EmulatedCamera", "width", width, 8, 16384)
        self.height = check_int("EmulatedCamera", "height", height, 8, 16384)
        if self.virtual is not None:
            v = self.virtual
            if (v.width, v.height) != (self.width, self.height):
                raise CameraError(f"camera: the virtual scene is {v.width}x{v.height} px, the "
                                  f"camera {self.width}x{self.height} px")
            dark_level, read_noise = v.dark_level, v.read_noise
        self.saturation = check_float("EmulatedCamera", "saturation", saturation, 1.0, 1e9)
        self.dark_level = float(dark_level)
        self.read_noise = float(read_noise)
        self.counts_per_mw_ms = float(counts_per_mw_ms)
        self.frame_rate_hz = check_float("EmulatedCamera", "frame_rate_hz", frame_rate_hz, 0.0,
                                         1e4, lo_open=True)
        self.pace = bool(pace)
        self.drop_rate = check_float("EmulatedCamera", "drop_rate", drop_rate, 0.0, 1.0)
        self.rng = np.random.default_rng(seed)
        self._drops = 0
        self._lock = threading.Lock()
        self._exposure_ms = 1.0
        self._job = None
        self._open = False
        self._last_frame_t = 0.0
        w, h = self.width, self.height
        self._x = np.arange(w, dtype=np.float32)
        self._y = np.arange(h, dtype=np.float32)[:, None]
        u = (self._x - w / 2) / (0.36 * w)
        v = (self._y - h / 2) / (0.42 * h)
        self._inside = (u * u + v * v) <= 1.0
        self._albedo_cache: tuple[float, np.ndarray] | None = None

    def inject_drop(self, count: int = 1) -> None:
        """The next ``count`` triggered frames never arrive."""
        self._drops += int(count)

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False
        self._job = None

    def _check_open(self) -> None:
        if not self._open:
            raise CameraError("camera: not open")

    def set_exposure(self, exposure_ms: float) -> None:
        self._exposure_ms = check_float("EmulatedCamera.set_exposure", "exposure_ms", exposure_ms,
                                        *self.exposure_range_ms)

    def trigger(self) -> None:
        self._check_open()
        dropped = False
        if self._drops > 0:
            self._drops -= 1
            dropped = True
        elif self.drop_rate and self.rng.random() < self.drop_rate:
            dropped = True
        self._job = (time.monotonic(), self._exposure_ms, self.scene.get(), dropped)

    def fetch(self, timeout_s: float) -> Frame:
        self._check_open()
        if self._job is None:
            raise CameraError("camera: fetch() without trigger()")
        t_trig, exposure_ms, state, dropped = self._job
        self._job = None
        if dropped:
            time.sleep(timeout_s)
            raise CameraTimeout(f"camera: no frame within {timeout_s} s")
        if not self.pace:
            data = self.render(state, exposure_ms)
            self._last_frame_t = time.monotonic()
        else:
            # The frame is ready when its exposure ends, and no sooner than 1 / frame_rate_hz
            # after the previous one (the sensor's clock). It is rendered while the exposure
            # runs: the host's time spent emulating the sensor is not camera latency.
            ready = max(t_trig + exposure_ms / 1000.0,
                        self._last_frame_t + 1.0 / self.frame_rate_hz)
            if ready - time.monotonic() > timeout_s:
                time.sleep(timeout_s)
                raise CameraTimeout(f"camera: no frame within {timeout_s} s")
            data = self.render(state, exposure_ms)
            wait = ready - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._last_frame_t = ready
        return Frame(data, exposure_ms, time.time(), time.monotonic_ns(), self.saturation)

    def _albedo(self, angle_deg: float) -> np.ndarray:
        if self._albedo_cache is not None and self._albedo_cache[0] == angle_deg:
            return self._albedo_cache[1]
        a = math.radians(angle_deg)
        w = self.width
        u = (self._x - w / 2) / w
        v = (self._y - self.height / 2) / w
        stripes = 0.6 + 0.3 * np.cos(2 * math.pi * 4 * (u * math.cos(a) + v * math.sin(a)))
        albedo = np.where(self._inside, stripes, 0.02).astype(np.float32)
        self._albedo_cache = (angle_deg, albedo)
        return albedo

    def _render_virtual(self, state: dict, exposure_ms: float) -> np.ndarray:
        v = self.virtual
        signal = np.zeros((self.height, self.width), dtype=np.float32)
        if state["emitting"] > 0.5 and state["shutter_open"] > 0.5:
            v.signal(state, exposure_ms, signal)
        noise = self.rng.standard_normal(signal.shape, dtype=np.float32)
        # shot noise (signal / gain electrons -> counts^2) and read noise
        img = signal + np.float32(self.dark_level)
        img += noise * np.sqrt(np.maximum(signal, 0.0) / np.float32(v.gain)
                               + np.float32(self.read_noise ** 2))
        np.clip(img, 0.0, self.saturation, out=img)
        return np.rint(img, out=img).astype(np.float32, copy=False)

    def render(self, state: dict, exposure_ms: float) -> np.ndarray:
        """The expected image for a scene state plus noise: ``(H, W)`` float32 counts."""
        if self.virtual is not None:
            return self._render_virtual(state, exposure_ms)
        h, w = self.height, self.width
        signal = np.zeros((h, w), dtype=np.float32)
        if state["emitting"] > 0.5 and state["shutter_open"] > 0.5:
            albedo = self._albedo(state["angle_deg"])
            px = state["galvo_x"] / 4095.0 * (w - 1)
            py = state["galvo_y"] / 4095.0 * (h - 1)
            ell = _FALLOFF_FRACTION.get(int(state["wavelength_nm"]), 0.02) * w
            r = np.sqrt((self._x - px) ** 2 + (self._y - py) ** 2)
            iy = min(max(int(round(py)), 0), h - 1)
            ix = min(max(int(round(px)), 0), w - 1)
            hit_albedo = float(albedo[iy, ix])
            scale = self.counts_per_mw_ms * state["power_mw"] * exposure_ms * hit_albedo
            if self._inside[iy, ix]:
                # Impulse response: a diffusion-like exponential falloff over the object.
                signal = scale * (np.exp(-r / ell) + 0.01 * np.exp(-r / (5 * ell)))
                signal *= albedo / max(hit_albedo, 1e-6) * self._inside
            else:
                signal = scale * np.exp(-r / 1.5)  # a bare spot on the black background
        noise = self.rng.standard_normal((h, w), dtype=np.float32)
        img = signal + self.dark_level
        img += noise * np.sqrt(signal + self.read_noise ** 2)
        np.clip(img, 0.0, self.saturation, out=img)
        return np.rint(img, out=img).astype(np.float32, copy=False)


_GENICAM_HINT = ("GenICamCamera needs the optional harvesters package: pip install "
                 "torchsss[genicam] (plus your camera vendor's GenTL producer, a .cti file)")

_PIXEL_FORMAT_FULL_SCALE = {"Mono8": 255.0, "Mono10": 1023.0, "Mono12": 4095.0,
                            "Mono14": 16383.0, "Mono16": 65535.0}


def _import_harvester():
    try:
        from harvesters.core import Harvester
    except ImportError as exc:
        raise ImportError(_GENICAM_HINT) from exc
    return Harvester


class GenICamCamera(Camera):
    """A GenICam camera through harvesters (``pip install torchsss[genicam]``) and a GenTL
    producer. Software or hardware (``trigger_source="Line1"``) trigger; monochrome formats.

    Args:
        cti: path to the vendor's GenTL producer (``.cti``).
        serial_number: which camera; the first one found when empty.
        width, height, pixel_format: written to the node map when given.
        trigger_source: ``"Software"`` (``trigger()`` fires ``TriggerSoftware``) or a line name.
        exposure_tolerance: relative mismatch between the exposure written and read back that is
            an error (some producers silently ignore ``ExposureTime``, harvesters issue #229).
    """

    def __init__(self, cti: str, *, serial_number: str = "", width: int | None = None,
                 height: int | None = None, pixel_format: str = "",
                 trigger_source: str = "Software", exposure_tolerance: float = 0.01):
        self.cti = str(cti)
        self.serial_number = str(serial_number)
        self._want = {"Width": width, "Height": height, "PixelFormat": pixel_format or None}
        self.trigger_source = str(trigger_source)
        self.exposure_tolerance = float(exposure_tolerance)
        self._h = self._ia = None
        self.width = int(width or 0)
        self.height = int(height or 0)
        self.saturation = 65535.0
        self._exposure_ms = 0.0

    @property
    def node_map(self):
        if self._ia is None:
            raise CameraError("camera: not open")
        return self._ia.remote_device.node_map

    def open(self) -> None:
        Harvester = _import_harvester()
        h = Harvester()
        try:
            h.add_file(self.cti)
            h.update()
            if not h.device_info_list:
                raise CameraError(f"camera: no GenICam device found through {self.cti}")
            key = {"serial_number": self.serial_number} if self.serial_number else 0
            ia = h.create(key)
        except CameraError:
            h.reset()
            raise
        except Exception as exc:  # harvesters raises its own and GenTL exception types
            h.reset()
            raise CameraError(f"camera: could not open through {self.cti}: {exc}") from exc
        self._h, self._ia = h, ia
        nm = self.node_map
        try:
            for name, value in self._want.items():
                if value:
                    getattr(nm, name).value = value
            for name, value in (("ExposureAuto", "Off"), ("GainAuto", "Off"),
                                ("TriggerSelector", "FrameStart")):
                if hasattr(nm, name):
                    getattr(nm, name).value = value
            # Without the trigger the camera free-runs: frames would not belong to the galvo
            # position and exposure the session set, so these two must take.
            for name, value in (("TriggerMode", "On"), ("TriggerSource", self.trigger_source)):
                try:
                    getattr(nm, name).value = value
                    got = str(getattr(nm, name).value)
                except Exception as exc:  # no such node, or not writable
                    raise CameraError(f"camera: cannot set {name} = {value} "
                                      f"({type(exc).__name__}: {exc})") from exc
                if got != value:
                    raise CameraError(f"camera: {name} = {value} was not applied (reads back "
                                      f"{got!r})")
            self.width, self.height = int(nm.Width.value), int(nm.Height.value)
            for name, want in (("Width", self._want["Width"]), ("Height", self._want["Height"])):
                if want and int(getattr(nm, name).value) != int(want):
                    raise CameraError(f"camera: {name} = {want} was not applied (reads back "
                                      f"{getattr(nm, name).value})")
            fmt = str(nm.PixelFormat.value)
            if fmt not in _PIXEL_FORMAT_FULL_SCALE:
                raise CameraError(f"camera: pixel format must be one of "
                                  f"{list(_PIXEL_FORMAT_FULL_SCALE)}; got {fmt!r}")
            self.saturation = _PIXEL_FORMAT_FULL_SCALE[fmt]
            node = nm.ExposureTime
            self.exposure_range_ms = (float(node.min) / 1000.0, float(node.max) / 1000.0)
            ia.start()
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        ia, h = self._ia, self._h
        self._ia = self._h = None
        if ia is not None:
            try:
                ia.stop()
            finally:
                ia.destroy()
        if h is not None:
            h.reset()

    def set_exposure(self, exposure_ms: float) -> None:
        ms = check_float("GenICamCamera.set_exposure", "exposure_ms", exposure_ms,
                         *self.exposure_range_ms)
        node = self.node_map.ExposureTime  # GenICam SFNC: microseconds
        node.value = ms * 1000.0
        got = float(node.value) / 1000.0
        if abs(got - ms) > self.exposure_tolerance * ms:
            raise CameraError(f"camera: exposure {ms} ms was not applied (reads back {got} ms)")
        self._exposure_ms = got

    def trigger(self) -> None:
        if self.trigger_source == "Software":
            self.node_map.TriggerSoftware.execute()

    def fetch(self, timeout_s: float) -> Frame:
        if self._ia is None:
            raise CameraError("camera: not open")
        t0 = time.monotonic()
        buf = self._ia.try_fetch(timeout=float(timeout_s))
        if buf is None:
            raise CameraTimeout(f"camera: no frame within {timeout_s} s")
        try:
            comp = buf.payload.components[0]
            w, h = int(comp.width), int(comp.height)
            if (w, h) != (self.width, self.height) or np.size(comp.data) != w * h:
                raise CameraError(f"camera: frame of {w}x{h} ({np.size(comp.data)} values), "
                                  f"expected {self.width}x{self.height}")
            data = np.array(comp.data, dtype=np.float32).reshape(h, w)
            ts = getattr(buf, "timestamp_ns", None)
        finally:
            buf.queue()
        if time.monotonic() - t0 > 2 * timeout_s + 1.0:
            # harvesters 1.4 may block past the timeout after an unplug (issue #375).
            raise CameraTimeout(f"camera: fetch took far longer than its {timeout_s} s timeout")
        return Frame(data, self._exposure_ms, time.time(), None if ts is None else int(ts),
                     self.saturation)

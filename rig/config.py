"""The capture configuration, ``rig.toml``: devices, the plan, and how the session writes.

Every table and key is checked; an unknown key is an error (a typo must not silently fall back to
a default). Relative paths are taken from the configuration file's folder. See docs/rig.md.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ._checks import check_choice, check_float, check_int
from .errors import ConfigError, RigValueError
from .projector import GALVO_MAX, MAX_POWER_MW, WAVELENGTHS_NM

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

FN = "load_config"
COMPRESSIONS = ("none", "rle", "zips", "zip", "piz")


@dataclass(frozen=True)
class ProjectorConfig:
    port: str
    baudrate: int = 115200
    timeout_s: float = 0.5
    retries: int = 3
    watchdog_ms: int = 2000
    max_power_mw: float = MAX_POWER_MW


@dataclass(frozen=True)
class TurntableConfig:
    port: str
    steps_per_rev: int
    baudrate: int = 115200
    timeout_s: float = 0.5
    retries: int = 3
    poll_interval_s: float = 0.02
    move_timeout_s: float = 120.0
    speed_deg_s: float = 30.0  # for the duration estimate


@dataclass(frozen=True)
class CameraConfig:
    kind: str = "emulated"
    width: int = 640
    height: int = 480
    frame_rate_hz: float = 15.0
    fetch_timeout_s: float = 2.0
    # emulated
    scene: str = ""
    seed: int = 0
    pace: bool = False
    saturation: float = 65535.0
    drop_rate: float = 0.0
    # genicam
    cti: str = ""
    serial_number: str = ""
    pixel_format: str = ""
    trigger_source: str = "Software"


@dataclass(frozen=True)
class PlanConfig:
    angles_deg: tuple[float, ...]
    wavelengths_nm: tuple[int, ...]
    points: tuple[tuple[int, int], ...]
    exposures_ms: tuple[float, ...]
    power_mw: float = 5.0
    dark_frames: bool = True
    settle_ms: float = 0.0


@dataclass(frozen=True)
class SessionConfig:
    compression: str = "zip"
    fsync: bool = True
    min_free_mb: float = 256.0
    pause_poll_s: float = 5.0
    max_consecutive_failures: int = 30
    calibration: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigConfig:
    projector: ProjectorConfig
    turntable: TurntableConfig
    camera: CameraConfig
    plan: PlanConfig
    session: SessionConfig = field(default_factory=SessionConfig)
    text: str = ""
    path: str = ""

    def plan_identity(self) -> str:
        """What must not change between a session and its resume: the frames and their format."""
        return json.dumps({"plan": asdict(self.plan), "width": self.camera.width,
                           "height": self.camera.height,
                           "steps_per_rev": self.turntable.steps_per_rev}, sort_keys=True)


def _table(doc: dict, name: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
    t = doc.get(name, {})
    if not isinstance(t, dict):
        raise ConfigError(f"{FN}(): [{name}] must be a table; got {t!r}")
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ConfigError(f"{FN}(): unknown key {name}.{unknown[0]}; allowed keys in [{name}]: "
                          f"{', '.join(sorted(allowed))}")
    missing = sorted(required - set(t))
    if missing:
        raise ConfigError(f"{FN}(): [{name}] needs {missing[0]}")
    return t


def _num_list(fn: str, name: str, value, lo: float, hi: float, *, integer: bool = False,
              lo_open: bool = False) -> tuple:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{fn}(): {name} must be a non-empty list; got {value!r}")
    if integer:
        return tuple(check_int(fn, name, v, int(lo), int(hi)) for v in value)
    return tuple(check_float(fn, name, v, lo, hi, lo_open=lo_open) for v in value)


def _bool(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{FN}(): {name} must be true or false; got {value!r}")
    return value


def _str(name: str, value) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{FN}(): {name} must be a string; got {value!r}")
    return value


def _grid(name: str, value) -> list[int]:
    if not (isinstance(value, list) and len(value) == 3):
        raise ConfigError(f"{FN}(): plan.{name} must be [start, stop, count]; got {value!r}")
    a = check_int(FN, f"plan.{name}[0]", value[0], 0, GALVO_MAX)
    b = check_int(FN, f"plan.{name}[1]", value[1], 0, GALVO_MAX)
    n = check_int(FN, f"plan.{name}[2]", value[2], 1, GALVO_MAX + 1)
    if n == 1:
        return [a]
    return [int(round(a + (b - a) * k / (n - 1))) for k in range(n)]


def parse_config(text: str, *, base: str | os.PathLike = ".", path: str = "") -> RigConfig:
    """Parse and check a rig.toml text. Raises :class:`ConfigError` naming the bad key."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{FN}(): {path or 'rig.toml'} is not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - {"projector", "turntable", "camera", "plan", "session"})
    if unknown:
        raise ConfigError(f"{FN}(): unknown table [{unknown[0]}]; allowed: camera, plan, "
                          f"projector, session, turntable")
    base = Path(base)

    def resolve(p: str) -> str:
        return str(p if (not p or os.path.isabs(p) or "://" in p) else base / p)

    try:
        t = _table(doc, "projector", {"port", "baudrate", "timeout_s", "retries", "watchdog_ms",
                                      "max_power_mw"}, {"port"})
        proj = ProjectorConfig(
            port=resolve(_str("projector.port", t["port"])),
            baudrate=check_int(FN, "projector.baudrate", t.get("baudrate", 115200), 300, 4000000),
            timeout_s=check_float(FN, "projector.timeout_s", t.get("timeout_s", 0.5), 0.001, 60),
            retries=check_int(FN, "projector.retries", t.get("retries", 3), 0, 20),
            watchdog_ms=check_int(FN, "projector.watchdog_ms", t.get("watchdog_ms", 2000), 100,
                                  60000),
            max_power_mw=check_float(FN, "projector.max_power_mw",
                                     t.get("max_power_mw", MAX_POWER_MW), 0, MAX_POWER_MW,
                                     lo_open=True))
        t = _table(doc, "turntable", {"port", "steps_per_rev", "baudrate", "timeout_s", "retries",
                                      "poll_interval_s", "move_timeout_s", "speed_deg_s"},
                   {"port", "steps_per_rev"})
        tt = TurntableConfig(
            port=resolve(_str("turntable.port", t["port"])),
            steps_per_rev=check_int(FN, "turntable.steps_per_rev", t["steps_per_rev"], 1, 10**9),
            baudrate=check_int(FN, "turntable.baudrate", t.get("baudrate", 115200), 300, 4000000),
            timeout_s=check_float(FN, "turntable.timeout_s", t.get("timeout_s", 0.5), 0.001, 60),
            retries=check_int(FN, "turntable.retries", t.get("retries", 3), 0, 20),
            poll_interval_s=check_float(FN, "turntable.poll_interval_s",
                                        t.get("poll_interval_s", 0.02), 0, 10),
            move_timeout_s=check_float(FN, "turntable.move_timeout_s",
                                       t.get("move_timeout_s", 120.0), 0, 86400, lo_open=True),
            speed_deg_s=check_float(FN, "turntable.speed_deg_s", t.get("speed_deg_s", 30.0), 0,
                                    1e6, lo_open=True))
        t = _table(doc, "camera", set(CameraConfig.__dataclass_fields__))
        kind = check_choice(FN, "camera.kind", t.get("kind", "emulated"), ("emulated", "genicam"))
        cam = CameraConfig(
            kind=kind,
            width=check_int(FN, "camera.width", t.get("width", 640), 8, 16384),
            height=check_int(FN, "camera.height", t.get("height", 480), 8, 16384),
            frame_rate_hz=check_float(FN, "camera.frame_rate_hz", t.get("frame_rate_hz", 15.0), 0,
                                      1e4, lo_open=True),
            fetch_timeout_s=check_float(FN, "camera.fetch_timeout_s",
                                        t.get("fetch_timeout_s", 2.0), 0, 600, lo_open=True),
            scene=resolve(_str("camera.scene", t.get("scene", ""))),
            seed=check_int(FN, "camera.seed", t.get("seed", 0), 0, 2**31),
            pace=_bool("camera.pace", t.get("pace", False)),
            saturation=check_float(FN, "camera.saturation", t.get("saturation", 65535.0), 1, 1e9),
            drop_rate=check_float(FN, "camera.drop_rate", t.get("drop_rate", 0.0), 0, 1),
            cti=resolve(_str("camera.cti", t.get("cti", ""))),
            serial_number=_str("camera.serial_number", t.get("serial_number", "")),
            pixel_format=_str("camera.pixel_format", t.get("pixel_format", "")),
            trigger_source=_str("camera.trigger_source", t.get("trigger_source", "Software")))
        if kind == "emulated" and not cam.scene:
            raise ConfigError(f"{FN}(): camera.scene (the scene file `rig emulate` prints) is "
                              "needed for kind = \"emulated\"")
        if kind == "genicam" and not cam.cti:
            raise ConfigError(f"{FN}(): camera.cti (the GenTL producer) is needed for "
                              "kind = \"genicam\"")
        plan = _parse_plan(doc, proj.max_power_mw)
        _check_watchdog(proj, cam, plan)
        t = _table(doc, "session", set(SessionConfig.__dataclass_fields__))
        calib = t.get("calibration", [])
        if not isinstance(calib, list) or not all(isinstance(c, str) for c in calib):
            raise ConfigError(f"{FN}(): session.calibration must be a list of paths; got {calib!r}")
        sess = SessionConfig(
            compression=check_choice(FN, "session.compression", t.get("compression", "zip"),
                                     COMPRESSIONS),
            fsync=_bool("session.fsync", t.get("fsync", True)),
            min_free_mb=check_float(FN, "session.min_free_mb", t.get("min_free_mb", 256.0), 0,
                                    1e9),
            pause_poll_s=check_float(FN, "session.pause_poll_s", t.get("pause_poll_s", 5.0),
                                     0.001, 3600),
            max_consecutive_failures=check_int(FN, "session.max_consecutive_failures",
                                               t.get("max_consecutive_failures", 30), 0, 10**6),
            calibration=tuple(resolve(c) for c in calib))
    except ConfigError:
        raise
    except RigValueError as exc:
        raise ConfigError(str(exc)) from None
    return RigConfig(proj, tt, cam, plan, sess, text=text, path=path)


def _parse_plan(doc: dict, max_power_mw: float) -> PlanConfig:
    t = _table(doc, "plan", {"angles_deg", "angle_count", "angle_start_deg", "wavelengths_nm",
                             "points", "grid_x", "grid_y", "exposures_ms", "power_mw",
                             "dark_frames", "settle_ms"},
               {"wavelengths_nm", "exposures_ms"})
    if ("angles_deg" in t) == ("angle_count" in t):
        raise ConfigError(f"{FN}(): [plan] needs exactly one of angles_deg and angle_count")
    if "angles_deg" in t:
        angles = _num_list(FN, "plan.angles_deg", t["angles_deg"], 0.0, 360.0)
        if any(a >= 360.0 for a in angles):
            raise ConfigError(f"{FN}(): plan.angles_deg must be in [0, 360); got "
                              f"{list(angles)}")
        if "angle_start_deg" in t:
            raise ConfigError(f"{FN}(): plan.angle_start_deg goes with angle_count only")
    else:
        n = check_int(FN, "plan.angle_count", t["angle_count"], 1, 10**6)
        a0 = check_float(FN, "plan.angle_start_deg", t.get("angle_start_deg", 0.0), 0, 360,
                         hi_open=True)
        angles = tuple((a0 + 360.0 * k / n) % 360.0 for k in range(n))
    wls = _num_list(FN, "plan.wavelengths_nm", t["wavelengths_nm"], 0, 10**4, integer=True)
    for w in wls:
        check_choice(FN, "plan.wavelengths_nm", w, WAVELENGTHS_NM)
    has_points = "points" in t
    has_grid = "grid_x" in t or "grid_y" in t
    if has_points == has_grid:
        raise ConfigError(f"{FN}(): [plan] needs either points or grid_x and grid_y")
    if has_points:
        pts = t["points"]
        if not isinstance(pts, list) or not pts or not all(
                isinstance(p, list) and len(p) == 2 for p in pts):
            raise ConfigError(f"{FN}(): plan.points must be a list of [x, y]; got {pts!r}")
        points = tuple((check_int(FN, "plan.points x", p[0], 0, GALVO_MAX),
                        check_int(FN, "plan.points y", p[1], 0, GALVO_MAX)) for p in pts)
    else:
        if "grid_x" not in t or "grid_y" not in t:
            raise ConfigError(f"{FN}(): [plan] needs both grid_x and grid_y")
        xs, ys = _grid("grid_x", t["grid_x"]), _grid("grid_y", t["grid_y"])
        points = tuple((x, y) for y in ys for x in xs)
    exps = _num_list(FN, "plan.exposures_ms", t["exposures_ms"], 0.0, 60000.0, lo_open=True)
    return PlanConfig(
        angles_deg=angles, wavelengths_nm=wls, points=points, exposures_ms=exps,
        power_mw=check_float(FN, "plan.power_mw", t.get("power_mw", 5.0), 0.01, max_power_mw),
        dark_frames=_bool("plan.dark_frames", t.get("dark_frames", True)),
        settle_ms=check_float(FN, "plan.settle_ms", t.get("settle_ms", 0.0), 0, 10000))


def _check_watchdog(proj: ProjectorConfig, cam: CameraConfig, plan: PlanConfig) -> None:
    """The laser stays on, without a command to the projector, through the galvo settling time
    and through each exposure (the host pings between exposures); each must be well under the
    watchdog, or the device switches the laser off mid-bracket and the unit is never captured."""
    limit = proj.watchdog_ms / 2
    period_ms = 1000.0 / cam.frame_rate_hz
    for name, ms in [("plan.settle_ms", plan.settle_ms)] + [
            ("plan.exposures_ms", max(e, period_ms)) for e in plan.exposures_ms]:
        if ms > limit:
            what = (f"an exposure of {ms:g} ms (or the camera's frame period)"
                    if name == "plan.exposures_ms" else f"a settle time of {ms:g} ms")
            raise ConfigError(f"{FN}(): {name}: {what} is not well under projector.watchdog_ms "
                              f"= {proj.watchdog_ms} (the laser is on without a command that "
                              f"long); each must be <= watchdog_ms / 2: raise "
                              f"projector.watchdog_ms to at least {int(2 * ms + 0.999)}")


def load_config(path: str | os.PathLike) -> RigConfig:
    """Read and check ``rig.toml``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{FN}(): no configuration file {str(p)!r}") from None
    except IsADirectoryError:
        raise ConfigError(f"{FN}(): {str(p)!r} is a folder, not a configuration file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{FN}(): {str(p)!r} is not a UTF-8 text file (rig.toml)") from None
    except OSError as exc:
        raise ConfigError(f"{FN}(): cannot read {str(p)!r}: {exc.strerror or exc}") from None
    return parse_config(text, base=p.resolve().parent, path=str(p))

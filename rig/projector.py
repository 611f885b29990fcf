"""Driver for the laser projector: galvo position, three lasers, power, shutter, e-stop, watchdog.

Laser safety lives here, not in user code:

- every setting is range-checked before a byte is sent;
- on any error, timeout or refusal the driver turns the laser off and closes the shutter (best
  effort) and forgets what it believed about the laser, so the next ``laser_on()`` is explicit;
- the device's watchdog (``WD <ms>``, set on :meth:`connect`) turns the laser off when the host
  stops talking, e.g. when the host process is killed;
- a reply that carries the ``WD`` or ``ES`` warning while the driver believed the laser on raises
  :class:`~rig.errors.LaserSafetyError`: frames taken since then did not see the beam;
- :meth:`close`, the context manager and interpreter exit switch the laser off.
"""

from __future__ import annotations

import atexit
import weakref
from dataclasses import dataclass

from ._checks import check_choice, check_float, check_int
from .errors import DeviceError, LaserSafetyError, RigValueError
from .protocol import LineClient, Reply
from .transport import SerialTransport, Transport

WAVELENGTHS_NM = (635, 532, 476)
GALVO_MAX = 4095
MAX_POWER_MW = 10.0
WATCHDOG_RANGE_MS = (100, 60000)


@dataclass(frozen=True)
class ProjectorStatus:
    """What ``STATUS`` reports. ``warn`` is ``"--"``, ``"WD"`` (watchdog tripped) or ``"ES"``."""

    emitting: bool
    wavelength_nm: int
    power_mw: float
    shutter_open: bool
    x: int
    y: int
    watchdog_ms: int
    estop: bool
    warn: str


def _atexit_close(ref):
    drv = ref()
    if drv is not None:
        drv.close()


class LaserProjector:
    """A galvo laser projector on a line-protocol link (rig/PROTOCOL.md, device ``projector``).

    Args:
        transport: the link (:class:`~rig.transport.SerialTransport` on the rig).
        timeout_s: reply timeout per try.
        retries: resends after a timeout, a bad checksum or ``RJ AGAIN``.
        watchdog_ms: the device watchdog set by :meth:`connect`, in [100, 60000] ms.
        max_power_mw: a site limit below the device's 10 mW; :meth:`set_power` refuses above it.
    """

    def __init__(self, transport: Transport, *, timeout_s: float = 0.5, retries: int = 3,
                 watchdog_ms: int = 2000, max_power_mw: float = MAX_POWER_MW):
        self.transport = transport
        self.client = LineClient(transport, device="projector", timeout_s=timeout_s,
                                 retries=retries)
        self.watchdog_ms = check_int("LaserProjector", "watchdog_ms", watchdog_ms,
                                     *WATCHDOG_RANGE_MS)
        self.max_power_mw = check_float("LaserProjector", "max_power_mw", max_power_mw, 0.0,
                                        MAX_POWER_MW, lo_open=True)
        # What the host believes; None means "not sure" (then the laser is treated as possibly on).
        self.emitting: bool | None = None
        self.wavelength_nm: int | None = None
        self.power_mw: float | None = None
        self.shutter_open: bool | None = None
        self.version = ""
        #: Whether the last reply carried the ``ES`` warning (the e-stop latch is set).
        self.estop_latched = False
        self._making_safe = False
        self._closed = False
        atexit.register(_atexit_close, weakref.ref(self))

    @classmethod
    def open_serial(cls, port: str, baudrate: int = 115200, **kw) -> LaserProjector:
        return cls(SerialTransport(port, baudrate), **kw)

    # -- plumbing --
    def _forget(self) -> None:
        self.emitting = self.wavelength_nm = self.power_mw = self.shutter_open = None

    def _request(self, text: str, *, safety_check: bool = True) -> Reply:
        try:
            rep = self.client.request(text)
        except DeviceError:
            self._forget()
            self.make_safe()
            raise
        self.estop_latched = rep.warn == "ES"
        if rep.warn in ("WD", "ES") and safety_check and self.emitting is not False:
            believed = self.emitting
            self.emitting = False
            self.shutter_open = False if rep.warn == "ES" else self.shutter_open
            if believed:
                what = "watchdog" if rep.warn == "WD" else "emergency stop"
                raise LaserSafetyError(f"the {what} switched the laser off", device="projector",
                                       command=text.encode(), received=b"")
        return rep

    def make_safe(self) -> bool:
        """Laser off and shutter closed, never raising; returns whether both were confirmed."""
        if self._making_safe:
            return False
        self._making_safe = True
        ok = True
        try:
            for text in ("EMIT OFF", "SHUTTER CLOSE"):
                try:
                    rep = self.client.request(text, timeout_s=min(self.client.timeout_s, 0.5),
                                              retries=1)
                    self.estop_latched = rep.warn == "ES"
                except (DeviceError, OSError):
                    ok = False
        finally:
            self._making_safe = False
        if ok:
            self.emitting = False
            self.shutter_open = False
        return ok

    # -- session --
    def identify(self) -> str:
        """``VER`` with the sync id; changes nothing on the device. Returns the version."""
        self.client.resync()
        self.version = self._request("VER", safety_check=False).data
        return self.version

    def connect(self) -> str:
        """Identify the device, put it in a safe state and arm its watchdog; returns ``VER``.

        The emergency-stop latch is *not* cleared here (see :meth:`reset_estop`).
        """
        self.client.resync()
        self._forget()
        rep = self._request("VER", safety_check=False)
        self.version = rep.data
        self._request("EMIT OFF", safety_check=False)
        self.emitting = False
        self._request("SHUTTER CLOSE", safety_check=False)
        self.shutter_open = False
        self._request(f"WD {self.watchdog_ms}", safety_check=False)
        self._request("CLEARWARN", safety_check=False)
        return self.version

    def reconnect(self) -> str:
        """Reopen the link and :meth:`connect` again."""
        self._forget()
        self.transport.reopen()
        return self.connect()

    def close(self, *, make_safe: bool = True) -> None:
        """Laser off, shutter closed, link closed (idempotent). ``make_safe=False`` only closes
        the link (``rig status`` is read-only; the device's watchdog still guards the laser)."""
        if self._closed:
            return
        self._closed = True
        try:
            if make_safe:
                self.make_safe()
        finally:
            self.transport.close()

    def __enter__(self) -> LaserProjector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- commands --
    def ping(self) -> str:
        """Feed the watchdog; raises LaserSafetyError after a trip. Returns the warning flag."""
        return self._request("PING").warn

    def move(self, x: int, y: int) -> None:
        """Point the beam at galvo steps ``(x, y)``, each in [0, 4095]."""
        x = check_int("LaserProjector.move", "x", x, 0, GALVO_MAX)
        y = check_int("LaserProjector.move", "y", y, 0, GALVO_MAX)
        self._request(f"GALVO {x} {y}")

    def position(self) -> tuple[int, int]:
        """The galvo position in steps."""
        rep = self._request("GALVO?")
        try:
            x, y = (int(v) for v in rep.data.split())
        except ValueError:
            raise DeviceError(f"unreadable position {rep.data!r}", device="projector",
                              command=b"GALVO?") from None
        return x, y

    def select_laser(self, wavelength_nm: int) -> None:
        """Choose the source (635, 532 or 476 nm). Switches the laser off first if it is on."""
        wl = check_choice("LaserProjector.select_laser", "wavelength_nm", wavelength_nm,
                          WAVELENGTHS_NM)
        if self.emitting is not False:
            self.laser_off()
        self._request(f"LASER {int(wl)}")
        self.wavelength_nm = int(wl)

    def set_power(self, power_mw: float) -> None:
        """Output power in mW, in (0, max_power_mw], sent with 0.01 mW resolution."""
        p = check_float("LaserProjector.set_power", "power_mw", power_mw, 0.0, self.max_power_mw,
                        lo_open=True)
        if round(p, 2) <= 0.0:
            raise RigValueError(f"LaserProjector.set_power(): power_mw must be at least 0.01 "
                                f"(sent with 0.01 mW resolution); got {power_mw!r}")
        self._request(f"POWER {p:.2f}")
        self.power_mw = round(p, 2)

    def laser_on(self) -> None:
        """Start emitting (the device refuses while a warning or e-stop is latched)."""
        self._request("EMIT ON")
        self.emitting = True

    def laser_off(self) -> None:
        self._request("EMIT OFF", safety_check=False)
        self.emitting = False

    def open_shutter(self) -> None:
        self._request("SHUTTER OPEN")
        self.shutter_open = True

    def close_shutter(self) -> None:
        self._request("SHUTTER CLOSE", safety_check=False)
        self.shutter_open = False

    def set_watchdog(self, watchdog_ms: int) -> None:
        """The device turns the laser off after ``watchdog_ms`` without a valid command."""
        ms = check_int("LaserProjector.set_watchdog", "watchdog_ms", watchdog_ms,
                       *WATCHDOG_RANGE_MS)
        self._request(f"WD {ms}", safety_check=False)
        self.watchdog_ms = ms

    def clear_warnings(self) -> None:
        """Acknowledge a watchdog trip (``WD``); the e-stop latch needs :meth:`reset_estop`."""
        self._request("CLEARWARN", safety_check=False)

    def emergency_stop(self) -> None:
        """Laser off, shutter closed, latched until :meth:`reset_estop`. Always forgets state."""
        try:
            rep = self.client.request("ESTOP", retries=max(self.client.retries, 3))
            self.estop_latched = rep.warn == "ES"
        finally:
            self.emitting = False
            self.shutter_open = False

    def reset_estop(self) -> None:
        self._request("RESET", safety_check=False)

    def status(self) -> ProjectorStatus:
        """Query everything at once (does not raise on a latched warning)."""
        rep = self._request("STATUS", safety_check=False)
        try:
            kv = dict(item.split("=", 1) for item in rep.data.split())
            st = ProjectorStatus(
                emitting=kv["emit"] == "1", wavelength_nm=int(kv["nm"]),
                power_mw=float(kv["mw"]), shutter_open=kv["shutter"] == "1", x=int(kv["x"]),
                y=int(kv["y"]), watchdog_ms=int(kv["wd"]), estop=kv["estop"] == "1",
                warn=rep.warn)
        except (KeyError, ValueError):
            raise DeviceError(f"unreadable status {rep.data!r}", device="projector",
                              command=b"STATUS") from None
        self.emitting, self.shutter_open = st.emitting, st.shutter_open
        self.wavelength_nm, self.power_mw = st.wavelength_nm, st.power_mw
        return st


__all__ = ["LaserProjector", "ProjectorStatus", "WAVELENGTHS_NM", "GALVO_MAX", "MAX_POWER_MW"]

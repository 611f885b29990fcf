"""Driver for the turntable: absolute and relative moves in degrees, home, read-back, busy polling.

The device counts motor steps (``steps_per_rev`` per turn, configured on both sides); the driver
converts degrees at this one boundary, and :meth:`Turntable.check_steps_per_rev` refuses a
configuration whose steps per revolution differ from what the device reports (``SPR?``): every
recorded angle would be wrong by their ratio. Moves are acknowledged at once with status
``BUSY``; the driver then polls ``POS?`` until ``IDLE`` and checks that the table stopped where
it was sent.
"""

from __future__ import annotations

import time

from ._checks import check_float, check_int
from .errors import ConfigError, DeviceError, DeviceRefused, DeviceTimeout, ProtocolError
from .protocol import LineClient, Reply
from .transport import SerialTransport, Transport


class Turntable:
    """A stepper turntable on a line-protocol link (rig/PROTOCOL.md, device ``turntable``).

    Args:
        transport: the link.
        steps_per_rev: motor steps per revolution, in [1, 10**9].
        timeout_s: reply timeout per try.
        retries: resends after a timeout, a bad checksum or ``RJ AGAIN``.
        poll_interval_s: pause between ``POS?`` polls while busy.
        move_timeout_s: how long a move or homing may take before :class:`DeviceTimeout`.
    """

    def __init__(self, transport: Transport, *, steps_per_rev: int, timeout_s: float = 0.5,
                 retries: int = 3, poll_interval_s: float = 0.02, move_timeout_s: float = 120.0):
        self.transport = transport
        self.steps_per_rev = check_int("Turntable", "steps_per_rev", steps_per_rev, 1, 10**9)
        self.poll_interval_s = check_float("Turntable", "poll_interval_s", poll_interval_s, 0, 10)
        self.move_timeout_s = check_float("Turntable", "move_timeout_s", move_timeout_s, 0, 86400,
                                          lo_open=True)
        self.client = LineClient(transport, device="turntable", timeout_s=timeout_s,
                                 retries=retries)
        self.version = ""
        self.homed: bool | None = None

    @classmethod
    def open_serial(cls, port: str, baudrate: int = 115200, **kw) -> Turntable:
        return cls(SerialTransport(port, baudrate), **kw)

    def _request(self, text: str) -> Reply:
        rep = self.client.request(text)
        self.homed = rep.warn != "WH"
        return rep

    def connect(self) -> str:
        """Identify the device (``VER``); returns its version string."""
        self.client.resync()
        self.version = self._request("VER").data
        return self.version

    def reconnect(self) -> str:
        self.transport.reopen()
        return self.connect()

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> Turntable:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- conversions (the one place where degrees meet steps) -----------------------------------
    def deg_to_steps(self, angle_deg: float) -> int:
        return int(round(angle_deg * self.steps_per_rev / 360.0))

    def steps_to_deg(self, steps: int) -> float:
        return steps * 360.0 / self.steps_per_rev

    # -- commands --
    def position_steps(self) -> tuple[int, bool]:
        """``(steps, busy)`` from ``POS?``."""
        rep = self._request("POS?")
        try:
            steps = int(rep.data)
        except ValueError:
            raise DeviceError(f"unreadable position {rep.data!r}", device="turntable",
                              command=b"POS?") from None
        return steps, rep.status == "BUSY"

    def device_steps_per_rev(self) -> int | None:
        """The device's steps per revolution (``SPR?``), or ``None`` when the device cannot say
        (it refuses ``SPR?`` as ``BADCMD``)."""
        try:
            rep = self._request("SPR?")
        except DeviceRefused as exc:
            if exc.reason == "BADCMD":
                return None
            raise
        try:
            spr = int(rep.data)
        except ValueError:
            spr = 0
        if spr < 1:
            raise DeviceError(f"unreadable steps per revolution {rep.data!r}", device="turntable",
                              command=b"SPR?")
        return spr

    def check_steps_per_rev(self) -> int | None:
        """Compare ``steps_per_rev`` with the device's (``SPR?``) before anything moves.

        Returns the device's value, or ``None`` when it cannot report it (nothing to compare).
        Raises :class:`~rig.errors.ConfigError` on a mismatch: moves would land at the wrong
        angles and every recorded angle would be wrong.
        """
        spr = self.device_steps_per_rev()
        if spr is not None and spr != self.steps_per_rev:
            raise ConfigError(
                f"turntable.steps_per_rev is {self.steps_per_rev}, but the turntable reports "
                f"{spr} steps per revolution (SPR?): every angle would be off by a factor "
                f"{spr / self.steps_per_rev:g}; set steps_per_rev = {spr} in rig.toml")
        return spr

    def position_deg(self) -> float:
        """The current angle in degrees, in [0, 360)."""
        return self.steps_to_deg(self.position_steps()[0])

    def is_busy(self) -> bool:
        return self.position_steps()[1]

    def wait_idle(self, timeout_s: float | None = None) -> int:
        """Poll until ``IDLE``; returns the final position in steps."""
        timeout_s = self.move_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            steps, busy = self.position_steps()
            if not busy:
                return steps
            if time.monotonic() > deadline:
                try:
                    self.stop()
                except DeviceError:
                    pass
                raise DeviceTimeout(f"still busy after {timeout_s} s (sent STOP)",
                                    device="turntable", command=b"POS?")
            time.sleep(self.poll_interval_s)

    def _finish(self, target: int, wait: bool) -> None:
        if not wait:
            return
        steps = self.wait_idle()
        if steps != target:
            raise DeviceError(f"stopped at step {steps}, not at the target {target}",
                              device="turntable")

    def home(self, wait: bool = True) -> None:
        """Find the index and set the position to 0 steps."""
        self._request("HOME")
        self._finish(0, wait)

    def move_abs(self, angle_deg: float, wait: bool = True) -> None:
        """Go to ``angle_deg`` in [0, 360) (needs a homed table)."""
        a = check_float("Turntable.move_abs", "angle_deg", angle_deg, 0.0, 360.0, hi_open=True)
        target = self.deg_to_steps(a) % self.steps_per_rev
        self._request(f"MOVE ABS {target}")
        self._finish(target, wait)

    def move_rel(self, delta_deg: float, wait: bool = True) -> None:
        """Turn by ``delta_deg`` in [-360, 360]; the position wraps modulo one revolution.

        ``MOVE REL`` is not idempotent: resent after a lost reply, a device without a reply cache
        (a real one) moves twice. So on a homed table this reads the position and sends the
        idempotent ``MOVE ABS`` to the wrapped target; on an unhomed one (``MOVE ABS`` refused) it
        sends ``MOVE REL`` exactly once, never retried: a lost reply is an error that says the
        position is unknown.
        """
        d = check_float("Turntable.move_rel", "delta_deg", delta_deg, -360.0, 360.0)
        start = self.position_steps()[0]
        delta = self.deg_to_steps(d)
        target = (start + delta) % self.steps_per_rev
        if self.homed:
            self._request(f"MOVE ABS {target}")
        else:
            try:
                rep = self.client.request(f"MOVE REL {delta}", retries=0)
            except (DeviceTimeout, ProtocolError) as exc:
                raise DeviceError(f"MOVE REL {delta} got no usable reply and is not resent (not "
                                  "idempotent): the position is unknown; home the table",
                                  device="turntable", command=exc.command,
                                  received=exc.received) from exc
            self.homed = rep.warn != "WH"
        self._finish(target, wait)

    def stop(self) -> None:
        self._request("STOP")


__all__ = ["Turntable"]

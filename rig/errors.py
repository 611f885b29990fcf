"""Error types of the rig package.

Every error a device can cause is a :class:`RigError`; those that come from a serial exchange carry
the command that was sent and the bytes that came back, so a log line says what went wrong on the
wire. Bad settings raise :class:`RigValueError` (a ``ValueError``) *before* anything is sent.
"""

from __future__ import annotations


class RigError(Exception):
    """Base class of the rig's runtime errors (devices, sessions)."""


class RigValueError(RigError, ValueError):
    """A setting outside its allowed range or set; raised before any byte is sent."""


class ConfigError(RigValueError):
    """A capture configuration (rig.toml) that cannot be used as it is."""


class DeviceError(RigError):
    """A failed exchange with a device.

    Attributes:
        device: the device's name (``"projector"``, ``"turntable"``, ``"camera"``).
        command: the command line sent (``bytes``), or ``None``.
        received: every byte received while waiting for its reply (``bytes``).
    """

    def __init__(self, message: str, *, device: str = "", command: bytes | None = None,
                 received: bytes = b""):
        self.device = device
        self.command = command
        self.received = bytes(received)
        detail = message
        if command is not None:
            detail += f"; sent {command!r}, received {self.received!r}"
        super().__init__(f"{device}: {detail}" if device else detail)


class DeviceTimeout(DeviceError):
    """No valid reply within the timeout, after every retry."""


class ProtocolError(DeviceError):
    """Replies that never passed the checksum or could not be parsed, after every retry."""


class DeviceRefused(DeviceError):
    """The device answered ``RJ`` (refused) with a reason that retrying cannot fix."""

    def __init__(self, message: str, *, reason: str = "", **kw):
        self.reason = reason
        super().__init__(message, **kw)


class DeviceDisconnected(DeviceError):
    """The serial port went away (the device or its cable disconnected)."""


class LaserSafetyError(DeviceError):
    """The projector reports that its laser was switched off behind the host's back
    (watchdog or emergency stop), or the laser state could not be made certain."""


class CameraError(RigError):
    """A camera that failed to open, configure or deliver a frame."""


class CameraTimeout(CameraError):
    """No frame arrived within the fetch timeout."""


class DiskFullError(RigError):
    """The session's disk has no room for the next frame."""


class EmergencyStop(BaseException):
    """``rig estop`` stopped a running capture (SIGUSR1): ESTOP was sent at once.

    A ``BaseException`` like ``KeyboardInterrupt``, so no ``except Exception`` can swallow it; every
    ``finally`` (laser off) still runs. ``confirmed`` says whether the device acknowledged ESTOP.
    """

    def __init__(self, confirmed: bool):
        self.confirmed = confirmed
        super().__init__("emergency stop requested" + ("" if confirmed else
                                                       " (ESTOP not acknowledged)"))

"""Byte links to devices: a small interface, and its pyserial implementation.

The drivers only need four things from a link: write a command, read one line with a deadline,
throw away whatever is waiting (stale replies), and close/reopen. Real serial ports,
pseudo-terminals (the emulators) and the scripted transport of :mod:`rig.testing` all provide them.
"""

from __future__ import annotations

import abc
import errno
import os
import termios
import time


class PortNotFound(FileNotFoundError):
    """The serial port's path does not exist (ENOENT)."""

    def __str__(self) -> str:
        return str(self.strerror)


class Transport(abc.ABC):
    """Interface of a byte link. ``readline`` never raises on a timeout: it returns what came."""

    @abc.abstractmethod
    def write(self, data: bytes) -> None:
        """Send ``data`` (all of it)."""

    @abc.abstractmethod
    def readline(self, timeout_s: float) -> bytes:
        """Bytes up to and including ``b"\\n"``, or fewer (maybe none) after ``timeout_s``."""

    @abc.abstractmethod
    def reset_input_buffer(self) -> None:
        """Throw away every byte received and not yet read (stale replies)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the link."""

    @abc.abstractmethod
    def reopen(self) -> None:
        """Close the link if open and open it again (after a disconnect)."""

    @property
    def name(self) -> str:
        return type(self).__name__


class SerialTransport(Transport):
    """A serial port through pyserial (8-N-1, no flow control, like Zaber ASCII and grbl).

    Args:
        port: device path (``/dev/ttyUSB0``; the emulators' symlinks) or a pyserial URL. Opened
            exclusively (``flock``): a second program cannot talk to a device in use.
        baudrate: line speed; ignored by pseudo-terminals.
        slice_s: the granularity of reads: ``readline`` polls in slices this long.
    """

    def __init__(self, port: str, baudrate: int = 115200, *, slice_s: float = 0.01,
                 write_timeout_s: float = 1.0):
        self.port = str(port)
        self.baudrate = int(baudrate)
        self.slice_s = float(slice_s)
        self.write_timeout_s = float(write_timeout_s)
        self._buf = bytearray()
        self._ser = None
        self.reopen()

    @property
    def name(self) -> str:
        return self.port

    def reopen(self) -> None:
        import serial

        self.close()
        self._buf.clear()
        if "://" not in self.port and not os.path.exists(self.port):
            raise PortNotFound(errno.ENOENT, f"no serial port {self.port} (device not connected, "
                               "or a wrong path)")
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate,
                                              timeout=self.slice_s,
                                              write_timeout=self.write_timeout_s,
                                              exclusive=True)
        except (serial.SerialException, ValueError) as exc:
            raise OSError(f"could not open {self.port}: {exc}") from exc

    def _port(self):
        if self._ser is None:
            raise OSError(f"{self.port} is closed")
        return self._ser

    def write(self, data: bytes) -> None:
        import serial

        try:
            self._port().write(data)
            self._port().flush()
        except (serial.SerialException, termios.error) as exc:
            raise OSError(f"write to {self.port} failed: {exc}") from exc

    def readline(self, timeout_s: float) -> bytes:
        import serial

        ser = self._port()
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl + 1])
                del self._buf[:nl + 1]
                return line
            if time.monotonic() >= deadline:
                line = bytes(self._buf)
                self._buf.clear()
                return line
            try:
                # read(1) returns once a byte arrives (or after slice_s); then take the rest.
                chunk = ser.read(1)
                if chunk:
                    waiting = ser.in_waiting
                    if waiting:
                        chunk += ser.read(waiting)
            except (serial.SerialException, termios.error) as exc:
                raise OSError(f"read from {self.port} failed: {exc}") from exc
            self._buf += chunk

    def reset_input_buffer(self) -> None:
        import serial

        self._buf.clear()
        try:
            self._port().reset_input_buffer()
        except (serial.SerialException, OSError, termios.error) as exc:
            raise OSError(f"flush of {self.port} failed: {exc}") from exc

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # closing a dead port must not raise
                pass
            self._ser = None

"""Test helpers: a scripted transport that plays a device from (command, reply) pairs.

After pymeasure's ``expected_protocol``: each write must equal the next scripted command exactly,
its reply lines are then what the driver reads, and leaving the block with unused pairs or unread
reply bytes fails the test. No time passes: a missing reply reads as an immediate timeout.

Example::

    with expected_protocol(Turntable, [(b"/00 VER:..\\r\\n", b"@00 OK IDLE -- ...\\r\\n")],
                           steps_per_rev=36000) as tt:
        tt.connect()
"""

from __future__ import annotations

import contextlib

from .transport import Transport


class ScriptedTransport(Transport):
    """A transport that checks every write against a script.

    Args:
        pairs: ``(command, reply)`` with ``command`` the exact bytes expected and ``reply`` the
            bytes delivered after it: ``None`` (no reply), ``bytes``, or a list of ``bytes`` chunks.
    """

    def __init__(self, pairs):
        self.pairs = list(pairs)
        self.done = 0
        self._buf = bytearray()
        self.flushes = 0
        self.closed = False
        self.reopened = 0

    def write(self, data: bytes) -> None:
        if not self.pairs:
            raise AssertionError(f"unexpected write {bytes(data)!r}: the script is used up "
                                 f"after {self.done} pairs")
        want, reply = self.pairs[0]
        if bytes(data) != want:
            raise AssertionError(f"pair {self.done}: expected write {want!r}, got {bytes(data)!r}")
        self.pairs.pop(0)
        self.done += 1
        if reply is None:
            return
        for chunk in [reply] if isinstance(reply, bytes | bytearray) else reply:
            self._buf += chunk

    def readline(self, timeout_s: float) -> bytes:
        nl = self._buf.find(b"\n")
        end = len(self._buf) if nl < 0 else nl + 1
        line = bytes(self._buf[:end])
        del self._buf[:end]
        return line

    def reset_input_buffer(self) -> None:
        self.flushes += 1
        self._buf.clear()

    def close(self) -> None:
        self.closed = True

    def reopen(self) -> None:
        self.reopened += 1
        self.closed = False
        self._buf.clear()

    def check_all_used(self) -> None:
        """Fail on leftovers: unsent scripted commands or reply bytes nobody read."""
        if self.pairs:
            raise AssertionError(f"{len(self.pairs)} scripted pairs left over, next "
                                 f"{self.pairs[0][0]!r}")
        if self._buf:
            raise AssertionError(f"reply bytes left unread: {bytes(self._buf)!r}")


@contextlib.contextmanager
def expected_protocol(driver_cls, pairs, **kwargs):
    """Yield ``driver_cls(ScriptedTransport(pairs), **kwargs)``; fail on leftovers at exit."""
    transport = ScriptedTransport(pairs)
    driver = driver_cls(transport, **kwargs)
    yield driver
    transport.check_all_used()

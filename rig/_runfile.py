"""The control channel of a running capture: a run file per projector port.

``rig capture`` holds the serial ports exclusively, so ``rig estop`` cannot reach the projector
while a capture runs. Instead the capture keeps ``RUN_DIR/capture-<key>.json`` (key: a hash of the
projector port's absolute path) open and ``flock``-ed, with its pid inside, and handles SIGUSR1 by
sending ESTOP at once and stopping. ``rig estop`` finds the file, checks that its lock is held (a
file left by a killed capture is not locked, so a reused pid is never signalled), and signals it.

``RUN_DIR`` is ``$RIG_RUN_DIR`` or ``<tmp>/rig-run-<uid>``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import tempfile
from pathlib import Path


def run_dir() -> Path:
    env = os.environ.get("RIG_RUN_DIR")
    return Path(env) if env else Path(tempfile.gettempdir()) / f"rig-run-{os.getuid()}"


def run_file(port: str) -> Path:
    key = hashlib.sha1(os.path.abspath(str(port)).encode()).hexdigest()[:16]
    return run_dir() / f"capture-{key}.json"


class RunFile:
    """Held by a running capture: ``acquire()`` then ``release()``."""

    def __init__(self, port: str):
        self.port = str(port)
        self.path = run_file(port)
        self._fd = -1

    def acquire(self, info: dict) -> None:
        """Lock the run file and write ``info`` (with the pid) into it. Raises ``BlockingIOError``
        when another live capture holds it."""
        self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise BlockingIOError(errno.EWOULDBLOCK, f"{self.path} is locked") from None
        data = json.dumps({"pid": os.getpid(), "port": os.path.abspath(self.port), **info})
        os.ftruncate(fd, 0)
        os.pwrite(fd, data.encode() + b"\n", 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            os.close(self._fd)
            self._fd = -1


def find_capture(port: str) -> dict | None:
    """The run file's contents if a live capture holds it, else ``None``."""
    path = run_file(port)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:  # locked: a capture holds it
            raw = os.pread(fd, 4096, 0)
            try:
                info = json.loads(raw)
            except ValueError:
                return None  # being written this very moment
            return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None
        return None  # nobody holds it: left by a killed capture
    finally:
        os.close(fd)

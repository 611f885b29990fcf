"""Capture sessions: run a plan against the rig, one EXR per frame plus an append-only manifest.

Session folder (see docs/rig.md)::

    SESSION/
      session.json      format, plan summary, frame count, the plan's identity (checked on resume)
      rig.toml          the configuration the session was started with
      calibration/      copies of the files named in session.calibration
      manifest.jsonl    one JSON line per *finished* frame, appended after its EXR is in place
      events.jsonl      faults, recoveries, pauses, starts and stops
      frames/NNNN/IIIIIIII.exr   frame I (10,000 per folder)
      tmp/              frames being written (emptied on start)

A frame is finished when its manifest line is complete. The EXR is renamed into place before the
line is appended, so after a kill -9 at any instant a frame either has its line (and its file) or
is taken again, and its file is replaced atomically: nothing is lost and nothing is repeated.

Frames are written by one background thread from a bounded queue (:class:`_Writer`), so the camera
keeps its frame rate while the previous unit is compressed and synced; the writer renames a unit's
EXRs into place, syncs the folder, then appends their lines, in capture order.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from pathlib import Path, PurePosixPath

import numpy as np

from torchsss.io.files import atomic_write, fsync_path, write_text

from . import frames as frameio
from ._runfile import RunFile, find_capture
from .camera import EmulatedCamera, GenICamCamera
from .config import RigConfig
from .errors import CameraError, DeviceError, DeviceRefused, EmergencyStop, RigError
from .plan import Plan, Unit, format_duration
from .projector import LaserProjector
from .turntable import Turntable

SESSION_FORMAT = "rig-session/1"
FRAMES_PER_DIR = 10000
#: What a session folder holds before its session.json is written (a kill -9 at that moment
#: leaves only these; the next run starts the session afresh).
_PRE_SESSION = ("calibration", "rig.toml")


class SessionError(RigError):
    """A session that cannot start or go on (bad folder, fatal device state, too many faults)."""


class ManifestError(SessionError):
    """A manifest that does not match its plan (a duplicate or out-of-range frame)."""


class DeviceLostError(SessionError, DeviceError):
    """The session gave up after ``max_consecutive_failures`` device failures in a row (a device
    error: the CLI exits 1). The message says what is known about the laser."""


def read_session_meta(folder) -> dict:
    """``folder/session.json`` as a dict, checked; a one-line :class:`SessionError` when it is
    missing, truncated or not a session's."""
    path = Path(folder) / "session.json"
    try:
        meta = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise SessionError(f"{folder} holds no session (no {path.name})") from None
    except IsADirectoryError:
        raise SessionError(f"{path} is a folder, not a session file") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise SessionError(f"{path} is damaged (truncated or not JSON: {exc}); it is written "
                           "once, when the session starts: restore it from a backup (the "
                           "frames and manifest.jsonl are untouched)") from None
    if not isinstance(meta, dict) or meta.get("format") != SESSION_FORMAT:
        raise SessionError(f"{path}: not a {SESSION_FORMAT} session")
    for key, kind in (("session_id", str), ("frames", int), ("plan_identity", str)):
        v = meta.get(key)
        if not isinstance(v, kind) or isinstance(v, bool) or (kind is int and v < 0):
            raise SessionError(f"{path}: {key} must be a {'count' if kind is int else 'string'}; "
                               f"got {v!r}")
    return meta


def _manifest_line(folder: Path, n_frames: int, line_no: int, line: bytes) -> dict:
    """Parse manifest line ``line_no`` (1-based); :class:`ManifestError` naming the line when it
    is not a frame record or its ``file`` is not a relative path inside the session folder (the
    file is never opened then)."""
    where = f"{folder / 'manifest.jsonl'} line {line_no}"
    try:
        rec = json.loads(line)
    except ValueError as exc:
        raise ManifestError(f"{where}: not a JSON record ({exc})") from None
    i = rec.get("i") if isinstance(rec, dict) else None
    if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < n_frames:
        raise ManifestError(f"{where}: i must be a frame index in [0, {n_frames}); got {i!r}")
    rel = rec.get("file")
    if not isinstance(rel, str) or not rel:
        raise ManifestError(f"{where}: file must be a relative path; got {rel!r}")
    pp = PurePosixPath(rel)
    if pp.is_absolute() or "\\" in rel or ".." in pp.parts or (len(rel) > 1 and rel[1] == ":"):
        raise ManifestError(f"{where}: file must be a relative path inside the session folder; "
                            f"got {rel!r}")
    try:
        inside = os.path.realpath(folder / rel).startswith(os.path.realpath(folder) + os.sep)
    except (OSError, ValueError):
        inside = False
    if not inside:
        raise ManifestError(f"{where}: file must point inside the session folder; got {rel!r} "
                            "(resolves outside)")
    return rec


def _check_frame(folder: Path, rec: dict, *, read: bool = True) -> str | None:
    """Why the frame of manifest record ``rec`` is not good (``None`` when it is): its file is
    not where the plan puts it, is missing, unreadable, or fails its checksum."""
    want = _frame_relpath(rec["i"])
    if rec["file"] != want:
        return f"listed as {rec['file']!r}, not {want!r}"
    path = folder / want
    if not read:
        return None if path.is_file() else "file missing"
    if not path.exists():
        return "file missing"
    try:
        _, hdr = frameio.read_frame(path)
    except (frameio.FrameFileError, OSError) as exc:
        return str(exc)
    if hdr.get("frame_index") != rec["i"] or hdr.get("pixels_crc32") != rec.get("crc32"):
        return "header does not match the manifest (frame index or checksum)"
    return None


# -- manifest --
class Manifest:
    """Append-only JSON lines, one per finished frame, each starting ``{"i":<index>,``.

    Loading reads only the indices (fast at 10**6 lines) and cuts off a torn last line (a kill
    during the append); appending writes one line with one ``write`` on an ``O_APPEND`` file and
    cuts the file back if the write fails (a full disk), so the file only ever holds whole lines.
    """

    def __init__(self, path: str | os.PathLike, n_frames: int, *, fsync: bool = True):
        self.path = Path(path)
        self.n_frames = int(n_frames)
        self.fsync = fsync
        self._fd = -1

    def load(self) -> np.ndarray:
        """The done-bitmap ``(n_frames,)`` bool. Repairs a torn tail."""
        done = np.zeros(self.n_frames, dtype=bool)
        if not self.path.exists():
            self.path.touch()
            return done
        raw = self.path.read_bytes()
        end = raw.rfind(b"\n") + 1
        if end < len(raw):
            with open(self.path, "r+b") as f:
                f.truncate(end)
        idx = self.indices(raw[:end])
        if idx.size:
            if idx.min() < 0 or idx.max() >= self.n_frames:
                raise ManifestError(f"{self.path}: frame index out of the plan's range")
            counts = np.bincount(idx, minlength=self.n_frames)
            if counts.max() > 1:
                raise ManifestError(f"{self.path}: frame {int(counts.argmax())} is listed "
                                    f"{int(counts.max())} times")
            done[idx] = True
        return done

    @staticmethod
    def indices(raw: bytes) -> np.ndarray:
        out = []
        for n, line in enumerate(raw.split(b"\n"), 1):
            if not line:
                continue
            if not line.startswith(b'{"i":'):
                raise ManifestError(f"manifest line {n} does not start with {{\"i\": "
                                    f"{line[:40]!r}")
            try:
                out.append(int(line[5:line.index(b",")]))
            except ValueError:
                raise ManifestError(f"manifest line {n}: no frame index: {line[:40]!r}") from None
        return np.asarray(out, dtype=np.int64)

    @staticmethod
    def records(path: str | os.PathLike):
        with open(path, "rb") as f:
            for line in f:
                if line.endswith(b"\n"):
                    yield json.loads(line)

    def open(self) -> None:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def append(self, records: list[dict]) -> None:
        """Append whole lines for ``records`` in one write (then fsync if configured)."""
        line = "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records).encode()
        size = os.fstat(self._fd).st_size
        try:
            n = os.write(self._fd, line)
            if n != len(line):
                raise OSError(errno.ENOSPC, f"short write to {self.path}")
            if self.fsync:
                os.fsync(self._fd)
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, size)
            raise


# -- devices --
class Rig:
    """The projector, turntable and camera of a configuration, connected and closed together."""

    def __init__(self, projector: LaserProjector, turntable: Turntable, camera):
        self.projector, self.turntable, self.camera = projector, turntable, camera

    @classmethod
    def from_config(cls, cfg: RigConfig) -> Rig:
        p, t, c = cfg.projector, cfg.turntable, cfg.camera
        projector = LaserProjector.open_serial(p.port, p.baudrate, timeout_s=p.timeout_s,
                                               retries=p.retries, watchdog_ms=p.watchdog_ms,
                                               max_power_mw=p.max_power_mw)
        try:
            turntable = Turntable.open_serial(
                t.port, t.baudrate, steps_per_rev=t.steps_per_rev, timeout_s=t.timeout_s,
                retries=t.retries, poll_interval_s=t.poll_interval_s,
                move_timeout_s=t.move_timeout_s)
        except BaseException:
            projector.close()
            raise
        try:
            if c.kind == "emulated":
                camera = EmulatedCamera(c.scene, width=c.width, height=c.height,
                                        saturation=c.saturation, frame_rate_hz=c.frame_rate_hz,
                                        pace=c.pace, drop_rate=c.drop_rate, seed=c.seed)
            else:
                camera = GenICamCamera(c.cti, serial_number=c.serial_number, width=c.width,
                                       height=c.height, pixel_format=c.pixel_format,
                                       trigger_source=c.trigger_source)
        except BaseException:
            projector.close()
            turntable.close()
            raise
        return cls(projector, turntable, camera)

    def connect(self, *, reopen: bool = False) -> None:
        if reopen:
            self.projector.transport.reopen()
            self.turntable.transport.reopen()
            with contextlib.suppress(Exception):
                self.camera.close()
        self.projector.connect()
        self.turntable.connect()
        self.camera.open()

    def close(self) -> None:
        try:
            self.projector.close()  # laser off, shutter closed
        finally:
            try:
                self.turntable.close()
            finally:
                with contextlib.suppress(Exception):
                    self.camera.close()


# -- progress --
class Progress:
    """A one-line progress bar: frames, frames per second (last ~10 s) and time left."""

    def __init__(self, total: int, done: int, stream=sys.stderr, *, interval_s: float = 0.5):
        self.total, self.done, self.stream = total, done, stream
        self.interval_s = interval_s
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._hist: list[tuple[float, int]] = [(time.monotonic(), done)]
        self._last = 0.0

    def fps(self) -> float:
        t0, n0 = self._hist[0]
        t1, n1 = self._hist[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0

    def line(self) -> str:
        fps = self.fps()
        left = (self.total - self.done) / fps if fps > 0 else float("nan")
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(frac * 30)
        eta = format_duration(left) if left == left else "?"
        return (f"[{bar:<30}] {self.done}/{self.total} {100 * frac:5.1f}% "
                f"{fps:6.1f} fps  ETA {eta}")

    def update(self, done: int, *, force: bool = False) -> None:
        self.done = done
        now = time.monotonic()
        self._hist.append((now, done))
        while len(self._hist) > 2 and now - self._hist[0][0] > 10.0:
            self._hist.pop(0)
        interval = self.interval_s if self.tty else max(self.interval_s, 10.0)
        if force or now - self._last >= interval:
            self._last = now
            end = "\r" if self.tty else "\n"
            self.stream.write(self.line() + end)
            self.stream.flush()

    def close(self) -> None:
        self.update(self.done, force=True)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# -- the frame writer --
class _Aborted(Exception):
    """The writer was told to stop while it waited for disk space."""


class _Writer:
    """One background thread that stores units (``Session._store_unit``) in order, from a queue
    bounded to ``max_frames`` frames (a larger unit is taken alone). Its errors are raised in the
    capturing thread by :meth:`check`, :meth:`put` and :meth:`close`."""

    def __init__(self, store, *, max_frames: int = 32):
        self.store = store
        self.max_frames = int(max_frames)
        self.cond = threading.Condition()
        self.items: collections.deque = collections.deque()
        self.queued = 0
        self.error: BaseException | None = None
        self.paused = False  # waiting for disk space
        self.stop = threading.Event()
        self._closing = False
        self.thread = threading.Thread(target=self._run, name="rig-writer", daemon=True)
        self.thread.start()

    def check(self) -> None:
        if self.error is not None:
            err, self.error = self.error, None
            raise err

    def ready(self, n: int) -> bool:
        """Room for ``n`` more frames and not paused for disk space."""
        with self.cond:
            return self.error is not None or (
                not self.paused and (self.queued == 0 or self.queued + n <= self.max_frames))

    def wait(self, n: int, timeout_s: float) -> bool:
        with self.cond:
            self.cond.wait_for(lambda: self.error is not None or (
                not self.paused and (self.queued == 0 or self.queued + n <= self.max_frames)),
                timeout_s)
        self.check()
        return self.ready(n)

    def put(self, caps: list) -> None:
        with self.cond:
            self.check()
            self.items.append(caps)
            self.queued += len(caps)
            self.cond.notify_all()

    def set_paused(self, paused: bool) -> None:
        with self.cond:
            self.paused = paused
            self.cond.notify_all()

    def idle(self) -> bool:
        with self.cond:
            return self.queued == 0 or self.error is not None

    def _run(self) -> None:
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.items or self._closing or self.stop.is_set())
                if self.stop.is_set() or not self.items:
                    return
                caps = self.items[0]
            try:
                self.store(caps)
            except _Aborted:
                return
            except BaseException as exc:  # handed to the capturing thread
                with self.cond:
                    self.error = exc
                    self.cond.notify_all()
                return
            with self.cond:
                self.items.popleft()
                self.queued -= len(caps)
                self.cond.notify_all()

    def close(self, *, drain: bool, timeout_s: float = 60.0) -> None:
        """``drain``: store what is queued, then raise any error. Else (the session is stopping
        on an error) store what is queued unless paused for disk space, within ``timeout_s``,
        then stop after the current unit; what is left is not in the manifest, and a resume
        takes it again."""
        if not drain:
            with self.cond:
                self.cond.wait_for(lambda: self.queued == 0 or self.paused
                                   or self.error is not None, timeout_s)
        with self.cond:
            self._closing = True
            if not drain:
                self.stop.set()
            self.cond.notify_all()
        self.thread.join()
        if drain:
            self.check()


# -- the session --
def _frame_relpath(i: int) -> str:
    return f"frames/{i // FRAMES_PER_DIR:04d}/{i:08d}.exr"


class Session:
    """Run (or resume) a capture plan into a session folder.

    Args:
        folder: the session folder (created, or resumed with ``resume=True``).
        config: the checked configuration.
        resume: continue an existing session; without it an existing session is an error.
            Frames listed in the manifest whose file is missing or fails its checksum are taken
            again (their lines are dropped first).
        read_back: with ``resume``, read back every listed frame and check its checksum (False:
            only check that each file exists).
        rig: devices to use (default: built from ``config`` with :meth:`Rig.from_config`).
        stream: where the progress bar and operator messages go.
    """

    def __init__(self, folder, config: RigConfig, *, resume: bool = False, rig: Rig | None = None,
                 stream=sys.stderr, progress: bool = True, read_back: bool = True):
        self.folder = Path(folder)
        self.cfg = config
        self.plan = Plan(config.plan)
        self.resume = resume
        self.rig = rig
        self._own_rig = rig is None
        self.stream = stream
        self.show_progress = progress
        self.read_back = read_back
        self.manifest = Manifest(self.folder / "manifest.jsonl", len(self.plan),
                                 fsync=config.session.fsync)
        # Hooks (tests replace them to simulate a full disk).
        self.disk_free = lambda: shutil.disk_usage(self.folder).free
        self.write_frame = frameio.write_frame
        self.done: np.ndarray | None = None
        self.failures = 0
        #: ``faults``: device failures recovered by reconnecting (``recoveries``: reconnects);
        #: ``resent``: commands answered only after resending (lost, garbled, late replies).
        self.stats = {"captured": 0, "faults": 0, "pauses": 0, "recoveries": 0, "resent": 0,
                      "retaken": 0}
        #: Whether the laser is known off: EMIT OFF acknowledged, no EMIT ON sent since.
        self._laser_off_confirmed = False
        self._spr_checked = False
        self._connected = False
        self._angle_at: int | None = None
        self._lock_fd = -1
        self._events = None
        self._dirs: set[str] = set()
        self.session_id = ""
        self._writer: _Writer | None = None
        self._out_lock = threading.RLock()
        self._runfile: RunFile | None = None
        self._estopping = False
        #: Frames queued for the writer at most (about 40 MB at 640 x 480).
        self.max_queued_frames = 32

    # -- folder --
    def _say(self, msg: str) -> None:
        with self._out_lock:
            self.stream.write(msg + "\n")
            self.stream.flush()

    def _log(self, kind: str, **fields) -> None:
        """One line in events.jsonl. A diagnostic: a full disk (or any write error) must not
        stop the session, so it loses the line instead."""
        if self._events is None:
            return
        rec = {"t": round(time.time(), 6), "event": kind, **fields}
        with self._out_lock:
            try:
                self._events.write(json.dumps(rec) + "\n")
                self._events.flush()
            except (OSError, ValueError, RuntimeError):
                pass

    def _identity(self) -> str:
        return hashlib.sha256(self.cfg.plan_identity().encode()).hexdigest()

    def _lock(self) -> None:
        f = self.folder
        self._lock_fd = os.open(f / "session.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock_fd)
            self._lock_fd = -1
            raise SessionError(f"another rig capture is writing {f}") from None

    def _no_frame_taken(self) -> bool:
        try:
            return b"\n" not in self.manifest.path.read_bytes()
        except FileNotFoundError:
            return True

    def _prepare(self) -> None:
        try:
            self._prepare_folder()
        except BaseException:
            self._release()
            raise

    def _prepare_folder(self) -> None:
        f = self.folder
        meta_path = f / "session.json"
        restart = False
        if meta_path.exists():
            self._lock()
            # A session that holds no frame yet (say, refused at its first connect for a
            # turntable steps_per_rev mismatch) starts afresh with this configuration, with or
            # without --resume: nothing is lost.
            restart = self._no_frame_taken()
            if not restart:
                meta = read_session_meta(f)
                if not self.resume:
                    raise SessionError(f"{f} already holds a session; pass --resume to continue "
                                       "it")
                if meta.get("plan_identity") != self._identity():
                    raise SessionError(f"the plan in {self.cfg.path or 'the configuration'} "
                                       f"differs from the one {f} was started with (see "
                                       f"{f}/rig.toml)")
                self.session_id = meta["session_id"]
        if restart or not meta_path.exists():
            if f.exists() and not f.is_dir():
                raise SessionError(f"{f} is a file, not a session folder")
            if f.exists() and not restart:
                left = [p.name for p in f.iterdir()
                        if p.name not in _PRE_SESSION
                        and not p.name.startswith((".rig.toml.", ".session.json."))]
                if left:
                    raise SessionError(f"{f} exists, is not empty and holds no session")
            try:
                f.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise SessionError(f"cannot create the session folder {f}: "
                                   f"{exc.strerror or exc}") from None
            self.session_id = uuid.uuid4().hex[:12]
            calib = f / "calibration"
            if calib.exists():  # left by a run killed before session.json
                shutil.rmtree(calib)
            calib.mkdir()
            for src in self.cfg.session.calibration:
                try:
                    shutil.copy2(src, calib / Path(src).name)
                except OSError as exc:
                    raise SessionError(f"cannot copy calibration file {src}: {exc}") from None
            write_text(f / "rig.toml", self.cfg.text)
            c = self.cfg.camera
            meta = {"format": SESSION_FORMAT, "session_id": self.session_id,
                    "created_unix": f"{time.time():.6f}", "frames": len(self.plan),
                    "plan_identity": self._identity(),
                    "plan": json.loads(self.cfg.plan_identity()),
                    "camera": {"kind": c.kind, "width": c.width, "height": c.height},
                    "frame_channels": ["Y"], "units": "counts (linear)",
                    "manifest": "manifest.jsonl", "frames_per_dir": FRAMES_PER_DIR}
            write_text(meta_path, json.dumps(meta, indent=2) + "\n")
        if self._lock_fd < 0:
            self._lock()
        tmp = f / "tmp"
        if tmp.exists():
            shutil.rmtree(tmp)  # half-written frames of a killed run
        tmp.mkdir()
        self.done = self.manifest.load()
        self._events = open(f / "events.jsonl", "a", encoding="utf-8")
        if restart:
            self._log("restart", reason="the session held no frame yet", session_id=self.session_id)
        if self.resume and self.done.any():
            self._check_taken()
        self.manifest.open()

    def _check_taken(self) -> None:
        """Resume: drop the manifest lines of frames whose file is missing, is not where the
        plan puts it, or fails its checksum, so that they are taken again."""
        f = self.folder
        raw = self.manifest.path.read_bytes()
        lines = raw.split(b"\n")[:-1]  # load() left whole lines only
        if self.read_back:
            self._say(f"rig capture: checking the {len(lines)} frames already taken "
                      "(--no-read skips reading them back)")
        bad: dict[int, str] = {}
        for n, line in enumerate(lines, 1):
            try:
                rec = _manifest_line(f, len(self.plan), n, line)
            except ManifestError as exc:
                bad[n] = str(exc)
                continue
            why = _check_frame(f, rec, read=self.read_back)
            if why is not None:
                bad[n] = f"frame {rec['i']}: {why}"
        if not bad:
            return
        keep = [line + b"\n" for n, line in enumerate(lines, 1) if n not in bad]
        idx = Manifest.indices(b"".join(keep))
        with atomic_write(self.manifest.path, "wb", tmp_dir=f / "tmp",
                          fsync=self.cfg.session.fsync) as out:
            out.write(b"".join(keep))
        self.done[:] = False
        self.done[idx] = True
        self.stats["retaken"] = len(bad)
        for n, why in bad.items():
            self._log("retake", line=n, reason=why)
        first = sorted(bad)[:5]
        self._say(f"rig capture: {len(bad)} frames listed in the manifest are missing or damaged "
                  f"and are taken again (manifest lines {', '.join(map(str, first))}"
                  + (", ..." if len(bad) > 5 else "") + f"; reasons in {f / 'events.jsonl'})")

    def _release(self) -> None:
        self.manifest.close()
        if self._events is not None:
            self._events.close()
            self._events = None
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    # -- devices --
    def _connect(self) -> None:
        if self.rig is None:
            try:
                self.rig = Rig.from_config(self.cfg)
            except FileNotFoundError as exc:
                # A port or scene path that does not exist at the start is a configuration
                # error, not a fault to retry (a port that vanishes later is retried).
                raise SessionError(f"cannot open the devices: {exc}") from None
            except OSError as exc:
                raise DeviceError(f"cannot open the devices: {exc}") from exc
            self._watch_links()
            self.rig.connect()
        else:
            self._watch_links()
            try:
                # After any failure (even one during the very first connect) the links may be
                # dead: reopen them.
                self.rig.connect(reopen=self._had_connection or self.failures > 0)
            except OSError as exc:
                raise DeviceError(f"cannot reopen the devices: {exc}") from exc
        self._had_connection = True
        self._laser_off_confirmed = True  # connect() had EMIT OFF and SHUTTER CLOSE acknowledged
        if not self._spr_checked:  # before anything moves (a ConfigError is not retried)
            spr = self.rig.turntable.check_steps_per_rev()
            self._spr_checked = True
            if spr is None:
                want = self.cfg.turntable.steps_per_rev
                self._log("steps_per_rev unverified", steps_per_rev=want)
                self._say("rig capture: warning: the turntable cannot report its steps per "
                          f"revolution (SPR?); trusting turntable.steps_per_rev = {want}")
        self._check_estop()  # connect()'s replies carry the latch: before any motion
        if not self.rig.turntable.homed:
            self.rig.turntable.home()
            self._log("homed")
        self._connected = True
        self._angle_at = None

    _had_connection = False

    def _watch_links(self) -> None:
        for dev in (self.rig.projector, self.rig.turntable):
            dev.client.on_recovered = self._on_recovered

    def _on_recovered(self, device: str, text: str, problems: list[str]) -> None:
        """A command answered only after resending: count and log the recovery."""
        self.stats["resent"] += 1
        self._log("recovered", device=device, command=text, resends=len(problems),
                  problems=problems)

    def _check_estop(self, *, ask: bool = False) -> None:
        """SessionError if the projector's e-stop is latched; ``ask`` pings it first (fresh)."""
        p = self.rig.projector
        if ask:
            p.ping()  # a LaserSafetyError for ES is turned into the SessionError in _run_unit
        if p.estop_latched:
            self._log("estop", error="the projector reports its e-stop latched (ES)")
            raise SessionError("the projector's emergency stop is latched; make the rig safe, "
                               "run `rig estop --reset`, then resume")

    def _dark(self) -> None:
        p = self.rig.projector
        if p.emitting is not False:
            p.laser_off()
            self._laser_off_confirmed = True
        if p.shutter_open is not False:
            p.close_shutter()

    def _light(self, wavelength_nm: int) -> None:
        p = self.rig.projector
        if p.wavelength_nm != wavelength_nm:
            p.select_laser(wavelength_nm)
        if p.power_mw != round(self.cfg.plan.power_mw, 2):
            p.set_power(self.cfg.plan.power_mw)
        if p.shutter_open is not True:
            p.open_shutter()
        if p.emitting is not True:
            self._laser_off_confirmed = False
            p.laser_on()

    def _capture(self, unit: Unit, todo: list[int]) -> list:
        rig = self.rig
        angle = self.plan.angles[unit.angle_index]
        if self._angle_at != unit.angle_index:
            self._dark()  # no beam sweeping over the object while it turns
            self._check_estop(ask=True)  # never turn the table while the e-stop is latched
            rig.turntable.move_abs(angle)
            self._angle_at = unit.angle_index
        steps = rig.turntable.deg_to_steps(angle) % rig.turntable.steps_per_rev
        light = unit.kind == "light"
        if light:
            self._light(self.plan.wavelengths[unit.wavelength_index])
            rig.projector.move(*self.plan.points[unit.point_index])
        else:
            self._dark()
        # A bracket may be longer than the watchdog (settling and each exposure are at most half
        # of it, see config): before each exposure, feed it once a quarter of it has passed
        # without a command.
        feed_s = self.cfg.projector.watchdog_ms / 4000.0
        t_cmd = time.monotonic()
        if light and self.cfg.plan.settle_ms:
            time.sleep(self.cfg.plan.settle_ms / 1000.0)
        out = []
        for i in todo:
            if light and time.monotonic() - t_cmd > feed_s:
                rig.projector.ping()  # raises LaserSafetyError if the beam went off meanwhile
                t_cmd = time.monotonic()
            spec = self.plan.spec(i)
            t0 = time.time()
            frame = rig.camera.grab(spec.exposure_ms, self.cfg.camera.fetch_timeout_s)
            out.append((spec, frame, t0, time.time(), steps))
        if light:
            rig.projector.ping()  # raises LaserSafetyError if the beam went off meanwhile
        return out

    def _fault(self, exc: Exception) -> None:
        self.failures += 1
        self.stats["faults"] += 1
        self._connected = False
        self._angle_at = None
        self._log("fault", error=f"{type(exc).__name__}: {exc}", consecutive=self.failures)
        if self.rig is not None and self.rig.projector.make_safe():
            self._laser_off_confirmed = True
        limit = self.cfg.session.max_consecutive_failures
        if self.failures > limit:
            laser = self._laser_state()
            self._log("gave up", failures=self.failures, laser=laser)
            raise DeviceLostError(f"stopped after {self.failures} consecutive device failures; "
                                  f"{laser}; last: {exc}. Fix the cause, then run again with "
                                  "--resume")
        if self.failures >= 3:
            self._say(f"rig capture: fault {self.failures}/{limit}: {exc}")
        time.sleep(min(0.05 * 2 ** (self.failures - 1), 2.0))

    def _laser_state(self) -> str:
        """What is known about the laser, for the message when the session gives up."""
        if self._laser_off_confirmed:
            return "laser confirmed off (EMIT OFF acknowledged after the last EMIT ON)"
        if self.rig is None or not self._had_connection:
            return ("laser state unknown (the projector was never reached; this capture did not "
                    "switch it on)")
        return (f"laser state UNKNOWN: the projector did not acknowledge EMIT OFF; its watchdog "
                f"switches the beam off {self.cfg.projector.watchdog_ms} ms after the last "
                "command it received, if it still runs: check it (rig status) or use the "
                "hardware emergency stop")

    def _run_unit(self, unit: Unit, todo: list[int]) -> list:
        while True:
            try:
                self._wait_for_writer(len(todo))
                if not self._connected:
                    self._connect()
                    if self.failures:
                        self.stats["recoveries"] += 1
                        self._log("reconnected")
                caps = self._capture(unit, todo)
                self.failures = 0
                return caps
            except DeviceRefused as exc:
                if exc.reason == "ESTOP":
                    self._log("estop", error=str(exc))
                    raise SessionError("the projector's emergency stop is latched; make the rig "
                                       "safe, run `rig estop --reset`, then resume") from exc
                self._fault(exc)
            except (DeviceError, CameraError) as exc:
                if self.rig is not None and self.rig.projector.estop_latched:
                    self._check_estop()
                self._fault(exc)

    def _wait_for_writer(self, n: int) -> None:
        """Wait until the writer has room for ``n`` frames and is not paused for disk space. While
        it is paused the laser is switched off (and the rig re-checked afterwards); a wait longer
        than a quarter of the watchdog also switches it off."""
        w = self._writer
        if w is None:
            return
        slice_s = min(0.05, self.cfg.projector.watchdog_ms / 4000.0)
        long_s = self.cfg.projector.watchdog_ms / 4000.0
        t0 = time.monotonic()
        safe = False
        while not w.wait(n, slice_s):
            if self.rig is None:
                continue
            if w.paused:
                self._connected = False  # re-establish the laser state after the pause
            if not safe and (w.paused or time.monotonic() - t0 >= long_s):
                safe = True
                if not self.rig.projector.make_safe():
                    self._connected = False

    def _drain_writer(self) -> None:
        """Wait until every queued unit is stored (pauses for disk space included)."""
        w = self._writer
        while not w.idle():
            with w.cond:
                w.cond.wait(0.05)
        w.check()

    # -- storage --
    def _need_bytes(self) -> float:
        return self.cfg.session.min_free_mb * 1e6

    def _pause(self, why: str, frame_index: int) -> None:
        """In the writer thread: wait for disk space. The capturing thread sees ``paused``, stops
        taking frames and switches the laser off (:meth:`_wait_for_writer`)."""
        self.stats["pauses"] += 1
        w = self._writer
        if w is not None:
            w.set_paused(True)
        elif self.rig is not None:
            self.rig.projector.make_safe()
            self._connected = False
        free = self.disk_free()
        self._log("pause", reason=why, free_bytes=int(free), frame=frame_index)
        self._say(f"\nrig capture: PAUSED, disk full ({why}): {free / 1e6:.0f} MB free in "
                  f"{self.folder}, {self.cfg.session.min_free_mb:g} MB needed. The laser is off "
                  f"and nothing was lost; frame {frame_index} is written as soon as there is room "
                  f"(checking every {self.cfg.session.pause_poll_s:g} s). Free space, or press "
                  f"Ctrl-C and continue later with --resume.")
        stop = w.stop if w is not None else threading.Event()
        while True:
            if stop.wait(self.cfg.session.pause_poll_s):
                raise _Aborted()
            if self.disk_free() >= self._need_bytes():
                break
        self._log("resume after pause", frame=frame_index)
        self._say("rig capture: disk space is back, continuing")
        if w is not None:
            w.set_paused(False)

    def _is_disk_full(self, exc: BaseException) -> bool:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        # OpenEXR reports write failures as RuntimeError; judge by the space left.
        return isinstance(exc, RuntimeError) and self.disk_free() < max(self._need_bytes(), 64e6)

    def _record(self, spec, frame, t0: float, t1: float, steps: int):
        rel = _frame_relpath(spec.index)
        data = frame.data
        sat_frac = float(np.count_nonzero(data >= frame.saturation)) / data.size
        angle_deg = steps * 360.0 / self.cfg.turntable.steps_per_rev
        attrs = {
            "session_id": self.session_id, "frame_index": spec.index, "kind": spec.kind,
            "galvo_x": spec.x, "galvo_y": spec.y, "wavelength_nm": spec.wavelength_nm,
            "power_mw": float(self.cfg.plan.power_mw) if spec.kind == "light" else 0.0,
            "angle_deg": angle_deg, "angle_steps": steps, "exposure_ms": spec.exposure_ms,
            "exposure_ms_actual": float(frame.exposure_ms), "saturation": float(frame.saturation),
            "saturated_fraction": sat_frac, "t_start_unix": f"{t0:.6f}",
            "t_end_unix": f"{t1:.6f}",
            "time_start_utc": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t0))
            + f".{int((t0 % 1) * 1e6):06d}Z",
            "camera_timestamp_ns": str(frame.device_timestamp_ns or ""), "units": "counts",
        }
        record = {"i": spec.index, "file": rel, "kind": spec.kind, "angle_deg": angle_deg,
                  "x": spec.x, "y": spec.y, "wavelength_nm": spec.wavelength_nm,
                  "exposure_ms": spec.exposure_ms, "t0": round(t0, 6), "t1": round(t1, 6),
                  "saturated_fraction": round(sat_frac, 6),
                  "crc32": frameio.pixels_crc32(data)}
        return self.folder / rel, data, attrs, record

    def _store_unit(self, caps: list) -> None:
        """Write a unit's frames, then their manifest lines in one append (group commit: one
        folder fsync and one manifest fsync per unit)."""
        items = [self._record(*cap) for cap in caps]
        fsync = self.cfg.session.fsync
        while True:
            if self.disk_free() < self._need_bytes():
                self._pause("below session.min_free_mb", items[0][3]["i"])
                continue
            try:
                for d in {os.path.dirname(it[3]["file"]) for it in items} - self._dirs:
                    (self.folder / d).mkdir(parents=True, exist_ok=True)  # may hit ENOSPC too
                    self._dirs.add(d)
                for path, data, attrs, _ in items:
                    self.write_frame(path, data, attrs, compression=self.cfg.session.compression,
                                     tmp_dir=self.folder / "tmp", fsync=fsync, fsync_dir=False)
                if fsync:
                    for d in {p.parent for p, *_ in items}:
                        fsync_path(d, directory=True)
                self.manifest.append([it[3] for it in items])
                break
            except (OSError, RuntimeError) as exc:
                if not self._is_disk_full(exc):
                    raise
                self._pause(str(exc), items[0][3]["i"])
        for *_, rec in items:
            self.done[rec["i"]] = True
        self.stats["captured"] += len(items)

    # -- main --
    # -- emergency stop from `rig estop` --
    def _on_estop_signal(self, signum, frame) -> None:
        """SIGUSR1 from ``rig estop``: send ESTOP now, then stop the session (EmergencyStop).

        Runs in the main thread between two bytecodes, possibly in the middle of a command: the
        ESTOP takes the next message id, the interrupted command's reply is skipped as stale, and
        the device ignores any half line before the ``/`` of ESTOP.
        """
        if self._estopping:
            return
        self._estopping = True
        confirmed = False
        if self.rig is not None:
            try:
                self.rig.projector.emergency_stop()
                confirmed = True
            except Exception:  # never let a device error replace the stop
                confirmed = False
        raise EmergencyStop(confirmed)

    def _arm_estop(self) -> bool:
        """Write the run file and handle SIGUSR1 (main thread only: elsewhere `rig estop` reports
        that the port is busy)."""
        if threading.current_thread() is not threading.main_thread():
            return False
        rf = RunFile(self.cfg.projector.port)
        self._old_usr1 = signal.signal(signal.SIGUSR1, self._on_estop_signal)
        try:
            rf.acquire({"session": str(self.folder.resolve()), "started_unix": time.time()})
        except BlockingIOError:
            signal.signal(signal.SIGUSR1, self._old_usr1)
            other = find_capture(self.cfg.projector.port) or {}
            raise SessionError(f"another rig capture (pid {other.get('pid', '?')}) is using the "
                               f"projector {self.cfg.projector.port}") from None
        except OSError as exc:
            signal.signal(signal.SIGUSR1, self._old_usr1)
            self._say(f"rig capture: warning: no control channel for `rig estop` ({exc})")
            return False
        self._runfile = rf
        return True

    def _disarm_estop(self) -> None:
        if self._runfile is not None:
            self._runfile.release()
            self._runfile = None
            signal.signal(signal.SIGUSR1, self._old_usr1)

    def run(self) -> dict:
        """Capture every frame not yet in the manifest. Returns a summary."""
        t_start = time.monotonic()
        self._prepare()
        try:
            self._arm_estop()
            n = len(self.plan)
            before = int(self.done.sum())
            self._log("start", resume=self.resume, done=before, frames=n, pid=os.getpid())
            progress = Progress(n, before, self.stream) if self.show_progress else None
            if before == n:
                self._say(f"rig capture: {self.folder} is complete ({n} frames)")
            self._writer = _Writer(self._store_unit, max_frames=self.max_queued_frames)
            ok = False
            try:
                for unit in self.plan.units():
                    todo = [i for i in range(unit.start, unit.start + unit.count)
                            if not self.done[i]]
                    if not todo:
                        continue
                    self._writer.put(self._run_unit(unit, todo))
                    if progress is not None:
                        progress.update(before + self.stats["captured"])
                if self.rig is not None:
                    self.rig.projector.make_safe()  # laser off while the last frames are written
                self._drain_writer()
                ok = True
            except EmergencyStop as exc:
                self._log("estop", error="rig estop (SIGUSR1)", confirmed=exc.confirmed)
                raise
            finally:
                try:
                    stopping = sys.exc_info()[1]
                    if self.rig is not None and self.rig.projector.make_safe():
                        self._laser_off_confirmed = True
                    if isinstance(stopping, KeyboardInterrupt):
                        # Ctrl-C or a stop signal: the CLI says what is known, not "laser off"
                        stopping.laser = self._laser_state()
                    if self.rig is not None and self._own_rig:
                        self.rig.close()
                finally:
                    self._writer.close(drain=ok)
                    if progress is not None and self.stats["captured"]:
                        progress.update(before + self.stats["captured"])
                        progress.close()
            elapsed = time.monotonic() - t_start
            self._log("finish", captured=self.stats["captured"], elapsed_s=round(elapsed, 3))
            return {"frames": n, "done_before": before, **self.stats,
                    "elapsed_s": elapsed,
                    "fps": self.stats["captured"] / elapsed if elapsed > 0 else 0.0}
        finally:
            self._disarm_estop()
            self._release()


def verify_session(folder, *, read_frames: bool = True) -> dict:
    """Check a session: every planned frame in the manifest exactly once, every EXR readable with
    a matching checksum and frame index. Returns a report (``ok`` True when all hold).

    Raises :class:`SessionError` (one line) on a session.json that is missing or damaged, and
    :class:`ManifestError` naming the line on a manifest line that is not a frame record or whose
    ``file`` leaves the session folder (that path is never opened)."""
    from .config import parse_config

    folder = Path(folder)
    meta = read_session_meta(folder)
    cfg = parse_config((folder / "rig.toml").read_text(), base=folder)
    n = len(Plan(cfg.plan))
    if n != meta["frames"]:
        raise SessionError(f"{folder}: session.json says {meta['frames']} frames, plan has {n}")
    raw = (folder / "manifest.jsonl").read_bytes()
    lines = raw[: raw.rfind(b"\n") + 1].split(b"\n")[:-1]
    recs = [_manifest_line(folder, n, k, line) for k, line in enumerate(lines, 1)]
    idx = np.asarray([r["i"] for r in recs], dtype=np.int64)
    counts = np.bincount(idx, minlength=n) if idx.size else np.zeros(n, dtype=np.int64)
    report = {"frames": n, "manifest_lines": int(idx.size),
              "missing": int(np.count_nonzero(counts == 0)),
              "duplicated": int(np.count_nonzero(counts > 1)), "bad_files": []}
    if read_frames:
        for rec in recs:
            why = _check_frame(folder, rec)
            if why is not None:
                report["bad_files"].append(f"{rec['file']}: {why}")
    report["ok"] = (report["missing"] == 0 and report["duplicated"] == 0
                    and not report["bad_files"])
    return report

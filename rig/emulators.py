"""Software devices that speak the rig's protocols on pseudo-terminals, with fault injection.

Each emulator owns a pty pair (``os.openpty``), put in raw mode before anything is written, and a
thread that reads command lines from the master side and answers them, so the real drivers and
pyserial run end to end. With ``link=PATH`` the emulator keeps a symlink ``PATH -> /dev/pts/N``,
re-pointed when an injected disconnect replaces the pty, so a host can reopen the same name.

The emulators publish what they do (galvo position, laser, shutter, turntable angle) to a
:class:`SceneState`, which the emulated camera reads to render the laser's impulse response.

Faults (:class:`FaultInjector`), one-shot or at random rates per command:

``lose``        the reply is never sent
``drop_bytes``  1-3 bytes of the reply are lost
``garble``      one byte of the reply is corrupted
``late``        the reply comes ``late_s`` later (after the host's timeout)
``refuse``      ``RJ AGAIN``: the command is refused (not executed)
``silent``      the device stops answering for ``silent_s`` seconds
``disconnect``  the command runs, half the reply is written, the link drops for ``down_s``
"""

from __future__ import annotations

import abc
import collections
import contextlib
import errno
import os
import random
import select
import threading
import time
import tty
from pathlib import Path

import numpy as np

from .errors import RigValueError
from .protocol import SYNC_ID, FrameError, encode_reply, parse_command

FAULT_KINDS = ("lose", "drop_bytes", "garble", "late", "refuse", "silent", "disconnect")


class SceneState:
    """A few numbers shared by the emulators and the emulated camera.

    Backed by a small file (``numpy.memmap``) when ``path`` is given, so ``rig emulate`` in one
    process and ``rig capture`` in another see the same scene; otherwise by memory.
    """

    FIELDS = ("galvo_x", "galvo_y", "wavelength_nm", "power_mw", "emitting", "shutter_open",
              "angle_deg", "changes")

    def __init__(self, path: str | os.PathLike | None = None, *, create: bool = False):
        self.path = None if path is None else str(path)
        n = len(self.FIELDS)
        if self.path is None:
            self._a = np.zeros(n, dtype=np.float64)
        else:
            if create:
                np.zeros(n, dtype=np.float64).tofile(self.path)
            elif not os.path.isfile(self.path) or os.path.getsize(self.path) != 8 * n:
                raise FileNotFoundError(
                    errno.ENOENT, f"no emulator scene file {self.path} (camera.scene must be the "
                    "path `rig emulate` prints)", self.path)
            self._a = np.memmap(self.path, dtype=np.float64, mode="r+", shape=(n,))
        if create or self.path is None:
            self.set(wavelength_nm=635.0, power_mw=1.0)

    def get(self) -> dict:
        return {k: float(v) for k, v in zip(self.FIELDS, self._a.copy(), strict=True)}

    def set(self, **values) -> None:
        for k, v in values.items():
            self._a[self.FIELDS.index(k)] = float(v)
        self._a[-1] += 1


class FaultInjector:
    """Decides, command by command, which fault (if any) a device applies.

    Args:
        rates: ``{kind: probability per command}`` for random faults.
        seed: seeds the random choices.
        late_s, silent_s, down_s: durations of ``late``, ``silent`` and ``disconnect``.
    """

    def __init__(self, rates: dict | None = None, *, seed: int = 0, late_s: float = 1.0,
                 silent_s: float = 1.0, down_s: float = 0.2):
        rates = dict(rates or {})
        for k, p in rates.items():
            if k not in FAULT_KINDS:
                raise RigValueError(f"FaultInjector(): fault kind must be one of "
                                    f"{list(FAULT_KINDS)}; got {k!r}")
            if not 0.0 <= float(p) <= 1.0:
                raise RigValueError(f"FaultInjector(): rate of {k} must be in [0, 1]; got {p!r}")
        self.rates = rates
        self.rng = random.Random(seed)
        self.late_s, self.silent_s, self.down_s = float(late_s), float(silent_s), float(down_s)
        self._queue: collections.deque = collections.deque()
        self.applied: collections.Counter = collections.Counter()
        self.enabled = True
        self._lock = threading.Lock()

    def inject(self, kind: str, count: int = 1, *, after: int = 0) -> None:
        """Apply ``kind`` to the next ``count`` commands, after ``after`` commands without."""
        if kind not in FAULT_KINDS:
            raise RigValueError(f"inject(): kind must be one of {list(FAULT_KINDS)}; got {kind!r}")
        with self._lock:
            self._queue.extend([None] * int(after) + [kind] * int(count))

    def next_fault(self) -> str | None:
        with self._lock:
            if self._queue:
                kind = self._queue.popleft()
            elif self.enabled and self.rates:
                kind = None
                u = self.rng.random()
                for k, p in self.rates.items():
                    if u < p:
                        kind = k
                        break
                    u -= p
            else:
                kind = None
            if kind:
                self.applied[kind] += 1
            return kind

    def corrupt(self, reply: bytes, kind: str) -> bytes:
        b = bytearray(reply)
        if kind == "drop_bytes":
            for _ in range(self.rng.randint(1, min(3, len(b) - 1))):
                del b[self.rng.randrange(len(b))]
        elif kind == "garble":
            i = self.rng.randrange(len(b))
            b[i] ^= 1 << self.rng.randrange(7)
        return bytes(b)


class SerialEmulator(abc.ABC):
    """Base of the line-protocol emulators: pty, reader thread, reply cache, faults.

    Subclasses implement :meth:`execute` (the device model) and may override :meth:`feed`,
    :meth:`tick`, :meth:`status` and :meth:`warn`.
    """

    name = "device"
    version = "RIG-EMU 1.0"

    def __init__(self, *, link: str | os.PathLike | None = None,
                 faults: FaultInjector | None = None, scene: SceneState | None = None,
                 tick_s: float = 0.005):
        self.link = None if link is None else str(link)
        self.faults = faults if faults is not None else FaultInjector()
        self.scene = scene if scene is not None else SceneState()
        self.tick_s = float(tick_s)
        #: Answer a resent command (same id and text) from the last reply instead of executing it
        #: again. False models a device without that cache (a real Zaber device has none).
        self.reply_cache = True
        self.lock = threading.RLock()
        self.events: list[tuple[float, str]] = []
        self.executed: list[str] = []
        self._pending: list[tuple[float, bytes]] = []
        self._cache: tuple[int, str, bytes] | None = None
        self._silent_until = 0.0
        self._down_until = 0.0
        self._master = self._slave = -1
        self.pts = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- link --
    @property
    def port(self) -> str:
        return self.link or self.pts

    def _open_pty(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)  # raw before anything is written: no echo, no CR/LF translation
        self._master, self._slave = m, s
        self.pts = os.ttyname(s)
        if self.link:
            tmp = f"{self.link}.{os.getpid()}.new"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.pts, tmp)
            os.replace(tmp, self.link)

    def _close_pty(self) -> None:
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def start(self) -> SerialEmulator:
        if self.link:
            Path(self.link).parent.mkdir(parents=True, exist_ok=True)
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name=f"emu-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self._close_pty()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _event(self, what: str) -> None:
        self.events.append((time.time(), what))

    def _send(self, data: bytes) -> None:
        if self._master < 0 or not data:
            return
        with contextlib.suppress(OSError):
            os.write(self._master, data)

    # -- loop --
    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            now = time.monotonic()
            if self._master < 0:
                if now >= self._down_until:
                    self._open_pty()
                    buf.clear()
                    self._event("link up")
                else:
                    time.sleep(0.01)
                with self.lock:
                    self.tick(time.monotonic())
                continue
            try:
                r, _, _ = select.select([self._master], [], [], self.tick_s)
            except (OSError, ValueError):
                r = []
            if r:
                try:
                    buf += os.read(self._master, 4096)
                except OSError:
                    time.sleep(0.01)
            while True:
                nl = buf.find(b"\n")
                if nl < 0:
                    break
                line = bytes(buf[:nl + 1])
                del buf[:nl + 1]
                with self.lock:
                    self._handle(line)
                if self._master < 0:
                    buf.clear()
                    break
            now = time.monotonic()
            if self._pending:
                due = [p for p in self._pending if p[0] <= now]
                self._pending = [p for p in self._pending if p[0] > now]
                for _, data in due:
                    self._send(data)
            with self.lock:
                self.tick(now)

    def _handle(self, line: bytes) -> None:
        now = time.monotonic()
        if now < self._silent_until:
            return
        fault = self.faults.next_fault()
        if fault == "silent":
            self._event("fault silent")
            self._silent_until = now + self.faults.silent_s
            return
        try:
            cmd = parse_command(line)
        except FrameError:
            self._deliver(encode_reply(None, False, self.status(), self.warn(), "BADCK"), fault)
            return
        self.feed(now)
        if fault == "refuse":
            self._event("fault refuse")
            self._send(encode_reply(cmd.msg_id, False, self.status(), self.warn(), "AGAIN"))
            return
        c = self._cache
        if (self.reply_cache and cmd.msg_id != SYNC_ID and c is not None and c[0] == cmd.msg_id
                and c[1] == cmd.text):
            reply = c[2]  # a retry of the command just executed: answer again, do not redo it
        else:
            try:
                ok, data = self.execute(cmd.text.split())
            except (ValueError, IndexError):
                ok, data = False, "BADARG"
            self.executed.append(cmd.text if ok else f"{cmd.text} -> RJ {data}")
            reply = encode_reply(cmd.msg_id, ok, self.status(), self.warn(), data)
            self._cache = (cmd.msg_id, cmd.text, reply)
        self._deliver(reply, fault)

    def _deliver(self, reply: bytes, fault: str | None) -> None:
        if fault is None:
            self._send(reply)
            return
        self._event(f"fault {fault}")
        if fault in ("drop_bytes", "garble"):
            self._send(self.faults.corrupt(reply, fault))
        elif fault == "late":
            self._pending.append((time.monotonic() + self.faults.late_s, reply))
        elif fault == "disconnect":
            self._send(reply[: len(reply) // 2])
            time.sleep(0.01)
            self._close_pty()
            self._down_until = time.monotonic() + self.faults.down_s
        # "lose": nothing is sent

    # -- device model (subclasses) ----------------------------------------------------------------
    def feed(self, now: float) -> None:  # noqa: B027 - an optional hook, not abstract
        """Called for every valid command (the projector's watchdog is fed here); no-op here."""

    def tick(self, now: float) -> None:  # noqa: B027 - an optional hook, not abstract
        """Called about every ``tick_s`` (motion, watchdog); no-op here."""

    def status(self) -> str:
        return "IDLE"

    def warn(self) -> str:
        return "--"

    @abc.abstractmethod
    def execute(self, words: list[str]) -> tuple[bool, str]:
        """Run one command (its words); ``(ok, reply data)``, ``ok`` False for a refusal."""


class ProjectorEmulator(SerialEmulator):
    """The laser projector: galvo 0..4095, lasers 635/532/476 nm, 0-10 mW, shutter, e-stop,
    and a watchdog that switches the laser off when no valid command came for ``WD`` ms."""

    name = "projector"
    version = "RIG-LP 1.0 emulated"

    def __init__(self, *, watchdog_ms: int = 5000, **kw):
        super().__init__(**kw)
        self.x = self.y = 0
        self.nm = 635
        self.mw = 1.0
        self.emit = False
        self.shutter = False
        self.estop = False
        self.wd_tripped = False
        self.wd_ms = int(watchdog_ms)
        self.watchdog_trips = 0
        self._last_valid = time.monotonic()
        self._publish()

    def _publish(self) -> None:
        self.scene.set(galvo_x=self.x, galvo_y=self.y, wavelength_nm=self.nm, power_mw=self.mw,
                       emitting=self.emit, shutter_open=self.shutter)

    def feed(self, now: float) -> None:
        self._last_valid = now

    def tick(self, now: float) -> None:
        if self.emit and now - self._last_valid > self.wd_ms / 1000.0:
            self.emit = False
            self.shutter = False
            self.wd_tripped = True
            self.watchdog_trips += 1
            self._event("watchdog: laser off")
            self._publish()

    def warn(self) -> str:
        return "ES" if self.estop else ("WD" if self.wd_tripped else "--")

    def execute(self, words: list[str]) -> tuple[bool, str]:
        op, args = words[0], words[1:]
        data = ""
        if op == "VER" and not args:
            data = self.version
        elif op == "PING" and not args:
            pass
        elif op == "GALVO" and len(args) == 2:
            x, y = int(args[0]), int(args[1])
            if not (0 <= x <= 4095 and 0 <= y <= 4095):
                return False, "BADARG"
            self.x, self.y = x, y
        elif op == "GALVO?" and not args:
            data = f"{self.x} {self.y}"
        elif op == "LASER" and len(args) == 1:
            nm = int(args[0])
            if nm not in (635, 532, 476):
                return False, "BADARG"
            if self.emit:
                return False, "LASERON"
            self.nm = nm
        elif op == "POWER" and len(args) == 1:
            mw = float(args[0])
            if not 0.0 < mw <= 10.0:
                return False, "BADARG"
            self.mw = round(mw, 2)
        elif op == "EMIT" and args in (["ON"], ["OFF"]):
            if args[0] == "ON":
                if self.estop:
                    return False, "ESTOP"
                if self.wd_tripped:
                    return False, "WDTRIP"
            self.emit = args[0] == "ON"
        elif op == "SHUTTER" and args in (["OPEN"], ["CLOSE"]):
            if args[0] == "OPEN" and self.estop:
                return False, "ESTOP"
            self.shutter = args[0] == "OPEN"
        elif op == "STATUS" and not args:
            data = (f"emit={int(self.emit)} nm={self.nm} mw={self.mw:.2f} "
                    f"shutter={int(self.shutter)} x={self.x} y={self.y} wd={self.wd_ms} "
                    f"estop={int(self.estop)}")
        elif op == "ESTOP" and not args:
            self.emit = self.shutter = False
            self.estop = True
            self._event("estop")
        elif op == "RESET" and not args:
            self.estop = False
        elif op == "WD" and len(args) == 1:
            ms = int(args[0])
            if not 100 <= ms <= 60000:
                return False, "BADARG"
            self.wd_ms = ms
        elif op == "CLEARWARN" and not args:
            self.wd_tripped = False
        else:
            return False, "BADCMD"
        self._publish()
        return True, data


class TurntableEmulator(SerialEmulator):
    """The turntable: ``steps_per_rev`` steps, moves at ``speed_deg_s``, unhomed at power-up
    (it starts at ``start_steps``, as a real table would after being turned by hand)."""

    name = "turntable"
    version = "RIG-TT 1.0 emulated"

    def __init__(self, *, steps_per_rev: int = 36000, speed_deg_s: float = 90.0,
                 start_steps: int = 1234, **kw):
        super().__init__(**kw)
        self.spr = int(steps_per_rev)
        self.speed = float(speed_deg_s) * self.spr / 360.0  # steps per second
        self.pos = float(start_steps % self.spr)
        self.target = self.pos
        self.busy = False
        self.homing = False
        self.homed = False
        #: Answer ``SPR?`` (False: refuse it ``BADCMD``, as a device that cannot report it).
        self.report_spr = True
        self._last_tick = time.monotonic()
        self._publish()

    def _publish(self) -> None:
        self.scene.set(angle_deg=(self.pos % self.spr) * 360.0 / self.spr)

    def tick(self, now: float) -> None:
        dt = now - self._last_tick
        self._last_tick = now
        if not self.busy:
            return
        step = self.speed * dt
        d = self.target - self.pos
        if abs(d) <= step:
            self.pos = self.target % self.spr
            self.busy = False
            if self.homing:
                self.pos, self.homing, self.homed = 0.0, False, True
        else:
            self.pos += step if d > 0 else -step
        self._publish()

    def status(self) -> str:
        return "BUSY" if self.busy else "IDLE"

    def warn(self) -> str:
        return "--" if self.homed else "WH"

    def steps(self) -> int:
        return int(round(self.pos)) % self.spr

    def execute(self, words: list[str]) -> tuple[bool, str]:
        op, args = words[0], words[1:]
        data = ""
        if op == "VER" and not args:
            data = self.version
        elif op == "PING" and not args:
            pass
        elif op == "POS?" and not args:
            data = str(self.steps())
        elif op == "SPR?" and not args and self.report_spr:
            data = str(self.spr)
        elif op == "HOME" and not args:
            self.target, self.busy, self.homing = 0.0, True, True
        elif op == "MOVE" and len(args) == 2 and args[0] in ("ABS", "REL"):
            n = int(args[1])
            if args[0] == "ABS":
                if not 0 <= n < self.spr:
                    return False, "BADARG"
                if not self.homed:
                    return False, "NOTHOMED"
                self.target = float(n)
            else:
                if not -self.spr <= n <= self.spr:
                    return False, "BADARG"
                self.pos = float(self.steps())
                self.target = self.pos + n
            self.busy, self.homing = True, False
        elif op == "STOP" and not args:
            self.pos = float(self.steps())
            self.target, self.busy, self.homing = self.pos, False, False
        else:
            return False, "BADCMD"
        return True, data


class EmulatorSet:
    """The projector and turntable emulators plus a scene file, in one folder.

    Ports are symlinks ``DIR/projector`` and ``DIR/turntable``; the scene is ``DIR/scene.state``.
    """

    def __init__(self, folder, *, rates: dict | None = None, seed: int = 0,
                 steps_per_rev: int = 36000, speed_deg_s: float = 720.0,
                 watchdog_ms: int = 5000, late_s: float = 1.0, silent_s: float = 1.0,
                 down_s: float = 0.2):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.scene = SceneState(self.folder / "scene.state", create=True)
        kw = dict(late_s=late_s, silent_s=silent_s, down_s=down_s)
        self.projector = ProjectorEmulator(
            link=self.folder / "projector", scene=self.scene, watchdog_ms=watchdog_ms,
            faults=FaultInjector(rates, seed=seed, **kw))
        self.turntable = TurntableEmulator(
            link=self.folder / "turntable", scene=self.scene, steps_per_rev=steps_per_rev,
            speed_deg_s=speed_deg_s, faults=FaultInjector(rates, seed=seed + 1, **kw))

    def start(self) -> EmulatorSet:
        self.projector.start()
        self.turntable.start()
        return self

    def stop(self) -> None:
        self.projector.stop()
        self.turntable.stop()

    def __enter__(self) -> EmulatorSet:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def config_text(self, *, width: int = 640, height: int = 480) -> str:
        """A ``[projector]``/``[turntable]``/``[camera]`` block for rig.toml using these ports."""
        return (
            f'[projector]\nport = "{self.projector.port}"\n\n'
            f'[turntable]\nport = "{self.turntable.port}"\n'
            f"steps_per_rev = {self.turntable.spr}\n\n"
            f'[camera]\nkind = "emulated"\nscene = "{self.scene.path}"\n'
            f"width = {width}\nheight = {height}\n"
        )

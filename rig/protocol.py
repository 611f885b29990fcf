"""The rig's line protocol (see rig/PROTOCOL.md): framing, checksum, and a retrying client.

A command is one ASCII line ``/<id> <COMMAND> [args]:<CK>\\r\\n`` and its reply is one line
``@<id> <OK|RJ> <IDLE|BUSY> <warn> [data]:<CK>\\r\\n``; ``<CK>`` is the Zaber-style LRC (the two's
complement of the byte sum, mod 256, as two upper-case hex digits) of everything between the start
character and the colon. :class:`LineClient` sends a command and returns the reply that carries the
same message id, flushing input first, retrying a bounded number of times on a timeout, a bad
checksum or a transient refusal (``AGAIN``/``BADCK``), and raising an error that carries the command
and every byte received otherwise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from .errors import DeviceDisconnected, DeviceRefused, DeviceTimeout, ProtocolError
from .transport import Transport

#: Refusal reasons after which the same command is sent again (the device did not execute it).
RETRYABLE_REASONS = frozenset({"AGAIN", "BADCK"})
#: Message id 0 is never answered from the device's reply cache: the first command after (re)open.
SYNC_ID = 0
MAX_ID = 99


class FrameError(ValueError):
    """A line that is not a well-formed, checksummed protocol line."""


def lrc(body: bytes) -> int:
    """Longitudinal redundancy check: ``(-sum(body)) mod 256`` (Zaber ASCII's ``:XX``)."""
    return (-sum(body)) & 0xFF


def _frame(start: bytes, body: str) -> bytes:
    raw = body.encode("ascii")
    return start + raw + b":" + f"{lrc(raw):02X}".encode("ascii") + b"\r\n"


def encode_command(msg_id: int, text: str) -> bytes:
    """``/<id> <text>:<CK>\\r\\n`` with a two-digit id."""
    return _frame(b"/", f"{msg_id:02d} {text}")


def encode_reply(msg_id: int | None, ok: bool, status: str, warn: str, data: str = "") -> bytes:
    """``@<id> <OK|RJ> <status> <warn> [data]:<CK>\\r\\n``; ``msg_id=None`` writes ``--``."""
    mid = "--" if msg_id is None else f"{msg_id:02d}"
    parts = [mid, "OK" if ok else "RJ", status, warn or "--"]
    if data:
        parts.append(data)
    return _frame(b"@", " ".join(parts))


def _unframe(line: bytes, start: bytes) -> str:
    line = line.rstrip(b"\r\n")
    # Noise before the start character (a half line left by a killed host) is dropped.
    pos = line.rfind(start)
    if pos < 0:
        raise FrameError(f"no start character {start!r}")
    line = line[pos + 1:]
    body, sep, ck = line.rpartition(b":")
    if not sep or len(ck) != 2:
        raise FrameError("no checksum")
    try:
        want = int(ck, 16)
    except ValueError:
        raise FrameError("bad checksum digits") from None
    if lrc(body) != want:
        raise FrameError("checksum mismatch")
    try:
        return body.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError("non-ASCII bytes") from None


@dataclass(frozen=True)
class Command:
    """A parsed command line (device side)."""

    msg_id: int
    text: str


def parse_command(line: bytes) -> Command:
    """Parse a command line; raises :class:`FrameError` on a bad frame or checksum."""
    body = _unframe(line, b"/")
    mid, _, text = body.partition(" ")
    if len(mid) != 2 or not mid.isdigit() or not text:
        raise FrameError("bad message id or empty command")
    return Command(int(mid), text.strip())


@dataclass(frozen=True)
class Reply:
    """A parsed reply line.

    Attributes:
        msg_id: the id of the command answered; ``None`` for ``--`` (an unreadable line).
        ok: ``True`` for ``OK``, ``False`` for ``RJ``.
        status: ``"IDLE"`` or ``"BUSY"``.
        warn: a two-letter warning flag, ``"--"`` when none.
        data: the rest of the line (a refusal's reason, or a query's answer).
    """

    msg_id: int | None
    ok: bool
    status: str
    warn: str
    data: str


def parse_reply(line: bytes) -> Reply:
    """Parse a reply line; raises :class:`FrameError` on a bad frame, checksum or field."""
    body = _unframe(line, b"@")
    parts = body.split(" ", 4)
    if len(parts) < 4:
        raise FrameError("too few fields")
    mid, flag, status, warn = parts[:4]
    data = parts[4] if len(parts) == 5 else ""
    if mid == "--":
        msg_id = None
    elif len(mid) == 2 and mid.isdigit():
        msg_id = int(mid)
    else:
        raise FrameError("bad message id")
    if flag not in ("OK", "RJ") or status not in ("IDLE", "BUSY") or len(warn) != 2:
        raise FrameError("bad flag, status or warning field")
    return Reply(msg_id, flag == "OK", status, warn, data)


class LineClient:
    """Send commands over a :class:`~rig.transport.Transport` and return their replies.

    Args:
        transport: the byte link.
        device: a name for error messages.
        timeout_s: how long to wait for each reply.
        retries: how many times a command is sent again after a timeout, a bad reply or a
            transient refusal (so at most ``1 + retries`` sends).
        retry_delay_s: pause before resending after a transient refusal.

    Attributes:
        on_recovered: ``None`` or a callable ``(device, text, problems)``, called when a command
            got its reply only after resending (``problems``: why each earlier try failed, e.g.
            ``["timeout"]``); a session counts and logs these recoveries.
    """

    def __init__(self, transport: Transport, *, device: str, timeout_s: float = 0.5,
                 retries: int = 3, retry_delay_s: float = 0.02):
        self.transport = transport
        self.device = device
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.retry_delay_s = float(retry_delay_s)
        self._next_id = SYNC_ID
        self.stats = {"commands": 0, "retries": 0}
        self.on_recovered = None

    def resync(self) -> None:
        """Make the next command use the sync id (after the link was reopened)."""
        self._next_id = SYNC_ID

    def _take_id(self) -> int:
        mid = self._next_id
        self._next_id = 1 if mid >= MAX_ID else mid + 1
        return mid

    def request(self, text: str, *, timeout_s: float | None = None,
                retries: int | None = None) -> Reply:
        """Send ``text`` and return the device's ``OK`` reply.

        Raises:
            DeviceRefused: ``RJ`` with a reason other than ``AGAIN``/``BADCK``.
            DeviceTimeout: no reply at all after every retry.
            ProtocolError: replies came back but none could be used, after every retry.
            DeviceDisconnected: the port went away.
        """
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        msg_id = self._take_id()
        cmd = encode_command(msg_id, text)
        received = bytearray()
        problems: list[str] = []
        self.stats["commands"] += 1
        for attempt in range(retries + 1):
            if attempt:
                self.stats["retries"] += 1
            try:
                self.transport.reset_input_buffer()
                self.transport.write(cmd)
                problem = self._await(msg_id, cmd, timeout_s, received)
            except OSError as exc:
                raise DeviceDisconnected(f"link lost ({exc})", device=self.device, command=cmd,
                                         received=received) from exc
            if isinstance(problem, Reply):
                if problems and self.on_recovered is not None:
                    self.on_recovered(self.device, text, list(problems))
                return problem
            problems.append(problem)
        tried = f"no usable reply after {retries + 1} tries ({', '.join(problems)})"
        if all(p == "timeout" for p in problems):
            raise DeviceTimeout(tried, device=self.device, command=cmd, received=received)
        raise ProtocolError(tried, device=self.device, command=cmd, received=received)

    def _await(self, msg_id: int, cmd: bytes, timeout_s: float, received: bytearray):
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return "timeout"
            line = self.transport.readline(remaining)
            received += line
            if not line:
                return "timeout"
            if not line.endswith(b"\n"):
                return "partial line"
            try:
                rep = parse_reply(line)
            except FrameError as exc:
                return f"bad reply: {exc}"
            if rep.msg_id is None:
                if not rep.ok and rep.data == "BADCK":
                    return "device saw a bad checksum"
                continue
            if rep.msg_id != msg_id:
                continue  # a late reply to an earlier command: skip it
            if rep.ok:
                return rep
            if rep.data in RETRYABLE_REASONS:
                time.sleep(self.retry_delay_s)
                return f"refused {rep.data}"
            raise DeviceRefused(f"refused ({rep.data})", reason=rep.data, device=self.device,
                                command=cmd, received=received)

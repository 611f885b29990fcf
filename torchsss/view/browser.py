"""Headless Chromium driven over its DevTools protocol, for the viewer's test and benchmark.

:class:`Chromium` starts the system's Chromium (Debian's ``chromium`` package, or
``$TORCHSSS_CHROMIUM``) with ``--headless --remote-debugging-pipe``: the DevTools protocol then
runs over two pipes (the browser reads commands on fd 3 and writes replies on fd 4, each message
a JSON text ended by a NUL byte), so no websocket client and no open port are needed. WebGL runs
on SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``) where there is no GPU.

>>> with Chromium() as browser:                                   # doctest: +SKIP
...     page = browser.open("http://127.0.0.1:8000/")
...     page.evaluate("window.torchsssTest.ready")
...     page.screenshot("view.png")

:func:`find_chromium` returns the executable or ``None``; :class:`BrowserError` (a
``RuntimeError``) names what failed, with the browser's last console lines.

Standard library only; never ``torchsss.cli``.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

__all__ = ["BrowserError", "Chromium", "Page", "find_chromium"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


class BrowserError(RuntimeError):
    """The browser failed, timed out, or a page's script threw."""


def find_chromium() -> str | None:
    """The Chromium executable: ``$TORCHSSS_CHROMIUM``, else the first of chromium,
    chromium-browser, google-chrome(-stable), chrome on ``PATH``; ``None`` when there is none."""
    env = os.environ.get("TORCHSSS_CHROMIUM")
    if env:
        return env if os.access(env, os.X_OK) else None
    for name in _NAMES:
        p = shutil.which(name)
        if p:
            return p
    return None


class Page:
    """One tab, attached to with a flat DevTools session."""

    def __init__(self, browser: Chromium, target_id: str, session_id: str):
        self.browser, self.target_id, self.session_id = browser, target_id, session_id
        self.console: list[str] = []

    def send(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        return self.browser.send(method, params, session_id=self.session_id,
                                 timeout_s=timeout_s)

    def navigate(self, url: str, timeout_s: float = 30.0) -> None:
        """Load ``url`` and wait for its load event."""
        self.browser.events_for(self.session_id).clear()
        self.send("Page.navigate", {"url": url})
        self.browser.wait_event(self.session_id, "Page.loadEventFired", timeout_s)

    def evaluate(self, expression: str, timeout_s: float = 60.0):
        """The value of a JavaScript expression (a promise is awaited), as JSON."""
        res = self.send("Runtime.evaluate", {"expression": expression, "awaitPromise": True,
                                             "returnByValue": True,
                                             "timeout": int(timeout_s * 1000)},
                        timeout_s=timeout_s + 5)
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            exc = d.get("exception", {})
            msg = exc.get("description") or exc.get("value") or d.get("text")
            raise BrowserError(f"the page's script failed: {msg}"
                               + self.browser.console_tail())
        return res.get("result", {}).get("value")

    def bring_to_front(self) -> None:
        """Make this the visible tab (a hidden tab gets no animation frames)."""
        self.send("Page.bringToFront")

    def close(self) -> None:
        """Close the tab."""
        self.browser.send("Target.closeTarget", {"targetId": self.target_id})

    def screenshot(self, path) -> Path:
        """Write the tab's picture as a PNG."""
        data = self.send("Page.captureScreenshot", {"format": "png"})["data"]
        p = Path(path)
        p.write_bytes(base64.b64decode(data))
        return p


class Chromium:
    """Headless Chromium over ``--remote-debugging-pipe``.

    Args:
        executable: the browser (default :func:`find_chromium`).
        width, height: the window size [px].
        args: extra command-line switches.
        timeout_s: how long to wait for the browser to answer its first command.
    """

    def __init__(self, executable: str | None = None, *, width: int = 900, height: int = 640,
                 args: tuple = (), timeout_s: float = 30.0):
        exe = executable or find_chromium()
        if not exe:
            raise BrowserError("no Chromium found (install Debian's chromium, or set "
                               "TORCHSSS_CHROMIUM)")
        self.exe, self.size, self.extra, self.timeout_s = exe, (width, height), tuple(args), \
            timeout_s
        self.proc = None
        self._id = 0
        self._lock = threading.Lock()
        self._replies: dict[int, queue.Queue] = {}
        self._events: dict[str | None, list] = {}
        self._cond = threading.Condition()
        self.console: list[str] = []

    # -- process

    def start(self) -> Chromium:
        import fcntl  # POSIX only: the pipe fds are placed at 3 and 4 in the child

        self._profile = tempfile.TemporaryDirectory(prefix="torchsss-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        w, h = self.size
        cmd = [self.exe, "--headless", "--remote-debugging-pipe", "--no-first-run",
               "--no-default-browser-check", "--disable-extensions", "--mute-audio",
               "--disable-background-networking", "--disable-sync", "--hide-scrollbars",
               "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--ignore-gpu-blocklist", "--disable-dev-shm-usage",
               f"--user-data-dir={self._profile.name}", f"--window-size={w},{h}",
               *self.extra]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--no-sandbox")  # Chromium refuses to run as root with its sandbox
        cmd.append("about:blank")

        def child_fds():  # fd 3: commands in, fd 4: replies out (via fds >= 10: no clash)
            a = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)
            os.close(a)
            os.close(b)

        self._log = tempfile.TemporaryFile()
        # os.pipe() fds are not inheritable (PEP 446): only the dup2'd 3 and 4 reach the browser
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=self._log, preexec_fn=child_fds, close_fds=False)
        os.close(to_child_r)
        os.close(from_child_w)
        self._reader = threading.Thread(target=self._read, name="chromium-cdp", daemon=True)
        self._reader.start()
        try:
            self.send("Browser.getVersion", timeout_s=self.timeout_s)
        except BrowserError:
            self.close()
            raise
        return self

    def close(self) -> None:
        if self.proc is None:
            return
        try:
            if self.proc.poll() is None:
                try:
                    self.send("Browser.close", timeout_s=5)
                except BrowserError:
                    pass
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=5)
        finally:
            for fd in (self._to_child, self._from_child):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._log.close()
            self._profile.cleanup()
            self.proc = None

    def __enter__(self) -> Chromium:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            self._log.seek(0)
            return self._log.read().decode(errors="replace")[-n:]
        except (OSError, ValueError):
            return ""

    def console_tail(self, n: int = 8) -> str:
        lines = self.console[-n:]
        return ("; console: " + " | ".join(lines)) if lines else ""

    # -- protocol

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_child, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                try:
                    msg = json.loads(raw)
                except json.JSONDecodeError:
                    continue
                self._dispatch(msg)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for q in list(self._replies.values()):
            q.put({"error": {"message": "the browser closed its pipe"}})

    def _dispatch(self, msg: dict) -> None:
        if "id" in msg:
            q = self._replies.get(msg["id"])
            if q is not None:
                q.put(msg)
            return
        method, params = msg.get("method", ""), msg.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in
                            params.get("args", []))
            self.console.append(f"{params.get('type')}: {text}")
        elif method == "Runtime.exceptionThrown":
            d = params.get("exceptionDetails", {})
            self.console.append("exception: " + str(d.get("exception", {}).get(
                "description") or d.get("text")))
        with self._cond:
            self._events.setdefault(msg.get("sessionId"), []).append(msg)
            self._cond.notify_all()

    def events_for(self, session_id: str | None) -> list:
        with self._cond:
            return self._events.setdefault(session_id, [])

    def wait_event(self, session_id: str | None, method: str, timeout_s: float) -> dict:
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for ev in self._events.get(session_id, []):
                    if ev.get("method") == method:
                        return ev
                left = end - time.monotonic()
                if left <= 0 or getattr(self, "_closed", False):
                    raise BrowserError(f"no {method} within {timeout_s:g} s"
                                       + self.console_tail())
                self._cond.wait(left)

    def send(self, method: str, params: dict | None = None, *, session_id: str | None = None,
             timeout_s: float = 30.0) -> dict:
        """Send one command and wait for its reply; raises :class:`BrowserError` on an error."""
        with self._lock:
            self._id += 1
            mid = self._id
            q: queue.Queue = queue.Queue()
            self._replies[mid] = q
            msg = {"id": mid, "method": method, "params": params or {}}
            if session_id:
                msg["sessionId"] = session_id
            data = json.dumps(msg).encode() + b"\0"
            try:
                while data:
                    n = os.write(self._to_child, data)
                    data = data[n:]
            except OSError as exc:
                raise BrowserError(f"the browser is gone ({exc}); its log: "
                                   f"{self.stderr_tail(500)}") from None
        try:
            reply = q.get(timeout=timeout_s)
        except queue.Empty:
            raise BrowserError(f"{method}: no reply within {timeout_s:g} s"
                               + self.console_tail()) from None
        finally:
            self._replies.pop(mid, None)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}"
                               + (f"; its log: {self.stderr_tail(500)}"
                                  if self.proc is not None and self.proc.poll() is not None
                                  else ""))
        return reply.get("result", {})

    def open(self, url: str = "about:blank", timeout_s: float = 30.0) -> Page:
        """A new tab showing ``url`` (after its load event)."""
        w, h = self.size
        tid = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = self.send("Target.attachToTarget", {"targetId": tid, "flatten": True})["sessionId"]
        page = Page(self, tid, sid)
        page.send("Page.enable")
        page.send("Runtime.enable")
        page.send("Emulation.setDeviceMetricsOverride", {"width": w, "height": h,
                                                         "deviceScaleFactor": 1,
                                                         "mobile": False})
        if url != "about:blank":
            page.navigate(url, timeout_s)
        return page

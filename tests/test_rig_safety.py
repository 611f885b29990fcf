"""Safety and robustness of capture sessions against the emulators over pseudo-terminals: `rig
estop` during a capture, a latched e-stop before any motion, stop signals, brackets longer than the
watchdog, a fault in the very first connect, frames written behind a paced camera, full-disk paths,
one-line CLI errors, and the read-only `rig status`."""

import errno
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_rig_session import ROOT, config_text, run_session

from rig.config import parse_config
from rig.emulators import EmulatorSet
from rig.errors import ConfigError
from rig.session import Manifest, Session, SessionError, verify_session

ONE_ROW = """
[plan]
angles_deg = [0.0]
wavelengths_nm = [635]
grid_x = [100, 4000, 200]
grid_y = [100, 100, 1]
exposures_ms = [30.0]
power_mw = 4.0
dark_frames = false
"""


@pytest.fixture
def emu(tmp_path):
    with EmulatorSet(tmp_path / "emu", speed_deg_s=36000.0, late_s=0.25, silent_s=0.3,
                     down_s=0.05) as e:
        yield e


def paced_text(emu, plan=ONE_ROW, *, watchdog_ms=60000, **session):
    """A paced camera (real frame timing), reply timeouts of 0.3 s, a watchdog of 60 s by default
    (so that only the host can have switched the laser off)."""
    text = config_text(emu, plan, **session)
    text = text.replace("watchdog_ms = 1000", f"watchdog_ms = {watchdog_ms}")
    text = text.replace("timeout_s = 0.1", "timeout_s = 0.3")
    return text.replace("fetch_timeout_s = 0.2", "fetch_timeout_s = 2.0\npace = true")


def rig_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rig", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def start_capture(tmp_path, text):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    proc = subprocess.Popen([sys.executable, "-m", "rig", "capture", "--config", str(cfg),
                             "--out", str(tmp_path / "S"), "--no-progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return cfg, proc


def wait_emitting(emu, proc, timeout_s=60):
    deadline = time.monotonic() + timeout_s
    while not emu.projector.emit:
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "the capture never switched the laser on"
        time.sleep(0.005)
    time.sleep(0.1)


def events(folder):
    return [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]


class TestEmergencyStop:
    def test_rig_estop_stops_a_running_capture(self, emu, tmp_path):
        cfg, proc = start_capture(tmp_path, paced_text(emu))
        try:
            wait_emitting(emu, proc)
            t0 = time.monotonic()
            r = rig_cli("estop", "--config", cfg)
            elapsed = time.monotonic() - t0
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert r.returncode == 0, r.stdout + r.stderr
        assert "signalled the running capture" in r.stdout and "EMERGENCY STOP" in r.stdout
        assert emu.projector.estop and not emu.projector.emit and not emu.projector.shutter
        assert elapsed < 15
        assert proc.returncode == 130, out
        assert "EMERGENCY STOP from rig estop: ESTOP sent and acknowledged" in out
        # The capture itself sent ESTOP at once (rig estop sends it again once the port is free).
        assert [e for e in events(tmp_path / "S") if e["event"] == "estop"][0]["confirmed"]
        assert sum(what == "estop" for _, what in emu.projector.events) == 2
        assert emu.projector.watchdog_trips == 0
        # Cleared, the session resumes and completes (unpaced: the same plan, faster).
        assert rig_cli("estop", "--config", cfg, "--reset").returncode == 0
        cfg.write_text(cfg.read_text().replace("pace = true", "pace = false"))
        r = rig_cli("capture", "--config", cfg, "--out", tmp_path / "S", "--resume",
                    "--no-progress", timeout=120)
        assert r.returncode == 0, r.stderr
        assert verify_session(tmp_path / "S")["ok"]

    def test_latched_estop_is_fatal_before_any_motion(self, emu, tmp_path):
        emu.projector.estop = True
        with pytest.raises(SessionError, match="emergency stop is latched"):
            run_session(emu, tmp_path / "S")
        assert [c for c in emu.turntable.executed if c.split()[0] in ("HOME", "MOVE")] == []
        assert (tmp_path / "S/manifest.jsonl").read_bytes() == b""

    def test_estop_latched_mid_session_stops_before_the_table_turns(self, emu, tmp_path):
        cfg = parse_config(config_text(emu))

        class LatchAtSecondAngle(Session):
            def _capture(self, unit, todo):
                if unit.angle_index == 1:
                    emu.projector.estop = True  # someone presses the e-stop button
                return super()._capture(unit, todo)

        with pytest.raises(SessionError, match="emergency stop is latched"):
            LatchAtSecondAngle(tmp_path / "S", cfg, stream=io.StringIO()).run()
        moves = [c for c in emu.turntable.executed if c.startswith("MOVE")]
        assert moves == ["MOVE ABS 0"]  # never to 120 deg (12000 steps)
        assert verify_session(tmp_path / "S")["manifest_lines"] == 26  # the first angle


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT])
def test_stop_signals_switch_the_laser_off(emu, tmp_path, sig):
    _, proc = start_capture(tmp_path, paced_text(emu))
    try:
        wait_emitting(emu, proc)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    assert ("stopped; laser confirmed off (EMIT OFF acknowledged after the last EMIT ON); "
            "continue with --resume") in out
    assert emu.projector.emit is False and emu.projector.shutter is False
    assert emu.projector.watchdog_trips == 0  # the host switched it off, not the watchdog


class TestWatchdog:
    BRACKET = """
[plan]
angles_deg = [0.0]
wavelengths_nm = [635]
points = [[2000, 2000], [3000, 1000]]
exposures_ms = [150.0, 150.0, 150.0, 150.0]
power_mw = 4.0
dark_frames = false
"""

    def test_bracket_longer_than_the_watchdog(self, emu, tmp_path):
        # 4 x 150 ms = 600 ms of light per point against a 400 ms watchdog: the host pings
        # between exposures. (Without: a trip in every bracket, stopped after 3 failures.)
        text = paced_text(emu, self.BRACKET, watchdog_ms=400, max_consecutive_failures=2)
        summary, _ = run_session(emu, tmp_path / "S", text)
        assert summary["captured"] == 8
        assert verify_session(tmp_path / "S")["ok"]

    @pytest.mark.parametrize("old, new, msg", [
        ("exposures_ms = [150.0, 150.0, 150.0, 150.0]", "exposures_ms = [150.0, 201.0]",
         r"plan.exposures_ms: an exposure of 201 ms .* is not well under projector.watchdog_ms "
         r"= 400 .* at least 402"),
        ("dark_frames = false", "dark_frames = false\nsettle_ms = 250",
         r"plan.settle_ms: a settle time of 250 ms is not well under"),
    ])
    def test_long_exposure_or_settle_is_a_config_error(self, emu, old, new, msg):
        text = paced_text(emu, self.BRACKET, watchdog_ms=400)
        assert old in text
        with pytest.raises(ConfigError, match=msg):
            parse_config(text.replace(old, new))


def test_fault_in_the_very_first_connect_is_recovered(emu, tmp_path):
    emu.projector.faults.inject("disconnect")  # hits VER, the first command of connect()
    summary, _ = run_session(emu, tmp_path / "S", config_text(emu, max_consecutive_failures=5))
    assert summary["captured"] == 52 and summary["faults"] >= 1 and summary["recoveries"] >= 1
    assert verify_session(tmp_path / "S")["ok"]


def test_frames_are_written_while_the_camera_takes_the_next(emu, tmp_path):
    # A camera paced at 15 fps and frame writes of 40 ms each: written in line with acquisition
    # the frames would come at about 9 fps; written behind it, at the camera's 15 fps.
    plan = ONE_ROW.replace("grid_x = [100, 4000, 200]", "grid_x = [100, 4000, 12]").replace(
        "exposures_ms = [30.0]", "exposures_ms = [1.0, 8.0, 20.0]")
    s = Session(tmp_path / "S", parse_config(paced_text(emu, plan)), stream=io.StringIO())
    real = s.write_frame

    def slow_write(*a, **kw):
        time.sleep(0.04)
        return real(*a, **kw)

    s.write_frame = slow_write
    summary = s.run()
    assert summary["captured"] == 36
    t1 = [r["t1"] for r in Manifest.records(tmp_path / "S/manifest.jsonl")]
    fps = (len(t1) - 1) / (t1[-1] - t1[0])
    assert fps > 12.5, fps
    assert verify_session(tmp_path / "S")["ok"]


class TestFullDisk:
    def test_at_a_new_frames_folder_and_while_logging(self, emu, tmp_path, monkeypatch):
        # The disk fills up exactly when the first frames folder is created; while it is full,
        # events.jsonl cannot be written either. The session pauses, then completes.
        cfg = parse_config(config_text(emu, min_free_mb=1))
        out = io.StringIO()
        s = Session(tmp_path / "S", cfg, stream=out)
        full = {"on": False, "polls": 0, "hit": False}

        real_mkdir = Path.mkdir

        def mkdir(self, *a, **kw):
            if "frames" in self.parts and not full["hit"]:
                full["hit"] = full["on"] = True
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_mkdir(self, *a, **kw)

        def disk_free():
            if full["on"]:
                full["polls"] += 1
                full["on"] = full["polls"] <= 3
                return 0
            return 10**12

        class Events:
            def __init__(self, f):
                self.f = f

            def write(self, text):
                if full["on"]:
                    raise OSError(errno.ENOSPC, "No space left on device")
                return self.f.write(text)

            def flush(self):
                return self.f.flush()

            def close(self):
                return self.f.close()

        real_prepare = s._prepare

        def prepare():
            real_prepare()
            s._events = Events(s._events)

        monkeypatch.setattr(Path, "mkdir", mkdir)
        s._prepare = prepare
        s.disk_free = disk_free
        summary = s.run()
        assert full["hit"] and summary["pauses"] == 1
        assert "PAUSED, disk full (" in out.getvalue() and "No space left" in out.getvalue()
        assert verify_session(tmp_path / "S")["ok"]
        kinds = [e["event"] for e in events(tmp_path / "S")]
        assert "pause" not in kinds and "resume after pause" in kinds  # that line was lost


class TestCLIErrors:
    def one_line(self, r, prefix):
        lines = r.stderr.strip().splitlines()
        assert r.returncode != 0 and len(lines) == 1 and lines[0].startswith(prefix), r.stderr
        return lines[0]

    def test_config_is_a_folder_or_binary(self, tmp_path):
        line = self.one_line(rig_cli("capture", "--config", tmp_path, "--dry-run"),
                             "rig capture: error:")
        assert "is a folder, not a configuration file" in line
        (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00\x01binary\x80")
        line = self.one_line(rig_cli("capture", "--config", tmp_path / "bin.toml", "--dry-run"),
                             "rig capture: error:")
        assert "is not a UTF-8 text file" in line

    def test_out_is_a_file(self, emu, tmp_path):
        (tmp_path / "rig.toml").write_text(config_text(emu))
        (tmp_path / "afile").write_text("")
        line = self.one_line(rig_cli("capture", "--config", tmp_path / "rig.toml", "--out",
                                     tmp_path / "afile"), "rig capture: error:")
        assert "is a file, not a session folder" in line

    def test_unknown_fault_kind(self, tmp_path):
        line = self.one_line(rig_cli("emulate", "--dir", tmp_path / "e", "--faults",
                                     "explode=0.1", "--seconds", "0.1"), "rig emulate: error:")
        assert "--faults: kind must be one of lose, drop_bytes" in line

    def test_missing_serial_port_fails_fast(self, emu, tmp_path):
        text = config_text(emu).replace(str(emu.projector.port), str(tmp_path / "ttyUSB9"))
        (tmp_path / "rig.toml").write_text(text)
        t0 = time.monotonic()
        r = rig_cli("capture", "--config", tmp_path / "rig.toml", "--out", tmp_path / "S",
                    timeout=30)
        assert time.monotonic() - t0 < 15
        line = self.one_line(r, "rig capture: error:")
        assert f"no serial port {tmp_path / 'ttyUSB9'}" in line

    def test_mistyped_scene_path(self, emu, tmp_path):
        text = config_text(emu).replace(str(emu.scene.path), str(emu.scene.path) + "x")
        with pytest.raises(SessionError, match="no emulator scene file .*scene.statex"):
            run_session(emu, tmp_path / "S", text)
        assert not emu.projector.emit


def test_kill_before_session_json_is_resumable(emu, tmp_path):
    # What a kill -9 between rig.toml and session.json leaves behind.
    f = tmp_path / "S"
    (f / "calibration").mkdir(parents=True)
    (f / "rig.toml").write_text("half")
    (f / ".session.json.123.tmp").write_text("{")
    summary, _ = run_session(emu, f, resume=True)
    assert summary["captured"] == 52 and verify_session(f)["ok"]


def test_status_is_read_only(emu, tmp_path):
    (tmp_path / "rig.toml").write_text(config_text(emu))
    p = emu.projector
    with p.lock:
        p.wd_ms = 60000
        p.emit = p.shutter = True
    r = rig_cli("status", "--config", tmp_path / "rig.toml", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["projector"]["emitting"] is True
    assert p.executed == ["VER", "STATUS"] and emu.turntable.executed == ["VER", "SPR?", "POS?"]
    assert p.emit is True

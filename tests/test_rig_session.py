"""Capture sessions: configuration, plan, manifest, end-to-end captures against the emulators over
pseudo-terminals with each injected fault, kill -9 and resume, a full disk, and the CLI."""

import errno
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rig.config import parse_config
from rig.emulators import EmulatorSet
from rig.errors import ConfigError
from rig.frames import read_frame
from rig.plan import Plan
from rig.session import (
    DeviceLostError,
    Manifest,
    ManifestError,
    Session,
    SessionError,
    verify_session,
)

ROOT = Path(__file__).resolve().parents[1]

PLAN = """
[plan]
angles_deg = [0.0, 120.0]
wavelengths_nm = [635, 476]
grid_x = [1000, 3000, 3]
grid_y = [1500, 2500, 2]
exposures_ms = [0.5, 5.0]
power_mw = 4.0
dark_frames = true
"""


def config_text(emu, plan=PLAN, **session):
    sess = {"compression": '"zip"', "fsync": "false", "min_free_mb": 0, "pause_poll_s": 0.01,
            "max_consecutive_failures": 60}
    sess.update(session)
    return (f'[projector]\nport = "{emu.projector.port}"\ntimeout_s = 0.1\nwatchdog_ms = 1000\n\n'
            f'[turntable]\nport = "{emu.turntable.port}"\nsteps_per_rev = 36000\n'
            f"timeout_s = 0.1\npoll_interval_s = 0.002\nspeed_deg_s = 36000\n\n"
            f'[camera]\nkind = "emulated"\nscene = "{emu.scene.path}"\nwidth = 48\nheight = 32\n'
            f"fetch_timeout_s = 0.2\n" + plan + "\n[session]\n"
            + "".join(f"{k} = {v}\n" for k, v in sess.items()))


@pytest.fixture
def emu(tmp_path):
    with EmulatorSet(tmp_path / "emu", speed_deg_s=36000.0, late_s=0.25, silent_s=0.3,
                     down_s=0.05) as e:
        yield e


def run_session(emu, folder, text=None, **kw):
    cfg = parse_config(text or config_text(emu))
    out = io.StringIO()
    summary = Session(folder, cfg, stream=out, **kw).run()
    return summary, out.getvalue()


def expected_frames():
    # A naive loop over the plan, in capture order, kept here as the reference.
    out = []
    for a in (0.0, 120.0):
        out += [("dark", a, 0, -1, -1, e) for e in (0.5, 5.0)]
        for nm in (635, 476):
            for y in (1500, 2500):
                for x in (1000, 2000, 3000):
                    out += [("light", a, nm, x, y, e) for e in (0.5, 5.0)]
    return out


class TestConfig:
    def test_parse(self, emu):
        cfg = parse_config(config_text(emu))
        assert cfg.plan.points == ((1000, 1500), (2000, 1500), (3000, 1500), (1000, 2500),
                                   (2000, 2500), (3000, 2500))
        assert cfg.camera.width == 48 and cfg.session.compression == "zip"

    @pytest.mark.parametrize("old, new, msg", [
        ("power_mw = 4.0", "power_mw = 4.0\npowr_mw = 1", r"unknown key plan.powr_mw; allowed"),
        ("[plan]", "[plann]\nx = 1\n[plan]", r"unknown table \[plann\]"),
        ("power_mw = 4.0", "power_mw = 12.0",
         r"plan.power_mw must be in \[0.01, 10.0\]; got 12.0"),
        ("[635, 476]", "[635, 600]", r"plan.wavelengths_nm must be one of \[635, 532, 476\]"),
        ("[1000, 3000, 3]", "[1000, 5000, 3]", r"plan.grid_x\[1\] must be an integer in \[0, "),
        ("angles_deg = [0.0, 120.0]", "angles_deg = [0.0, 360.0]", r"must be in \[0, 360\)"),
        ("angles_deg = [0.0, 120.0]", "angle_count = 3\nangles_deg = [1.0]", "exactly one of"),
        ("dark_frames = true", 'dark_frames = "yes"', "plan.dark_frames must be true or false"),
        ("exposures_ms = [0.5, 5.0]", "exposures_ms = []", "must be a non-empty list"),
        ("grid_x", "#", "needs both grid_x and grid_y"),
        ("grid_x", "points = [[1, 2]]\n#", "needs either points or grid_x and grid_y"),
    ])
    def test_errors_name_the_key(self, emu, old, new, msg):
        text = config_text(emu)
        assert old in text
        with pytest.raises(ConfigError, match=msg):
            parse_config(text.replace(old, new, 1))

    def test_session_and_device_keys(self, emu):
        with pytest.raises(ConfigError, match="unknown key session.fsnyc"):
            parse_config(config_text(emu, fsnyc="true"))
        with pytest.raises(ConfigError, match="session.compression must be one of"):
            parse_config(config_text(emu, compression='"lzma"'))
        with pytest.raises(ConfigError, match=r"\[turntable\] needs steps_per_rev"):
            parse_config(config_text(emu).replace("steps_per_rev = 36000\n", ""))

    def test_angle_count(self, emu):
        text = config_text(emu).replace("angles_deg = [0.0, 120.0]",
                                        "angle_count = 4\nangle_start_deg = 45")
        assert parse_config(text).plan.angles_deg == (45.0, 135.0, 225.0, 315.0)


class TestPlan:
    def test_order_matches_naive_loop(self, emu):
        plan = Plan(parse_config(config_text(emu)).plan)
        got = [(s.kind, s.angle_deg, s.wavelength_nm, s.x, s.y, s.exposure_ms)
               for s in (plan.spec(i) for i in range(len(plan)))]
        assert got == expected_frames()
        units = list(plan.units())
        assert sum(u.count for u in units) == len(plan) == 52
        assert [i for u in units for i in range(u.start, u.start + u.count)] == list(range(52))

    def test_estimate(self, emu):
        cfg = parse_config(config_text(emu))
        plan = Plan(cfg.plan)
        # 26 frames per angle at max(exposure, 1/15 s) (all exposures are shorter than 1/15 s),
        # plus a 120 deg move at 36000 deg/s.
        assert plan.estimate_s(cfg.camera, cfg.turntable) == pytest.approx(52 / 15 + 120 / 36000)


class TestManifest:
    def test_torn_tail_is_cut_and_duplicates_refused(self, tmp_path):
        m = Manifest(tmp_path / "m.jsonl", 10, fsync=False)
        m.load()
        m.open()
        m.append([{"i": 3, "f": "a"}, {"i": 7, "f": "b"}])
        m.close()
        with open(tmp_path / "m.jsonl", "ab") as f:
            f.write(b'{"i":5,"fi')  # killed mid-append
        done = Manifest(tmp_path / "m.jsonl", 10).load()
        assert np.flatnonzero(done).tolist() == [3, 7]
        assert (tmp_path / "m.jsonl").read_bytes().endswith(b'"b"}\n')
        with open(tmp_path / "m.jsonl", "ab") as f:
            f.write(b'{"i":3,"f":"again"}\n')
        with pytest.raises(ManifestError, match="frame 3 is listed 2 times"):
            Manifest(tmp_path / "m.jsonl", 10).load()

    def test_failed_append_leaves_whole_lines(self, tmp_path, monkeypatch):
        m = Manifest(tmp_path / "m.jsonl", 10, fsync=False)
        m.load()
        m.open()
        m.append([{"i": 0}])
        real_write = os.write

        def short_write(fd, data):
            return real_write(fd, data[:5])

        monkeypatch.setattr(os, "write", short_write)
        with pytest.raises(OSError):
            m.append([{"i": 1}])
        monkeypatch.setattr(os, "write", real_write)
        m.close()
        assert (tmp_path / "m.jsonl").read_bytes() == b'{"i":0}\n'

    def test_million_lines(self, tmp_path):
        n = 1_000_000
        rec = ',"file":"frames/0000/00000000.exr","kind":"light","x":1,"y":2}\n'
        (tmp_path / "m.jsonl").write_text("".join(f'{{"i":{i}{rec}' for i in range(n)))
        t0 = time.perf_counter()
        done = Manifest(tmp_path / "m.jsonl", n).load()
        elapsed = time.perf_counter() - t0
        assert done.all()
        print(f"loaded 1e6 manifest lines in {elapsed:.2f} s")


class TestCapture:
    def test_clean_session(self, emu, tmp_path):
        # Reply timeouts of 0.5 s: "no faults" must hold on a loaded machine too.
        text = config_text(emu).replace("timeout_s = 0.1", "timeout_s = 0.5")
        summary, _ = run_session(emu, tmp_path / "S", text)
        assert summary["captured"] == 52 and summary["faults"] == 0
        rep = verify_session(tmp_path / "S")
        assert rep["ok"] and rep["manifest_lines"] == 52
        recs = list(Manifest.records(tmp_path / "S/manifest.jsonl"))
        assert [r["i"] for r in recs] == list(range(52))
        for rec, want in zip(recs, expected_frames(), strict=True):
            data, hdr = read_frame(tmp_path / "S" / rec["file"])
            assert (hdr["kind"], hdr["angle_deg"], hdr["wavelength_nm"], hdr["galvo_x"],
                    hdr["galvo_y"]) == want[:5]
            assert hdr["exposure_ms"] == pytest.approx(want[5])
            assert float(hdr["t_end_unix"]) >= float(hdr["t_start_unix"]) > 1.6e9
            assert data.shape == (32, 48)
        # The laser really was where the header says: the brightest pixel sits at the galvo spot.
        light = [r for r in recs if r["kind"] == "light" and r["exposure_ms"] == 0.5]
        for rec in light[:6]:
            data, hdr = read_frame(tmp_path / "S" / rec["file"])
            iy, ix = np.unravel_index(np.argmax(data), data.shape)
            assert abs(ix - hdr["galvo_x"] / 4095 * 47) <= 1.5
            assert abs(iy - hdr["galvo_y"] / 4095 * 31) <= 1.5
        dark = [r for r in recs if r["kind"] == "dark"]
        assert all(read_frame(tmp_path / "S" / r["file"])[0].mean() < 110 for r in dark)
        assert emu.projector.emit is False and emu.projector.shutter is False  # left safe
        assert json.loads((tmp_path / "S/session.json").read_text())["frames"] == 52

    @pytest.mark.parametrize("kind", ["lose", "drop_bytes", "garble", "late", "refuse", "silent",
                                      "disconnect"])
    def test_each_fault(self, emu, tmp_path, kind):
        emu.projector.faults.rates = {kind: 0.05}
        emu.turntable.faults.rates = {kind: 0.05}
        summary, _ = run_session(emu, tmp_path / "S")
        applied = emu.projector.faults.applied[kind] + emu.turntable.faults.applied[kind]
        assert applied > 0
        rep = verify_session(tmp_path / "S")
        assert rep["ok"], rep
        assert summary["captured"] == 52

    def test_camera_drops(self, emu, tmp_path):
        text = config_text(emu).replace("fetch_timeout_s = 0.2", "fetch_timeout_s = 0.05\n"
                                        "drop_rate = 0.1")
        summary, _ = run_session(emu, tmp_path / "S", text)
        assert summary["faults"] > 0 and verify_session(tmp_path / "S")["ok"]

    def test_existing_session_needs_resume_and_same_plan(self, emu, tmp_path):
        run_session(emu, tmp_path / "S")
        with pytest.raises(SessionError, match="already holds a session; pass --resume"):
            run_session(emu, tmp_path / "S")
        summary, out = run_session(emu, tmp_path / "S", resume=True)
        assert summary["captured"] == 0 and "is complete (52 frames)" in out
        changed = config_text(emu).replace("power_mw = 4.0", "power_mw = 3.0")
        with pytest.raises(SessionError, match="differs from the one"):
            run_session(emu, tmp_path / "S", changed, resume=True)

    def test_estop_stops_the_session(self, emu, tmp_path):
        emu.projector.estop = True
        with pytest.raises(SessionError, match="emergency stop is latched"):
            run_session(emu, tmp_path / "S")
        assert emu.projector.emit is False

    def test_device_gone_gives_up_with_laser_off(self, emu, tmp_path):
        emu.projector.faults.silent_s = 60.0
        emu.projector.faults.inject("silent")
        text = config_text(emu, max_consecutive_failures=2)
        with pytest.raises(DeviceLostError, match="stopped after 3 consecutive device failures; "
                           r"laser state unknown \(the projector was never reached"):
            run_session(emu, tmp_path / "S", text)

    def test_disk_full_pauses(self, emu, tmp_path):
        cfg = parse_config(config_text(emu, min_free_mb=100))
        out = io.StringIO()
        s = Session(tmp_path / "S", cfg, stream=out)
        free = iter([10**12] * 20 + [10**6] * 5)
        s.disk_free = lambda: next(free, 10**12)
        real = s.write_frame
        calls = {"n": 0}

        def flaky_write(*a, **kw):
            calls["n"] += 1
            if calls["n"] == 30:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(*a, **kw)

        s.write_frame = flaky_write
        summary = s.run()
        text = out.getvalue()
        assert summary["pauses"] == 2, text
        assert "PAUSED, disk full (below session.min_free_mb): 1 MB free" in text
        assert "No space left on device" in text and "nothing was lost" in text
        assert verify_session(tmp_path / "S")["ok"]
        assert not list((tmp_path / "S/tmp").iterdir())


def _capture_cmd(cfg_path, out):
    return [sys.executable, "-m", "rig", "capture", "--config", str(cfg_path), "--out", str(out),
            "--resume", "--no-progress"]


def _lines(path):
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def kill_and_resume(emu, tmp_path, kills, rng, *, text, timeout_s=120):
    """Run `rig capture` in a subprocess, kill -9 it ``kills`` times at random moments, then let
    it finish. Returns the session folder."""
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    out = tmp_path / "S"
    manifest = out / "manifest.jsonl"
    total = len(Plan(parse_config(text).plan))
    for k in range(kills + 1):
        proc = subprocess.Popen(_capture_cmd(cfg, out), cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT)
        if k < kills:
            start = _lines(manifest)
            target = start + int(rng.integers(1, max(2, (total - start) // (kills - k + 1))))
            deadline = time.monotonic() + timeout_s
            while _lines(manifest) < target and proc.poll() is None:
                assert time.monotonic() < deadline, "capture made no progress"
                time.sleep(0.002)
            time.sleep(float(rng.uniform(0, 0.05)))  # anywhere inside the next frame
            proc.send_signal(signal.SIGKILL)
        stdout, _ = proc.communicate(timeout=timeout_s)
        if k == kills:
            assert proc.returncode == 0, stdout.decode()
    return out


class TestKillAndResume:
    def test_kill_minus_nine_three_times(self, emu, tmp_path):
        rng = np.random.default_rng(7)
        out = kill_and_resume(emu, tmp_path, 3, rng, text=config_text(emu))
        rep = verify_session(out)
        assert rep["ok"], rep
        assert rep["manifest_lines"] == 52
        starts = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()
                  if '"start"' in line]
        assert len(starts) == 4

    def test_watchdog_turns_laser_off_after_a_kill(self, emu, tmp_path):
        text = config_text(emu).replace("watchdog_ms = 1000", "watchdog_ms = 200")
        cfg = tmp_path / "rig.toml"
        cfg.write_text(text)
        proc = subprocess.Popen(_capture_cmd(cfg, tmp_path / "S"), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not emu.projector.emit:
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.001)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        time.sleep(0.5)
        assert emu.projector.emit is False and emu.projector.watchdog_trips >= 1


class TestCLI:
    def run_cli(self, *args):
        return subprocess.run([sys.executable, "-m", "rig", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)

    def test_dry_run(self, emu, tmp_path):
        (tmp_path / "rig.toml").write_text(config_text(emu))
        r = self.run_cli("capture", "--config", str(tmp_path / "rig.toml"), "--dry-run")
        assert r.returncode == 0, r.stderr
        assert "frames:       52 (26 per angle)" in r.stdout
        assert "duration:     about 0:00:03 at 15 fps" in r.stdout
        assert "frame 0: dark angle 0 deg, exposure 0.5 ms" in r.stdout
        assert not (tmp_path / "S").exists()

    def test_config_error_is_one_line(self, emu, tmp_path):
        (tmp_path / "rig.toml").write_text(config_text(emu).replace("[plan]", "[plan]\nfoo = 1"))
        r = self.run_cli("capture", "--config", str(tmp_path / "rig.toml"), "--out", "x")
        assert r.returncode == 2
        assert r.stderr.strip().splitlines() == [
            "rig capture: error: load_config(): unknown key plan.foo; allowed keys in [plan]: "
            "angle_count, angle_start_deg, angles_deg, dark_frames, exposures_ms, grid_x, "
            "grid_y, points, power_mw, settle_ms, wavelengths_nm"]

    def test_capture_status_home_estop_verify(self, emu, tmp_path):
        cfg = tmp_path / "rig.toml"
        cfg.write_text(config_text(emu))
        r = self.run_cli("status", "--config", str(cfg), "--json")
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        assert st["turntable"]["homed"] is False and st["projector"]["emitting"] is False
        r = self.run_cli("home", "--config", str(cfg))
        assert r.returncode == 0 and "turntable homed: 0.000 deg" in r.stdout
        r = self.run_cli("capture", "--config", str(cfg), "--out", str(tmp_path / "S"))
        assert r.returncode == 0, r.stderr
        assert "52 frames captured" in r.stdout and "fps" in r.stderr  # the progress bar
        r = self.run_cli("verify", str(tmp_path / "S"))
        assert r.returncode == 0 and "52 planned, 52 in the manifest, 0 missing" in r.stdout
        r = self.run_cli("estop", "--config", str(cfg))
        assert r.returncode == 0 and emu.projector.estop
        r = self.run_cli("status", "--config", str(cfg))
        assert "e-stop LATCHED" in r.stdout
        r = self.run_cli("estop", "--config", str(cfg), "--reset")
        assert r.returncode == 0 and not emu.projector.estop

    def test_no_torch(self):
        # rig shares torchsss's torch-free helpers (atomic writes, the CLI's error line) and
        # nothing else of torchsss
        code = ("import sys, rig.cli, rig.session, rig.emulators, rig.camera, rig.hdr; "
                "print(sorted(m for m in sys.modules if m.split('.')[0] in "
                "('torch', 'torchsss')))")
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        allowed = ["torchsss", "torchsss._cli_errors", "torchsss.io", "torchsss.io.files"]
        assert r.returncode == 0 and r.stdout.strip() == str(allowed), r.stderr

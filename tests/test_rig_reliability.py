"""Issue 14, the rig: `rig verify` never opens a path outside the session, a turntable whose steps
per revolution differ from rig.toml is refused before anything moves, `--resume` retakes frames
whose file is missing or damaged, a damaged session.json is a one-line error, a lost device is a
device error that says what is known about the laser, every recovered fault is counted and
logged, and the example `rig emulate --write-config` writes is small."""

import json
import re
import subprocess
import sys
import threading
import time

import pytest
from test_rig_drivers import cmd, rep
from test_rig_session import ROOT, config_text, run_session

from rig import frames as frameio
from rig.config import parse_config
from rig.emulators import EmulatorSet
from rig.errors import ConfigError
from rig.plan import Plan
from rig.protocol import LineClient
from rig.session import DeviceLostError, Manifest, ManifestError, SessionError, verify_session
from rig.testing import expected_protocol
from rig.turntable import Turntable


@pytest.fixture
def emu(tmp_path):
    with EmulatorSet(tmp_path / "emu", speed_deg_s=36000.0, late_s=0.25, silent_s=0.3,
                     down_s=0.05) as e:
        yield e


def rig_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "rig", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def one_error_line(r, prefix, code):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith(prefix), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def snapshot(folder):
    """Every file of a session folder but its log and lock, as bytes (what must not be lost)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in ("events.jsonl", "session.lock")}


def events(folder):
    return [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]


@pytest.fixture
def session(emu, tmp_path):
    """A finished 52-frame session and its rig.toml."""
    (tmp_path / "rig.toml").write_text(config_text(emu))
    run_session(emu, tmp_path / "S")
    return tmp_path / "S", tmp_path / "rig.toml"


def rewrite_line(folder, k, **fields):
    """Change manifest line ``k`` (0-based)."""
    lines = (folder / "manifest.jsonl").read_text().splitlines()
    rec = json.loads(lines[k])
    rec.update(fields)
    lines[k] = json.dumps(rec, separators=(",", ":"))
    (folder / "manifest.jsonl").write_text("\n".join(lines) + "\n")


# -- 1. rig verify stays inside the session ------------------------------------------------------
class TestVerifyPaths:
    @pytest.mark.parametrize("bad", ["../../../../etc/passwd", "/etc/passwd",
                                     "frames/../../outside.exr"])
    def test_path_outside_is_refused_and_never_opened(self, session, monkeypatch, bad):
        folder, _ = session
        rewrite_line(folder, 3, file=bad)
        before = snapshot(folder)
        r = rig_cli("verify", folder)
        line = one_error_line(r, "rig verify: error:", 2)
        assert f"manifest.jsonl line 4: file must be a relative path inside the session folder; " \
               f"got {bad!r}" in line
        opened = []
        real = frameio.read_frame
        monkeypatch.setattr(frameio, "read_frame", lambda p, **kw: opened.append(p) or real(p))
        with pytest.raises(ManifestError, match="line 4"):
            verify_session(folder)
        assert opened == [] and snapshot(folder) == before

    def test_symlink_out_of_the_session_is_refused(self, session, tmp_path):
        folder, _ = session
        (tmp_path / "elsewhere").mkdir()
        (folder / "frames/link").symlink_to(tmp_path / "elsewhere")
        rewrite_line(folder, 0, file="frames/link/x.exr")
        with pytest.raises(ManifestError, match=r"line 1: file must point inside the session "
                           r"folder; got 'frames/link/x.exr' \(resolves outside\)"):
            verify_session(folder)

    def test_unparsable_line_names_it(self, session):
        folder, _ = session
        lines = (folder / "manifest.jsonl").read_text().splitlines()
        lines[5] = lines[5][:-10]  # a line torn in the middle of the file
        (folder / "manifest.jsonl").write_text("\n".join(lines) + "\n")
        line = one_error_line(rig_cli("verify", folder), "rig verify: error:", 2)
        assert "manifest.jsonl line 6: not a JSON record" in line

    def test_resume_retakes_a_frame_listed_outside(self, session):
        folder, cfg = session
        rewrite_line(folder, 3, file="../../../../etc/passwd")
        r = rig_cli("capture", "--config", cfg, "--out", folder, "--resume", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert "1 frames captured (51 were already done, 1 retaken)" in r.stdout
        assert verify_session(folder)["ok"]


# -- 2. steps per revolution ---------------------------------------------------------------------
class TestStepsPerRev:
    def test_driver_reads_and_compares(self):
        pairs = [(cmd(0, "SPR?"), rep(0, "OK IDLE WH 36000")),
                 (cmd(1, "SPR?"), rep(1, "OK IDLE WH 36000"))]
        with expected_protocol(Turntable, pairs, steps_per_rev=3600) as t:
            assert t.device_steps_per_rev() == 36000
            with pytest.raises(ConfigError, match=r"turntable.steps_per_rev is 3600, but the "
                               r"turntable reports 36000 steps per revolution \(SPR\?\): every "
                               r"angle would be off by a factor 10; set steps_per_rev = 36000"):
                t.check_steps_per_rev()

    def test_a_device_that_cannot_say(self):
        with expected_protocol(Turntable, [(cmd(0, "SPR?"), rep(0, "RJ IDLE WH BADCMD"))],
                               steps_per_rev=3600) as t:
            assert t.check_steps_per_rev() is None

    def test_mismatch_is_refused_before_anything_moves(self, emu, tmp_path):
        cfg = tmp_path / "rig.toml"
        cfg.write_text(config_text(emu).replace("steps_per_rev = 36000", "steps_per_rev = 3600"))
        r = rig_cli("capture", "--config", cfg, "--out", tmp_path / "S", "--no-progress")
        line = one_error_line(r, "rig capture: error:", 2)
        assert "turntable.steps_per_rev is 3600, but the turntable reports 36000" in line
        assert emu.turntable.executed == ["VER", "SPR?"]  # no HOME, no MOVE
        assert "EMIT ON" not in emu.projector.executed
        assert Manifest.indices((tmp_path / "S/manifest.jsonl").read_bytes()).size == 0
        # Fixed, the same command starts the (frameless) session afresh, at the right angles.
        cfg.write_text(config_text(emu))
        r = rig_cli("capture", "--config", cfg, "--out", tmp_path / "S", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert verify_session(tmp_path / "S")["ok"]
        recs = list(Manifest.records(tmp_path / "S/manifest.jsonl"))
        assert {r["angle_deg"] for r in recs} == {0.0, 120.0}
        assert emu.scene.get()["angle_deg"] == pytest.approx(120.0)  # the table really is there
        assert [e["event"] for e in events(tmp_path / "S")].count("restart") == 1

    def test_a_session_with_frames_is_not_restarted(self, session):
        folder, cfg = session
        with pytest.raises(SessionError, match="already holds a session; pass --resume"):
            run_session(None, folder, cfg.read_text())

    def test_unverifiable_device_warns(self, emu, tmp_path):
        emu.turntable.report_spr = False
        summary, out = run_session(emu, tmp_path / "S")
        assert summary["captured"] == 52
        assert "cannot report its steps per revolution (SPR?); trusting " \
               "turntable.steps_per_rev = 36000" in out
        assert "steps_per_rev unverified" in [e["event"] for e in events(tmp_path / "S")]

    def test_status_shows_a_mismatch(self, emu, tmp_path):
        cfg = tmp_path / "rig.toml"
        cfg.write_text(config_text(emu).replace("steps_per_rev = 36000", "steps_per_rev = 3600"))
        r = rig_cli("status", "--config", cfg)
        assert r.returncode == 0, r.stderr
        assert "MISMATCH: the device reports 36000 steps per revolution, rig.toml says 3600" \
            in r.stdout
        r = rig_cli("status", "--config", cfg, "--json")
        assert json.loads(r.stdout)["turntable"]["device_steps_per_rev"] == 36000


# -- 3. resume retakes missing and damaged frames ------------------------------------------------
class TestResumeRetakes:
    def damage(self, folder):
        (folder / "frames/0000/00000005.exr").unlink()
        p = folder / "frames/0000/00000007.exr"
        b = bytearray(p.read_bytes())
        b[-10] ^= 0xFF  # inside the last compressed chunk
        p.write_bytes(bytes(b))
        rep_ = verify_session(folder)
        assert not rep_["ok"] and len(rep_["bad_files"]) == 2

    def test_cli_resume_retakes(self, session):
        folder, cfg = session
        self.damage(folder)
        good = {k: v for k, v in snapshot(folder).items() if k.startswith("frames/")
                and not k.endswith(("00000005.exr", "00000007.exr"))}
        r = rig_cli("capture", "--config", cfg, "--out", folder, "--resume", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert "2 frames captured (50 were already done, 2 retaken)" in r.stdout
        assert "2 frames listed in the manifest are missing or damaged and are taken again " \
               "(manifest lines 6, 8;" in r.stderr
        rep_ = verify_session(folder)
        assert rep_["ok"] and rep_["manifest_lines"] == 52, rep_
        after = snapshot(folder)
        assert all(after[k] == v for k, v in good.items())  # nothing else was touched
        retakes = [e for e in events(folder) if e["event"] == "retake"]
        assert [e["line"] for e in retakes] == [6, 8]
        assert "frame 5: file missing" in retakes[0]["reason"]
        r = rig_cli("verify", folder)
        assert r.returncode == 0 and "0 bad files" in r.stdout

    def test_no_read_retakes_only_missing_files(self, emu, session):
        folder, cfg = session
        self.damage(folder)
        summary, _ = run_session(emu, folder, cfg.read_text(), resume=True, read_back=False)
        assert summary["retaken"] == 1 and summary["captured"] == 1
        assert [b.split(":")[0] for b in verify_session(folder)["bad_files"]] == [
            "frames/0000/00000007.exr"]

    def test_no_read_needs_resume(self, session, tmp_path):
        _, cfg = session
        line = one_error_line(rig_cli("capture", "--config", cfg, "--out", tmp_path / "T",
                                      "--no-read"), "rig capture: error:", 2)
        assert "--no-read applies to --resume only" in line


# -- 4. a damaged session.json ------------------------------------------------------------------
class TestDamagedSessionJson:
    @pytest.mark.parametrize("damage", [lambda t: t[:40], lambda t: "[1, 2]",
                                        lambda t: t.replace('"frames": 52', '"frames": "x"')])
    def test_verify_and_resume_one_line(self, session, damage):
        folder, cfg = session
        p = folder / "session.json"
        p.write_text(damage(p.read_text()))
        before = snapshot(folder)
        for args, prefix in ((("verify", folder), "rig verify: error:"),
                             (("capture", "--config", cfg, "--out", folder, "--resume",
                               "--no-progress"), "rig capture: error:")):
            line = one_error_line(rig_cli(*args), prefix, 2)
            assert str(p) in line
        assert snapshot(folder) == before  # nothing written, nothing lost

    def test_truncated_names_the_damage(self, session):
        folder, _ = session
        p = folder / "session.json"
        p.write_text(p.read_text()[:40])
        line = one_error_line(rig_cli("verify", folder), "rig verify: error:", 2)
        assert re.search(r"session.json is damaged \(truncated or not JSON: .*\); it is written "
                         r"once, when the session starts", line), line


# -- 5. a device lost mid-capture ---------------------------------------------------------------
class TestDeviceLost:
    def test_cli_exits_1_and_says_the_laser_state_is_unknown(self, emu, tmp_path):
        text = config_text(emu, max_consecutive_failures=3).replace(
            "fetch_timeout_s = 0.2", "fetch_timeout_s = 0.5\npace = true")
        cfg = tmp_path / "rig.toml"
        cfg.write_text(text)
        proc = subprocess.Popen([sys.executable, "-m", "rig", "capture", "--config", str(cfg),
                                 "--out", str(tmp_path / "S"), "--no-progress"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while not emu.projector.emit:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.002)
        emu.stop()  # both devices vanish, the laser on
        _, err = proc.communicate(timeout=120)
        lines = [ln for ln in err.strip().splitlines() if not ln.startswith("rig capture: fault")]
        assert proc.returncode == 1, err
        assert len(lines) == 1 and lines[0].startswith(
            "rig capture: device error: stopped after 4 consecutive device failures; laser state "
            "UNKNOWN: the projector did not acknowledge EMIT OFF; its watchdog switches the beam "
            "off 1000 ms after the last command"), err
        rep_ = verify_session(tmp_path / "S")  # what was taken is intact
        assert rep_["bad_files"] == [] and rep_["duplicated"] == 0
        assert [e["event"] for e in events(tmp_path / "S")][-1] == "gave up"

    def test_laser_confirmed_off_when_the_projector_answers(self, emu, tmp_path):
        emu.turntable.faults.silent_s = 60.0

        def lose_turntable():  # the turntable goes away during the first angle
            while len(emu.projector.executed) < 12:
                time.sleep(0.001)
            emu.turntable.faults.inject("silent")

        threading.Thread(target=lose_turntable, daemon=True).start()
        text = config_text(emu, max_consecutive_failures=2).replace(
            "fetch_timeout_s = 0.2", "fetch_timeout_s = 0.5\npace = true")
        with pytest.raises(DeviceLostError, match=r"stopped after 3 consecutive device failures; "
                           r"laser confirmed off \(EMIT OFF acknowledged after the last EMIT ON\)"
                           r"; last: turntable: "):
            run_session(emu, tmp_path / "S", text)
        assert emu.projector.emit is False
        rep_ = verify_session(tmp_path / "S")
        assert rep_["manifest_lines"] > 0 and rep_["bad_files"] == []


# -- 6. every recovery counted and logged --------------------------------------------------------
class TestRecoveries:
    def test_hook_reports_the_resend(self):
        class _Dev:
            def __init__(self, transport):
                self.client = LineClient(transport, device="dev", timeout_s=0.01)

        seen = []
        with expected_protocol(_Dev, [(cmd(0, "PING"), None), (cmd(0, "PING"), rep(0))]) as d:
            d.client.on_recovered = lambda *a: seen.append(a)
            d.client.request("PING")
        assert seen == [("dev", "PING", ["timeout"])]

    def test_ten_lost_replies(self, emu, tmp_path):
        for _ in range(10):
            emu.projector.faults.inject("lose", after=4)
        cfg = tmp_path / "rig.toml"
        cfg.write_text(config_text(emu))
        r = rig_cli("capture", "--config", cfg, "--out", tmp_path / "S", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert emu.projector.faults.applied["lose"] == 10
        assert "; 10 faults recovered (10 by resending a command, 0 by reconnecting; each in " \
               "events.jsonl)" in r.stdout
        rec = [e for e in events(tmp_path / "S") if e["event"] == "recovered"]
        assert len(rec) == 10
        assert all(e["device"] == "projector" and e["problems"] == ["timeout"] for e in rec)
        assert verify_session(tmp_path / "S")["ok"]


# -- 7. the example configuration ---------------------------------------------------------------
def test_written_example_is_small_and_says_how_to_scale(tmp_path):
    path = tmp_path / "rig.toml"
    r = rig_cli("emulate", "--dir", tmp_path / "emu", "--write-config", path, "--seconds", "0.1")
    assert r.returncode == 0, r.stderr
    text = path.read_text()
    n = len(Plan(parse_config(text).plan))
    assert 20 <= n <= 60
    m = re.search(r"# A small example: .* = (\d+)\n", text)
    assert m and int(m.group(1)) == n
    # The comment's recipe for a full scan gives the count the comment states.
    m = re.search(r"so (\d+) x \(.*\) = ([\d,]+) frames", text)
    big = (text.replace("angle_count = 2", f"angle_count = {m.group(1)}")
           .replace("grid_x = [1024, 3072, 2]", "grid_x = [512, 3584, 8]")
           .replace("grid_y = [2048, 2048, 1]", "grid_y = [512, 3584, 8]"))
    assert len(Plan(parse_config(big).plan)) == int(m.group(2).replace(",", ""))
    r = rig_cli("capture", "--config", path, "--dry-run")
    assert r.returncode == 0 and f"frames:       {n} " in r.stdout

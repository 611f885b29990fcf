"""Soak: a 6,944-frame session against the emulators over pseudo-terminals, with random faults on
both serial devices and the camera, killed with SIGKILL five times at random moments. Afterwards
every planned frame is in the manifest exactly once and every EXR reads back with its checksum.

Frames are 32 x 24 pixels (the protocol, manifest and EXR path are the same as at 640 x 480; the
small frames keep the run within about half a minute on two cores; the plan was 20,000 frames,
70 s, until the suite outgrew its 10-minute budget) and fsync is off (a SIGKILL
does not lose the page cache; fsync only matters for power loss).
"""

import numpy as np
import pytest
from test_rig_session import config_text, kill_and_resume

from rig.config import parse_config
from rig.emulators import EmulatorSet
from rig.plan import Plan
from rig.session import verify_session

SOAK_PLAN = """
[plan]
angle_count = 8
wavelengths_nm = [635, 532, 476]
grid_x = [100, 4000, 17]
grid_y = [100, 4000, 17]
exposures_ms = [1.0]
power_mw = 2.0
dark_frames = true
"""

RATES = {"lose": 0.0005, "drop_bytes": 0.0005, "garble": 0.001, "late": 0.0003,
         "refuse": 0.001, "silent": 0.00005, "disconnect": 0.00005}


@pytest.mark.slow
def test_soak_7000_frames_five_kills(tmp_path):
    with EmulatorSet(tmp_path / "emu", rates=RATES, seed=11, speed_deg_s=36000.0, late_s=0.2,
                     silent_s=0.3, down_s=0.05) as emu:
        text = config_text(emu, SOAK_PLAN).replace("width = 48\nheight = 32",
                                                   "width = 32\nheight = 24\ndrop_rate = 0.0003")
        n = len(Plan(parse_config(text).plan))
        assert n == 6944
        out = kill_and_resume(emu, tmp_path, 5, np.random.default_rng(3), text=text,
                              timeout_s=170)
        applied = emu.projector.faults.applied + emu.turntable.faults.applied
    rep = verify_session(out)
    assert rep["ok"], {k: rep[k] for k in ("missing", "duplicated")} | {
        "bad": rep["bad_files"][:5]}
    assert rep["manifest_lines"] == n
    assert sum(applied.values()) > 5, applied
    starts = (out / "events.jsonl").read_text().count('"event": "start"')
    assert starts == 6
    exr = sorted((out / "frames").rglob("*.exr"))
    assert len(exr) == n  # no stray or repeated files either

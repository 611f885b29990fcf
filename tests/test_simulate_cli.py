"""``torchsss simulate``: end to end, --json, resume and one-line errors."""

from __future__ import annotations

import json

from torchsss.cli import main
from torchsss.data.dataset import ImpulseDataset

SMALL = ["--object", "sphere", "--size-mm", "8", "--faces", "500", "--voxel-mm", "0.5",
         "--texels-per-mm", "2", "--quiet"]


def test_simulate_json_and_resume(tmp_path, capsys):
    out = tmp_path / "ds"
    rc = main(["simulate", *SMALL, "--impulses", "2", "--wavelengths", "635,532",
               "--material", "inclusions", "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["impulses"] == 4 and summary["written"] == 4
    ds = ImpulseDataset(out)
    assert ds.wavelengths_nm == [635.0, 532.0] and len(ds) == 4
    assert (out / "preview.png").stat().st_size > 0
    assert main(["simulate", *SMALL, "--impulses", "2", "--wavelengths", "635,532",
                 "--material", "inclusions", "--out", str(out)]) == 0
    assert "(0 written now)" in capsys.readouterr().out


def test_list_presets(capsys):
    assert main(["simulate", "--material", "list"]) == 0
    names = capsys.readouterr().out.split()
    assert "marble-veined" in names and "homogeneous:Marble" in names


def test_errors_are_one_line(tmp_path, capsys):
    cases = [
        (["--material", "granite", "--out", str(tmp_path / "a")], "name must be one of"),
        (["--object", str(tmp_path / "none.obj"), "--out", str(tmp_path / "b")],
         "object must be a built-in"),
        (["--object", "plane", "--out", str(tmp_path / "c")], "closed (watertight)"),
        (["--impulses", "0", "--out", str(tmp_path / "d")], "impulses must be an int >= 1"),
        ([], "--out DIR is required"),
    ]
    for extra, msg in cases:
        assert main(["simulate", *SMALL, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("torchsss simulate: error:") and msg in err
        assert len(err.splitlines()) == 1

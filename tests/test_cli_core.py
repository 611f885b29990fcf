"""The `torchsss` command line: help everywhere, materials, profile, one-line errors."""

import json
import subprocess
import sys

import pytest

from torchsss.cli import build_parser, main


def run(*args):
    return subprocess.run([sys.executable, "-m", "torchsss", *args], capture_output=True,
                          text=True, timeout=300)


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert {"materials", "profile"} <= set(sub.choices)
    for name in sub.choices:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "usage: torchsss" in capsys.readouterr().out


def test_materials_json(capsys):
    assert main(["materials", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    marble = next(r for r in rows if r["name"] == "Marble")
    assert marble["sigma_s_prime_mm"] == [2.19, 2.62, 3.0]
    assert marble["total_diffuse_reflectance"][0] == pytest.approx(0.83019, abs=1e-5)
    assert next(r for r in rows if r["name"] == "Espresso")["kind"] == "absorbing"


def test_profile_plot_and_json(tmp_path, capsys):
    out = tmp_path / "marble.png"
    assert main(["profile", "--material", "marble", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert res["material"] == "Marble" and res["r_mm"][0] == 0.0
    assert len(res["Rd_per_mm2"][0]) == 3
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temporary file


def test_profile_better_dipole_table(capsys):
    assert main(["profile", "--material", "skin1", "--model", "better-dipole"]) == 0
    text = capsys.readouterr().out
    assert "Skin1" in text and "better-dipole" in text and "total" in text


@pytest.mark.parametrize("args,msg", [
    (["profile", "--material", "jade"], "name must be one of the presets"),
    (["profile", "--r-max", "-3"], "--r-max must be a positive number of mm; got -3.0"),
    (["profile", "--eta", "0"], "--eta must be > 0; got 0.0"),
    (["profile", "--eta", "4"], "eta must lie in [1.0, 3.0]; got 4.0"),
])
def test_bad_input_one_line(args, msg):
    p = run(*args)
    assert p.returncode == 2
    assert msg in p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_os_error_is_one_line(tmp_path):
    p = run("profile", "--out", str(tmp_path))  # a directory
    assert p.returncode == 2 and "torchsss profile: error:" in p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_no_command_prints_help():
    p = run()
    assert p.returncode == 2 and "usage: torchsss" in p.stderr

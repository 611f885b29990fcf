"""The command line under bad input and faults (issue 14): one overwrite policy, one-line usage
errors, a full disk (one line naming the path, exit 1, nothing half-written), unreadable meshes and
models, a closed pipe, and progress bars that end at their total.

A full disk is simulated in-process by making the writer raise ``OSError(ENOSPC)`` the way the
real ones do (``torch.save`` wraps it in a ``RuntimeError``, the ONNX exporter in its own error);
one test uses a real 8 KiB tmpfs where unprivileged mount namespaces are allowed.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchsss.cli import main

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))

ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def listing(d: Path) -> dict:
    """Every file under ``d`` (hidden ones included) with its SHA-256."""
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def raise_wrapped(wrapper: type[Exception], msg: str):
    """Raise ``wrapper(msg)`` while handling ``OSError(ENOSPC)``, as torch.save does."""
    try:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    except OSError:
        raise wrapper(msg)  # noqa: B904 - the implicit context is what the real writers leave


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A tiny dataset, a fitted checkpoint and its export (shared, read-only)."""
    from test_fit import small_config, truth_model, write_dataset

    root = tmp_path_factory.mktemp("fitted")
    truth, _ = truth_model(small_config())
    write_dataset(root / "data", truth, list(range(0, truth.n_texels, 19)))
    toml = root / "FIT.toml"
    toml.write_text('seed = 3\nthreads = 1\ncheckpoint_every = 4\n'
                    '[model]\nsigma_a = [0.05]\nsigma_s_prime = [1.0]\neta = 1.3\n'
                    'kernel_size = 5\n[optim]\nsteps = 8\nbatch_size = 4\n')
    assert main(["fit", "--data", str(root / "data"), "--out", str(root / "model.pt"),
                 "--config", str(toml), "--quiet", "--no-report"]) == 0
    assert main(["export", str(root / "model.pt"), "--out", str(root / "m.onnx"),
                 "--quiet"]) == 0
    return root


def fit_args(root, out, *extra):
    return ["fit", "--data", str(root / "data"), "--out", str(out), "--config",
            str(root / "FIT.toml"), "--quiet", *extra]


def relight_args(root, out, *extra):
    return ["relight", str(root / "m.onnx"), "--mesh", str(root / "data" / "mesh.ply"),
            "--size", "16x12", "--out", str(out), *extra]


# -- one overwrite policy ---------------------------------------------------------------------


class TestOverwritePolicy:
    @pytest.mark.parametrize("cmd", ["mc", "atlas", "profile"])
    def test_existing_file_refused_then_replaced(self, cmd, tmp_path, capsys):
        out = tmp_path / {"mc": "p.npz", "atlas": "a.npz", "profile": "p.png"}[cmd]
        args = {"mc": ["mc", "--sigma-a", "0.5", "--sigma-s", "2", "--eta", "1.4",
                       "--photons", "64", "--batches", "2", "--quiet"],
                "atlas": ["atlas", "builtin:plane", "--size-mm", "4", "--faces", "50",
                          "--texels-per-mm", "2"],
                "profile": ["profile"]}[cmd] + ["--out", str(out)]
        out.write_bytes(b"earlier result")
        assert main(args) == 2
        err = one_line(capsys)
        assert err == (f"torchsss {cmd}: error: --out {str(out)!r} exists; pass --overwrite "
                       f"to replace it")
        assert out.read_bytes() == b"earlier result"
        assert main([*args, "--overwrite"]) == 0
        assert out.read_bytes() != b"earlier result"
        assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]

    def test_export_refuses_model_and_sidecar(self, fitted, tmp_path, capsys):
        shutil.copy(fitted / "m.onnx", tmp_path / "m.onnx")
        before = listing(tmp_path)
        args = ["export", str(fitted / "model.pt"), "--out", str(tmp_path / "m.onnx"), "--quiet"]
        assert main(args) == 2
        assert "m.onnx' exists; pass --overwrite" in one_line(capsys)
        assert listing(tmp_path) == before
        (tmp_path / "m.onnx").unlink()
        (tmp_path / "m.json").write_text("{}")
        assert main(args) == 2
        assert "m.json' exists; pass --overwrite" in one_line(capsys)
        assert listing(tmp_path) == {"m.json": hashlib.sha256(b"{}").hexdigest()}
        assert main([*args, "--overwrite"]) == 0
        assert json.loads((tmp_path / "m.json").read_text())["onnx_file"] == "m.onnx"

    def test_relight_refuses_a_used_folder(self, fitted, tmp_path, capsys):
        out = tmp_path / "rl"
        assert main(relight_args(fitted, out, "--quiet")) == 0
        before = listing(out)
        assert main(relight_args(fitted, out, "--quiet", "--light", "laser")) == 2
        assert f"--out {str(out)!r} exists; pass --overwrite" in one_line(capsys)
        assert listing(out) == before
        assert main(relight_args(fitted, out, "--quiet", "--light", "laser", "--json",
                                 "--overwrite")) == 0
        assert json.loads(capsys.readouterr().out)["light"]["kind"] == "laser"
        assert json.loads((out / "relight.json").read_text())["light"]["kind"] == "laser"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rl"]  # no staging folder left

    def test_fit_refuses_report_and_resume_with_overwrite(self, fitted, tmp_path, capsys):
        out = tmp_path / "model.pt"
        (tmp_path / "model_report").mkdir()
        (tmp_path / "model_report" / "mine.txt").write_text("keep")
        assert main(fit_args(fitted, out)) == 2
        assert "--report" in one_line(capsys) and not out.exists()
        assert main(fit_args(fitted, out, "--resume", "--overwrite")) == 2
        assert "pass one of them" in one_line(capsys)
        shutil.copy(fitted / "model.pt", out)
        assert main(fit_args(fitted, out)) == 2
        assert "exists; pass --resume to continue it or --overwrite" in one_line(capsys)
        assert main(fit_args(fitted, out, "--overwrite")) == 0
        assert not (tmp_path / "model_report" / "mine.txt").exists()
        assert (tmp_path / "model_report" / "report.json").is_file()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]

    @pytest.mark.parametrize("cmd", ["demo", "simulate"])
    def test_demo_and_simulate_refuse_other_files(self, cmd, tmp_path, capsys):
        (tmp_path / "mine.txt").write_text("keep")
        assert main([cmd, "--out", str(tmp_path)]) == 2
        err = one_line(capsys)
        assert str(tmp_path) in err and "pass --overwrite" in err
        assert listing(tmp_path) == {"mine.txt": hashlib.sha256(b"keep").hexdigest()}

    def test_demo_and_simulate_take_overwrite(self):
        from torchsss.cli import build_parser

        p = build_parser()
        for cmd in ("demo", "simulate", "fit", "mc", "atlas", "export", "relight", "profile"):
            assert p.parse_args([cmd, "--overwrite"] if cmd in ("demo", "simulate")
                                else {"fit": ["fit", "--data", "d", "--out", "o"],
                                      "mc": ["mc", "--sigma-a", "1", "--sigma-s", "1", "--eta",
                                             "1.4", "--photons", "1", "--out", "o"],
                                      "atlas": ["atlas", "m", "--texels-per-mm", "1", "--out",
                                                "o"],
                                      "export": ["export", "c", "--out", "o.onnx"],
                                      "relight": ["relight", "m", "--mesh", "x", "--out", "o"],
                                      "profile": ["profile"]}[cmd] + ["--overwrite"]).overwrite


# -- usage errors -----------------------------------------------------------------------------


@pytest.mark.parametrize("size,msg", [
    ("abc", "must be WxH pixels (e.g. 256x256); got 'abc'"),
    ("0x0", "width and height must lie in [1, 4096] pixels; got '0x0'"),
    ("100000x100000", "width and height must lie in [1, 4096] pixels; got '100000x100000'"),
    ("4097x2", "must lie in [1, 4096]"),
])
def test_relight_size_is_a_usage_error(size, msg, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["relight", "m.onnx", "--mesh", "x.ply", "--out", str(tmp_path / "o"),
              "--size", size])
    assert exc.value.code == 2
    err = one_line(capsys)
    assert err.startswith("torchsss relight: error: argument --size: ") and msg in err


# -- a full disk ------------------------------------------------------------------------------


class TestDiskFull:
    def test_fit_before_any_checkpoint_leaves_nothing(self, fitted, tmp_path, capsys,
                                                      monkeypatch):
        import torch

        def full(obj, f, *a, **k):
            f.write(b"PK\x03\x04 partial")
            raise_wrapped(RuntimeError, "[enforce fail at inline_container.cc:672] . unexpected "
                          "pos 704 vs 598")

        monkeypatch.setattr(torch, "save", full)
        out = tmp_path / "model.pt"
        assert main(fit_args(fitted, out)) == 1
        err = one_line(capsys)
        assert err == (f"torchsss fit: error: no space left on device writing {str(out)!r}; "
                       "nothing was written")
        assert listing(tmp_path) == {}

    def test_fit_keeps_last_checkpoint_and_resumes(self, fitted, tmp_path, capsys, monkeypatch):
        import torch

        from torchsss import fit as F

        real, calls = torch.save, []

        def full_on_second(obj, f, *a, **k):
            calls.append(1)
            if len(calls) == 2:
                raise_wrapped(RuntimeError, "[enforce fail at inline_container.cc:672]")
            return real(obj, f, *a, **k)

        monkeypatch.setattr(torch, "save", full_on_second)
        out = tmp_path / "model.pt"
        assert main(fit_args(fitted, out)) == 1
        err = one_line(capsys)
        assert "no space left on device writing" in err and str(out) in err
        assert "(step 4) is kept: free space and run again with --resume" in err
        assert F.read_checkpoint(out)["step"] == 4
        assert sorted(listing(tmp_path)) == ["model.pt", "model.split.json"]
        monkeypatch.setattr(torch, "save", real)
        assert main(fit_args(fitted, out, "--resume")) == 0
        assert F.read_checkpoint(out)["digest"] == F.read_checkpoint(fitted / "model.pt")[
            "digest"]

    def test_fit_report_is_whole_or_absent(self, fitted, tmp_path, capsys, monkeypatch):
        import torchsss.fit.report as report

        def full(result, data, out_dir, dataset=None):
            (Path(out_dir) / "loss.png").write_bytes(b"\x89PNG half")
            raise ENOSPC

        monkeypatch.setattr(report, "write_report", full)
        out = tmp_path / "model.pt"
        assert main(fit_args(fitted, out)) == 1
        err = one_line(capsys)
        assert f"no space left on device writing {str(tmp_path / 'model_report')!r}" in err
        assert "is complete (run again with --resume to write the report)" in err
        assert sorted(listing(tmp_path)) == ["model.pt", "model.split.json"]

    def test_export_blames_the_disk_and_keeps_the_old_export(self, fitted, tmp_path, capsys,
                                                             monkeypatch):
        import torch

        for f in ("m.onnx", "m.json"):
            shutil.copy(fitted / f, tmp_path / f)
        before = listing(tmp_path)

        def full(model, args, f, **kw):
            Path(f).write_bytes(b"\x08\x09partial")
            raise_wrapped(torch.onnx.errors.OnnxExporterError, "Failed to save the ONNX model")

        monkeypatch.setattr(torch.onnx, "export", full)
        assert main(["export", str(fitted / "model.pt"), "--out", str(tmp_path / "m.onnx"),
                     "--copy-assets", "--overwrite", "--quiet"]) == 1
        err = one_line(capsys)
        assert err == (f"torchsss export: error: no space left on device writing "
                       f"{str(tmp_path / 'm.onnx')!r}")
        assert listing(tmp_path) == before  # no partial model, no copied assets

    def test_export_onnx_raises_the_disk_error(self, tmp_path, monkeypatch):
        """The library call, too, says the disk is full (not "data-dependent control flow")."""
        import torch

        from torchsss.deploy import export_onnx

        def full(model, args, f, **kw):
            raise_wrapped(torch.onnx.errors.OnnxExporterError, "Failed to save the ONNX model")

        monkeypatch.setattr(torch.onnx, "export", full)
        with pytest.raises(OSError) as exc:
            export_onnx(torch.nn.Identity(), tmp_path / "s.onnx", texture_size=(3, 4),
                        channels=1, freeze=False)
        assert exc.value.errno == errno.ENOSPC and "s.onnx" in str(exc.value)
        assert list(tmp_path.iterdir()) == []

    def test_relight_leaves_no_half_written_folder(self, fitted, tmp_path, capsys,
                                                   monkeypatch):
        import torchsss.io.exr as exr

        real, calls = exr.write_exr, []

        def full_on_second(path, *a, **k):
            calls.append(path)
            if len(calls) == 2:
                raise ENOSPC
            return real(path, *a, **k)

        monkeypatch.setattr(exr, "write_exr", full_on_second)
        out = tmp_path / "rl"
        assert main(relight_args(fitted, out, "--quiet")) == 1
        assert one_line(capsys) == (f"torchsss relight: error: no space left on device writing "
                                    f"{str(out)!r}")
        assert list(tmp_path.iterdir()) == []

    def test_a_real_full_tmpfs(self, fitted, tmp_path):
        """The same on a real 8 KiB tmpfs (a private mount namespace, no root needed)."""
        if not shutil.which("unshare"):
            pytest.skip("no unshare")
        small = tmp_path / "small"
        small.mkdir()
        cmd = (f"mount -t tmpfs -o size=8k none {small} && {sys.executable} -m torchsss "
               + " ".join(relight_args(fitted, small / "rl", "--quiet"))
               + f"; echo rc=$?; ls -A {small}")
        p = subprocess.run(["unshare", "-rm", "sh", "-c", cmd], capture_output=True, text=True,
                           timeout=300)
        if "mount" in p.stderr and "rc=" not in p.stdout:
            pytest.skip(f"no private tmpfs here: {p.stderr.strip()}")
        assert p.stderr.strip() == (f"torchsss relight: error: no space left on device "
                                    f"writing {str(small / 'rl')!r}")
        assert p.stdout.split() == ["rc=1"]  # and the tmpfs is empty


# -- unreadable inputs ------------------------------------------------------------------------


class TestUnreadableInputs:
    OBJ = (b"# tetrahedron by Jos\xe9\nv 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\n"
           b"f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")

    def test_obj_with_a_latin1_byte_loads(self, tmp_path):
        from torchsss.geometry.mesh import load_mesh

        p = tmp_path / "t.obj"
        p.write_bytes(self.OBJ)
        mesh, _ = load_mesh(p)
        q = tmp_path / "u.obj"
        q.write_bytes(self.OBJ.replace(b"\xe9", b"e"))
        ref, _ = load_mesh(q)
        np.testing.assert_array_equal(mesh.vertices, ref.vertices)
        np.testing.assert_array_equal(mesh.faces, ref.faces)

    @pytest.mark.parametrize("ext", ["obj", "stl", "off"])
    def test_garbage_is_one_line_without_charset_normalizer(self, ext, tmp_path, capsys):
        p = tmp_path / f"g.{ext}"
        p.write_bytes(np.random.default_rng(1).bytes(3000))
        assert main(["atlas", str(p), "--texels-per-mm", "1", "--out",
                     str(tmp_path / "a.npz")]) == 2
        err = one_line(capsys)
        assert err.startswith("torchsss atlas: error: load_mesh(): ") and str(p) in err
        assert "charset_normalizer" not in err and "ModuleNotFound" not in err
        assert not (tmp_path / "a.npz").exists()

    def test_truncated_onnx_with_matching_hash(self, fitted, tmp_path, capsys):
        data = (fitted / "m.onnx").read_bytes()[:5000]
        (tmp_path / "t.onnx").write_bytes(data)
        meta = json.loads((fitted / "m.json").read_text())
        meta.update(onnx_file="t.onnx", onnx_sha256=hashlib.sha256(data).hexdigest(),
                    onnx_bytes=len(data))
        (tmp_path / "t.json").write_text(json.dumps(meta))
        assert main(["relight", str(tmp_path / "t.onnx"), "--mesh",
                     str(fitted / "data" / "mesh.ply"), "--out", str(tmp_path / "o")]) == 2
        err = one_line(capsys)
        assert err.startswith("torchsss relight: error: ort_session(): path must be a complete "
                              f"ONNX model that onnxruntime can load; {str(tmp_path / 't.onnx')!r}"
                              " is not (")
        assert not (tmp_path / "o").exists()


# -- materials --------------------------------------------------------------------------------


def test_materials_into_a_closed_pipe_is_quiet():
    p = subprocess.Popen([sys.executable, "-m", "torchsss", "materials"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before the table is written (`| head -0`)
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 0 and err == ""


def test_materials_table_has_the_reduced_albedo(capsys):
    assert main(["materials", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert main(["materials"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "alpha_prime R G B" in lines[0]
    assert "sigma_s' / (sigma_a + sigma_s')" in lines[-1]
    for r in rows:
        line = next(x for x in lines if x.startswith(f"{r['name']} "))
        # alpha' = sigma_s' / (sigma_a + sigma_s') per channel, between sigma_a and R_d total
        want = " ".join(f"{s / (a + s):7.5f}" for a, s in zip(r["sigma_a_mm"],
                                                               r["sigma_s_prime_mm"], strict=True))
        rd = " ".join(f"{v:6.4f}" for v in r["total_diffuse_reflectance"])
        assert want in line and line.index(want) < line.index(rd)


# -- progress ---------------------------------------------------------------------------------


def last_frame(err: str) -> str:
    """What a terminal shows last of a tqdm bar: the text after the final carriage return."""
    return err.rstrip("\n").split("\r")[-1]


def test_mc_progress_ends_at_100(tmp_path, capsys):
    assert main(["mc", "--sigma-a", "0.5", "--sigma-s", "2", "--eta", "1.4", "--photons", "512",
                 "--batches", "2", "--out", str(tmp_path / "p.npz")]) == 0
    frame = last_frame(capsys.readouterr().err)
    assert frame.startswith("mc: 100%") and "512/512" in frame


def test_relight_progress_ends_at_its_total(fitted, tmp_path, capsys):
    for frames, total in ((0, 4), (2, 5)):
        assert main(relight_args(fitted, tmp_path / f"r{frames}", "--frames", str(frames))) == 0
        frame = last_frame(capsys.readouterr().err)
        assert frame.startswith("relight: 100%") and f"{total}/{total}" in frame


def test_export_prints_no_torchvision_notices(tmp_path):
    """The dynamo exporter's registry logs one warning per torchvision op when torchvision is
    absent; the export drops exactly those records (other warnings still show)."""
    import torch

    from torchsss.deploy import export_onnx

    class Scale(torch.nn.Module):
        texture_size, channels = (4, 5), 1

        def forward(self, E):
            return 2.0 * E

    seen = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    log = logging.getLogger("torch.onnx._internal.exporter._registration")
    h = Keep(level=logging.DEBUG)
    log.addHandler(h)
    try:
        export_onnx(Scale(), tmp_path / "s.onnx", freeze=False)
        log.warning("another warning")
    finally:
        log.removeHandler(h)
    assert not [m for m in seen if "torchvision" in m]
    assert seen[-1] == "another warning"

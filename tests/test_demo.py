"""torchsss demo end to end at a tiny size, the export CLI on its checkpoint, and the shipped
example model in exports/ (its sidecar and the README snippet)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchsss.cli import main as cli_main
from torchsss.demo import DemoSettings, run_demo
from torchsss.deploy import ort_session, read_sidecar, relative_error

ROOT = Path(__file__).resolve().parents[1]
TINY = DemoSettings(n_faces=300, impulses=4, voxel_mm=1.5, texels_per_mm=0.6, steps=4,
                    baseline_steps=3, kernel_size=3, batch_size=4, eval_every=2, image_px=40,
                    gif_frames=2)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    metrics = run_demo(out, settings=TINY, progress=False)
    return out, metrics


@pytest.mark.slow
@pytest.mark.onnx
class TestDemo:
    def test_outputs_and_metrics(self, demo):
        out, metrics = demo
        for f in ("metrics.json", "report.png", "report.html", "model.onnx", "model.json",
                  "split.json", "model.pt", "dataset/manifest.json", "dataset/atlas.npz",
                  "relight/point_orbit.gif", "relight/laser_image.exr",
                  "relight/pattern_truth_image.png"):
            assert (out / f).is_file(), f
        assert (out / "dataset" / "truth").is_dir()
        m = json.loads((out / "metrics.json").read_text())
        assert m == json.loads(json.dumps(metrics))
        for k in ("heldout_rel_l2", "baseline_homogeneous_rel_l2", "relight_rel_l2",
                  "onnx_max_rel_err"):
            assert isinstance(m[k], float) and np.isfinite(m[k]) and m[k] >= 0, k
        assert m["onnx_max_rel_err"] <= 1e-5
        assert set(m["stage_seconds"]) == {"simulate", "fit", "baseline", "export", "relight",
                                           "report", "total"}
        assert set(m["relight"]) == {"point", "laser", "pattern"}
        split = json.loads((out / "split.json").read_text())
        manifest = json.loads((out / "dataset" / "manifest.json").read_text())
        ids = {i["id"] for i in manifest["impulses"]}
        assert set(split["train"]) | set(split["heldout"]) == ids
        assert not set(split["train"]) & set(split["heldout"]) and split["heldout"]

    def test_sidecar_matches_dataset(self, demo):
        out, _ = demo
        meta, onnx_path = read_sidecar(out / "model.onnx")
        manifest = json.loads((out / "dataset" / "manifest.json").read_text())
        assert meta["texture_size"] == manifest["texture_size"]
        assert meta["wavelengths_nm"] == manifest["wavelengths_nm"]
        assert meta["mesh_file"] == manifest["mesh"]
        from torchsss.io.files import sha256_file

        assert meta["mesh_sha256"] == sha256_file(out / "dataset" / manifest["mesh"])
        assert meta["eta"] is not None and meta["eta"] > 1

    def test_heldout_figure_from_files_with_onnxruntime_alone(self, demo):
        """Anyone can check the relight figure from the files: re-run the ONNX model on the
        saved flux texture and compare with the saved truth exitance."""
        from torchsss.io.exr import read_exr

        out, metrics = demo
        sess = ort_session(out / "model.onnx")
        flux = read_exr(out / "relight" / "point_flux.exr").data.numpy()
        ex = sess.run(None, {"E": flux[None]})[0][0]
        truth = read_exr(out / "relight" / "point_truth_exitance.exr").data.numpy()
        from torchsss.geometry.atlas import Atlas

        mask = Atlas.load(out / "dataset" / "atlas.npz").mask
        d = (ex - truth)[:, mask]
        rel = float(np.linalg.norm(d) / np.linalg.norm(truth[:, mask]))
        assert rel == pytest.approx(metrics["relight_rel_l2"], rel=1e-4)

    def test_cli_export_of_the_checkpoint(self, demo, tmp_path, capsys):
        out, _ = demo
        rc = cli_main(["export", str(out / "model.pt"), "--out", str(tmp_path / "m.onnx"),
                       "--copy-assets", "--quiet", "--json"])
        assert rc == 0
        meta = json.loads(capsys.readouterr().out)
        assert meta["parity"]["max_rel_err"] <= 1e-5
        assert (tmp_path / "m.mesh.ply").is_file() and (tmp_path / "m.atlas.npz").is_file()
        assert meta["atlas_file"] == "m.atlas.npz"
        # the same graph as the demo's export
        a, b = ort_session(out / "model.onnx"), ort_session(tmp_path / "m.onnx")
        x = np.random.default_rng(0).random((2, *a.get_inputs()[0].shape[1:])).astype(
            np.float32)
        ya, yb = a.run(None, {"E": x})[0], b.run(None, {"E": x})[0]
        assert relative_error(yb, ya)[0] == 0.0
        rc = cli_main(["export", str(out / "model.pt"), "--out", str(tmp_path / "m.pt")])
        assert rc == 2 and "--out must end in .onnx" in capsys.readouterr().err

    def test_demo_refuses_a_used_folder(self, demo):
        with pytest.raises(ValueError, match=r"run_demo\(\): out_dir must be empty or absent"):
            run_demo(demo[0], settings=TINY, progress=False)


EXPORTS = ROOT / "exports"
_shipped = sorted(EXPORTS.glob("*.onnx"))


@pytest.mark.onnx
@pytest.mark.skipif(not _shipped, reason="no example model shipped in exports/ yet")
class TestShippedExample:
    def test_sidecar_and_size(self):
        for onnx_path in _shipped:
            meta, p = read_sidecar(onnx_path)
            assert p.stat().st_size < 20e6
            assert meta["parity"]["max_rel_err"] <= 1e-5
            if meta.get("mesh_file"):
                assert (EXPORTS / meta["mesh_file"]).is_file()
            if meta.get("atlas_file"):
                assert (EXPORTS / meta["atlas_file"]).is_file()

    def test_readme_snippet_runs(self, tmp_path):
        """The python block in exports/README.md runs as written from inside exports/."""
        text = (EXPORTS / "README.md").read_text()
        blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
        assert blocks, "exports/README.md must hold a python example"
        r = subprocess.run([sys.executable, "-c", blocks[0]], cwd=EXPORTS, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.onnx
def test_quick_demo_error_bounds(tmp_path):
    """The quick demo (the README's first command at --quick, ~25 s) predicts unseen laser hits
    and relights within bounds, and no worse than the converged homogeneous baseline.
    Measured 2026-12-16: held-out 0.311, baseline 0.322, relight 0.133 (bounds ~25 % above)."""
    from torchsss.demo import QUICK

    m = run_demo(tmp_path / "quick", settings=QUICK, progress=False)
    assert m["heldout_rel_l2"] < 0.39
    assert m["baseline_homogeneous_rel_l2"] < 0.41
    assert m["relight_rel_l2"] < 0.17
    assert m["heldout_rel_l2"] < 1.05 * m["baseline_homogeneous_rel_l2"]
    assert m["onnx_max_rel_err"] <= 1e-5


def test_report_error_panels_have_their_colour_scale(tmp_path, monkeypatch):
    """Each error panel of report.png carries a colour bar of the error PNG's own scale (magma,
    clamped to [0, 1], |relit - truth| / max truth), and no text of the figure collides."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image
    from test_fit_report import collisions

    from torchsss.demo import _report

    lights = ["point", "laser"]
    (tmp_path / "relight").mkdir()
    for name in lights:
        for f in ("truth_image", "image", "error"):
            Image.new("RGB", (40, 40), (90, 30, 60)).save(tmp_path / "relight" / f"{name}_{f}.png")
    metrics = {"relight": {n: {"texture_rel_l2": 0.3, "image_rel_l2": 0.2} for n in lights},
               "heldout_rel_l2": 0.31, "baseline_homogeneous_rel_l2": 0.32,
               "relight_rel_l2": 0.13, "onnx_max_rel_err": 1e-7, "texture_size": [38, 55],
               "n_train": 10, "n_heldout": 2}
    hist = {"step": [1, 2, 3], "loss": [0.5, 0.3, 0.2], "eval_step": [2],
            "holdout_truth_rel_l2": [0.4]}
    figs = []
    close = plt.close
    monkeypatch.setattr(plt, "close", figs.append)  # kept open to be measured
    _report(tmp_path, metrics, hist, {"step": [1, 2], "loss": [0.4, 0.3]}, lights)
    (fig,) = figs
    assert (tmp_path / "report.png").is_file()
    every_axes = [*fig.axes, *(c for a in fig.axes for c in a.child_axes)]
    bars = [a._colorbar for a in every_axes if hasattr(a, "_colorbar")]
    assert len(bars) == len(lights)
    for cb in bars:
        assert cb.cmap.name == "magma"
        assert (cb.norm.vmin, cb.norm.vmax) == (0.0, 1.0)
        assert cb.ax.get_ylabel() == "|relit - truth| / max truth"
    # each bar sits beside an error panel
    error_axes = [a for a in fig.axes if a.get_title().endswith("|relit - truth| / max truth")]
    assert len(error_axes) == len(lights)
    r = fig.canvas.get_renderer()
    for cb, a in zip(bars, error_axes, strict=True):
        bb, ba = cb.ax.get_window_extent(r), a.get_window_extent(r)
        assert ba.x1 <= bb.x0 < ba.x1 + 0.2 * ba.width
        assert bb.y0 < (ba.y0 + ba.y1) / 2 < bb.y1
    assert collisions(fig) == []
    close(fig)

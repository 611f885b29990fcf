"""Impulse dataset v1: simulate -> write -> read round trip, resume, ground truth, and every
validation error of the reader."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from torchsss.data import dataset as dsmod
from torchsss.data.dataset import DatasetError, ImpulseDataset, read_manifest, validate
from torchsss.io.exr import read_exr, write_exr
from torchsss.simulate import ground_truth, simulate_dataset

ARGS = dict(object="sphere", size_mm=10.0, n_faces=1280, voxel_mm=0.5, texels_per_mm=2.0,
            impulses=4, material="marble-veined", seed=3, progress=False)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "small"
    summary = simulate_dataset(root, **ARGS)
    return root, summary


def _copy(small, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(small[0], dst)
    return dst


def _edit(root, fn):
    man = json.loads((root / "manifest.json").read_text())
    fn(man)
    (root / "manifest.json").write_text(json.dumps(man))


class TestRoundTrip:
    def test_layout_and_manifest(self, small):
        root, summary = small
        man = read_manifest(root)
        assert man["format"] == "torchsss-impulse-dataset" and man["version"] == 1
        assert man["wavelengths_nm"] == [635.0, 532.0, 476.0]
        assert len(man["impulses"]) == 12 == summary["impulses"]
        assert [e["channel"] for e in man["impulses"]] == [0] * 4 + [1] * 4 + [2] * 4
        for name in ("mesh.ply", "atlas.npz", "preview.png", "truth/material.exr",
                     "truth/voxels.npz", "truth/visibility.exr"):
            assert (root / name).is_file(), name
        mat = read_exr(root / "truth/material.exr")
        assert mat.channels[:3] == ["sigma_a.635nm", "sigma_a.532nm", "sigma_a.476nm"]
        assert validate(root)["files_read"] == 12

    def test_items(self, small):
        ds = ImpulseDataset(small[0])
        assert len(ds) == 12
        H, W = ds.texture_size
        assert (H, W) == (ds.atlas.H, ds.atlas.W)
        it = ds[5]
        assert it["id"] == "000005" and it["channel"] == 1
        assert it["response"].shape == (H, W) and it["response"].dtype == torch.float32
        assert it["mask"].dtype == torch.bool and it["sigma"].dtype == torch.float32
        assert it["hit_texel"].dtype == torch.long and it["hit_texel"].shape == (2,)
        assert it["flux"] == pytest.approx(1e-3)
        r, c = it["hit_texel"].tolist()
        assert ds.atlas.mask[r, c]
        np.testing.assert_allclose(it["hit_position_mm"].numpy(), ds.atlas.position[r, c],
                                   atol=1e-5)
        # the noisy response scatters about the truth with the sigma it carries
        m = it["mask"] & (it["response"] > 0)
        z = (it["response"][m] - it["truth"][m]) / it["sigma"][m]
        assert z.abs().median() == pytest.approx(0.674, abs=0.15)
        # unseen texels are masked, and the response peaks near the hit
        assert not it["mask"][~torch.from_numpy(ds.atlas.mask)].any()
        peak = np.unravel_index(int(it["truth"].argmax()), (H, W))
        assert np.linalg.norm(ds.atlas.position[peak] - ds.atlas.position[r, c]) < 1.5

    def test_channel_filter_and_lazy(self, small, monkeypatch):
        calls = []
        real = dsmod.read_impulse
        monkeypatch.setattr(dsmod, "read_impulse", lambda *a, **k: calls.append(1) or real(*a, **k))
        ds = ImpulseDataset(small[0], channels=[2], truth=False)
        assert len(ds) == 4 and calls == []
        item = ds[0]
        assert "truth" not in item and item["channel"] == 2 and len(calls) == 1
        with pytest.raises(IndexError):
            ds[4]

    def test_ground_truth_matches_impulses(self, small):
        root = small[0]
        ds = ImpulseDataset(root)
        sim = ground_truth(root)
        H, W = ds.texture_size
        E = torch.zeros(2, 3, H, W, dtype=torch.float32)
        a, b = ds[1], ds[9]  # channel 0 and channel 2
        E[0, 0, a["hit_texel"][0], a["hit_texel"][1]] = a["flux"]
        E[1, 2, b["hit_texel"][0], b["hit_texel"][1]] = b["flux"]
        out = sim.response(E)
        assert out.shape == E.shape and out.dtype == torch.float32
        torch.testing.assert_close(out[0, 0], a["truth"], rtol=1e-5, atol=1e-12)
        torch.testing.assert_close(out[1, 2], b["truth"], rtol=1e-5, atol=1e-12)
        assert out[0, 1:].abs().max() == 0 and out[1, :2].abs().max() == 0
        # a distributed source is the sum of its impulses
        E2 = E[0:1] + E[1:2]
        torch.testing.assert_close(sim.response(E2)[0], out[0] + out[1], rtol=1e-6, atol=1e-14)
        # energy, under a smooth illumination (all texels lit alike, so the texel quadrature
        # resolves the exitance): what leaves through the texels is what leaves the voxel
        # surface, on a curved (staircased) surface
        Eu = np.where(ds.atlas.mask, 1e-3, 0.0)[None]
        Eu = np.concatenate([Eu, 0 * Eu, 0 * Eu])
        uni = sim.response(Eu)[0]
        q = sim.sources(0) @ Eu[0].reshape(-1)[sim.valid]
        eb = sim.solver(0).energy_balance(q, sim.solver(0).solve(q))
        texel_power = float((uni * ds.atlas.area_mm2).sum())
        assert texel_power == pytest.approx(float(eb["exitant"][0]), rel=0.05)
        assert eb["relative_error"][0] < 1e-6


    def test_response_numpy_and_errors(self, small):
        sim = ground_truth(small[0])
        H, W = sim.H, sim.W
        E = np.zeros((3, H, W), np.float32)
        r, c = np.argwhere(sim.atlas.mask)[10]
        E[1, r, c] = 2e-3
        out = sim.response(E)
        assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == E.shape
        assert out[1].max() > 0 and out[0].max() == 0
        with pytest.raises(ValueError, match=r"response\(\): E must have shape \(B, 3, "):
            sim.response(np.zeros((2, H, W)))
        with pytest.raises(ValueError, match="hit_texel must lie on valid atlas texels"):
            sim.impulse_responses(0, [[0, 0]], 1e-3)
        with pytest.raises(ValueError, match=r"channel must be an int in \[0, 2\]"):
            sim.impulse_responses(3, [[r, c]], 1e-3)


class TestResume:
    def test_resume_after_kill(self, small, tmp_path):
        root = _copy(small, tmp_path)
        ref = {i: read_exr(root / f"impulses/{i:06d}.exr").data for i in (2, 7, 11)}
        (root / "manifest.json").unlink()
        for i in (2, 7, 11):
            (root / f"impulses/{i:06d}.exr").unlink()
        (root / "truth/impulses/000007.exr").unlink()
        stale = root / "impulses/.000002.exr.abc123.tmp.exr"
        stale.write_bytes(b"half a file")
        with pytest.raises(DatasetError, match="manifest.json; it is missing .*resume"):
            read_manifest(root)
        s = simulate_dataset(root, **ARGS, workers=2)  # channels 0, 1, 2 in two processes
        assert s["written"] == 3
        assert not stale.exists()
        for i, data in ref.items():
            assert torch.equal(read_exr(root / f"impulses/{i:06d}.exr").data, data)
        validate(root)
        # a finished dataset resumes to a no-op
        assert simulate_dataset(root, **ARGS)["written"] == 0

    def test_different_config_refused(self, small, tmp_path):
        root = _copy(small, tmp_path)
        with pytest.raises(ValueError, match=r"differs in \['impulses_per_wavelength'\]"):
            simulate_dataset(root, **{**ARGS, "impulses": 5})

    def test_foreign_folder_refused(self, tmp_path):
        (tmp_path / "x.txt").write_text("mine")
        with pytest.raises(ValueError, match="holds other files"):
            simulate_dataset(tmp_path, **ARGS)


def _raises(root, pattern):
    with pytest.raises(DatasetError, match=pattern):
        read_manifest(root)


class TestValidation:
    def test_not_a_folder(self, tmp_path):
        _raises(tmp_path / "nope", "root must be an existing dataset folder")

    def test_bad_json(self, small, tmp_path):
        root = _copy(small, tmp_path)
        (root / "manifest.json").write_text("{not json")
        _raises(root, "manifest.json must be valid JSON")

    @pytest.mark.parametrize("edit, pattern", [
        (lambda m: m.pop("atlas"), r"must have keys \['atlas'\]"),
        (lambda m: m.update(format="other"), "format must be 'torchsss-impulse-dataset'"),
        (lambda m: m.update(version=2), "version must be 1"),
        (lambda m: m.update(units={"length": "cm"}), "units must be"),
        (lambda m: m.update(texture_size=[10, 10]), "texture_size .* must match the atlas"),
        (lambda m: m.update(texture_size=[0, 3]), "texture_size must be"),
        (lambda m: m.update(wavelengths_nm=[]), "wavelengths_nm must be a non-empty list"),
        (lambda m: m.update(impulses=[]), "impulses must be a non-empty list"),
        (lambda m: m.update(mesh="missing.ply"), "mesh file 'missing.ply' must exist"),
        (lambda m: m["impulses"][1].update(id="000000"), r"impulses\[1\].id must be unique"),
        (lambda m: m["impulses"][0].update(channel=3), r"impulses\[0\].channel must be an int"),
        (lambda m: m["impulses"][0].update(flux=-1.0), r"impulses\[0\].flux must be a finite"),
        (lambda m: m["impulses"][0].update(hit_texel=[0, 0]), "off the mask"),
        (lambda m: m["impulses"][0].update(hit_texel=[0, 10**6]), "inside the .* texture"),
        (lambda m: m["impulses"][0].update(hit_normal=[0, 0, 2]), "must be a unit 3-vector"),
        (lambda m: m["impulses"][0].update(hit_position_mm=[0, 0]), "must be 3 finite numbers"),
        (lambda m: m["impulses"][0].pop("flux"), r"impulses\[0\] must have keys \['flux'\]"),
        (lambda m: m["impulses"][0].update(file="../outside.exr"), "inside the dataset folder"),
        (lambda m: m["impulses"][0].update(file="/etc/passwd"), "inside the dataset folder"),
        (lambda m: m["impulses"][0].update(file="impulses/none.exr"), "must exist; it is missing"),
        (lambda m: m["impulses"].pop(), r"impulses/ must hold only .* extra \['impulses/000011"),
        (lambda m: m["impulses"][0].update(censored="yes"),
         r"impulses\[0\].censored must be true or false; got 'yes'"),
    ])
    def test_manifest_errors(self, small, tmp_path, edit, pattern):
        root = _copy(small, tmp_path)
        _edit(root, edit)
        _raises(root, pattern)

    def test_censored_texels_survive_only_when_flagged(self, small, tmp_path):
        """An unobserved texel's value is a lower bound only in a ``"censored"`` impulse (the
        simulator flags its impulses); elsewhere the reader zeroes it."""
        root = _copy(small, tmp_path)
        man = read_manifest(root)
        assert all(e["censored"] is True for e in man["impulses"])
        H, W = man["texture_size"]
        img = np.zeros((3, H, W), np.float32)
        img[0, 3, 4], img[0, 5, 6], img[1, 5, 6], img[2, 5, 6] = 7.0, 2.0, 1.0, 0.1
        write_exr(root / "impulses/000000.exr", img, ["response", "mask", "sigma"])
        ds = ImpulseDataset(root)
        assert float(ds[0]["response"][3, 4]) == 7.0 and not bool(ds[0]["mask"][3, 4])
        _edit(root, lambda m: m["impulses"][0].update(censored=False))
        item = ImpulseDataset(root)[0]
        assert float(item["response"][3, 4]) == 0.0
        assert float(item["response"][5, 6]) == 2.0  # observed texels untouched

    def test_extra_file(self, small, tmp_path):
        root = _copy(small, tmp_path)
        (root / "impulses" / "stray.exr").write_bytes(b"x")
        _raises(root, r"extra \['impulses/stray.exr'\]")

    def test_symlink_outside(self, small, tmp_path):
        root = _copy(small, tmp_path)
        outside = tmp_path / "elsewhere.exr"
        shutil.copy(root / "impulses/000000.exr", outside)
        (root / "impulses/000000.exr").unlink()
        (root / "impulses/000000.exr").symlink_to(outside)
        _raises(root, "resolves outside")

    def test_nan_in_exr(self, small, tmp_path):
        root = _copy(small, tmp_path)
        man = read_manifest(root)
        H, W = man["texture_size"]
        img = np.zeros((3, H, W), np.float32)
        img[0, 3, 4] = np.nan
        write_exr(root / "impulses/000000.exr", img, ["response", "mask", "sigma"],
                  allow_nonfinite=True)
        with pytest.raises(DatasetError, match="'impulses/000000.exr'"):
            validate(root)

    def test_wrong_size_exr(self, small, tmp_path):
        root = _copy(small, tmp_path)
        write_exr(root / "impulses/000003.exr", np.zeros((3, 4, 5), np.float32),
                  ["response", "mask", "sigma"])
        with pytest.raises(DatasetError, match=r"'impulses/000003.exr' must be \d+x\d+"):
            ImpulseDataset(root)[3]

    def test_missing_channel(self, small, tmp_path):
        root = _copy(small, tmp_path)
        H, W = read_manifest(root)["texture_size"]
        write_exr(root / "impulses/000001.exr", np.zeros((2, H, W), np.float32),
                  ["response", "mask"])
        with pytest.raises(DatasetError, match=r"must be an EXR with channels \['response', "
                                               r"'mask', 'sigma'\]"):
            ImpulseDataset(root)[1]


def test_parallel_wavelengths_after_the_parent_used_its_thread_pool(tmp_path):
    """``workers=2`` after the parent ran torch's parallel kernels and wrote an EXR with
    OpenEXR's thread pool (as rig.frames does): worker processes must not deadlock in inherited
    pools (forked ones did, in OpenEXR's writePixels). In a subprocess with a timeout, so a
    regression fails instead of hanging the suite."""
    import subprocess
    import sys

    code = (
        "import torch, numpy as np\n"
        "torch.set_num_threads(2)\n"
        "a = torch.randn(1500, 1500); float((a @ a).sum())\n"
        "import numpy as np, OpenEXR\n"
        "OpenEXR.set_global_thread_count(2)\n"
        f"OpenEXR.File({{'type': OpenEXR.scanlineimage}}, {{'Y': np.ones((64, 64), np.float32)}})"
        f".write({str(tmp_path / 'y.exr')!r})\n"
        "from torchsss.simulate.diffusion import VoxelGrid, DiffusionSolver\n"
        "g = VoxelGrid.box((6, 6, 3), 0.5)\n"
        "DiffusionSolver(g, 0.01, 1.0).solve(np.ones((g.num_voxels, 2)))\n"
        "from torchsss.simulate import simulate_dataset\n"
        f"s = simulate_dataset({str(tmp_path / 'd')!r}, object='sphere', size_mm=8.0, "
        "impulses=3, workers=2, progress=False, preview=False)\n"
        "print(s['written'])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "9"

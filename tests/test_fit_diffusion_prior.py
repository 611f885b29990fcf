"""``torchsss fit`` with ``model.prior = "diffusion"`` (issue 17): a volume fitted under the
heterogeneous diffusion equation, the hierarchical model built from its solves, the fitted volume
kept as data and reused by a restarted fit, the export's sidecar naming the prior. The data are
the simulator's (its analytic near field and voxel solve); the baseline is the local prior's
converged homogeneous start on the same split."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchsss.simulate import simulate_dataset

ARGS = dict(object="plate", size_mm=12.0, n_faces=2000, voxel_mm=0.5, texels_per_mm=2.0,
            impulses=10, material="marble-veined", seed=2, progress=False, preview=False)

CONFIG = """seed = 1
threads = 1
eval_every = 0
[model]
prior = "{prior}"
[volume]
homogeneous_steps = 30
batch_size = 8
[optim]
steps = {steps}
batch_size = 8
init_steps = 60
"""


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "plate"
    simulate_dataset(root, **ARGS)
    return root


@pytest.fixture(scope="module")
def diffusion_fit(tmp_path_factory, plate):
    """One diffusion-prior fit (4 steps), shared by the tests below."""
    torch.set_num_threads(1)
    return _fit(tmp_path_factory.mktemp("fit"), plate, "diffusion")


def _fit(tmp_path, plate, prior, steps=4, name="m"):
    from torchsss.cli import main

    toml = tmp_path / f"{prior}.toml"
    toml.write_text(CONFIG.format(prior=prior, steps=steps))
    out = tmp_path / name / "model.pt"
    assert main(["fit", "--data", str(plate), "--out", str(out), "--config", str(toml),
                 "--quiet", "--no-report"]) == 0
    return out


def _holdout(out):
    from torchsss.fit import read_checkpoint

    ck = read_checkpoint(out)
    return ck, ck["history"]["holdout_truth_rel_l2"]


def test_diffusion_prior_fits_keeps_its_volume_and_is_scored_against_the_local_prior(
        tmp_path, plate, diffusion_fit):
    from torchsss.data.dataset import ImpulseDataset
    from torchsss.fit import evaluate, load_impulses, model_from_checkpoint, read_checkpoint
    from torchsss.fit.volume import load_volume

    out = diffusion_fit
    ck = read_checkpoint(out)
    vol = ck["history"]["volume"]
    assert vol["voxels"] > 1000 and vol["voxel_mm"] == pytest.approx(0.5, rel=0.05)
    assert not vol["reused"] and vol["file"] == "model.volume.npz"
    saved = load_volume(out.with_name("model.volume.npz"))
    assert saved["log_sigma_a"].shape == (3, vol["voxels"])
    model = model_from_checkpoint(ck)
    res = model.global_.pair_residual
    assert float(res.abs().max()) > 0.05  # T is the volume's
    ds = ImpulseDataset(plate)
    data = load_impulses(ds, model.valid_index)
    split = json.loads(out.with_name("model.split.json").read_text())
    hold = [data.ids.index(i) for i in split["holdout"]]
    diff = np.mean(evaluate(model, data, hold)["rel_l2_truth"])
    # the baseline: the local prior's homogeneous start, converged, on the same split
    base_out = _fit(tmp_path, plate, "local", steps=0, name="local")
    base = model_from_checkpoint(read_checkpoint(base_out))
    local = np.mean(evaluate(base, data, hold)["rel_l2_truth"])
    # the fitted volume itself predicts the validation hits many times better than the local
    # prior's best single material; the hierarchical model built from it does not keep that yet
    # (its local kernels are the half-space profile, and the whole-face metric is decided within
    # 1-2 mm of the hit, edges included): it must stay within 10 % of the local prior (a broken
    # build is 2-10x off)
    v_val = vol["validation_rel_l2"][-1]
    l_val = read_checkpoint(base_out)["history"]["validation_rel_l2"][0]
    print(f"validation rel. L2: volume {v_val:.3f}, local homogeneous {l_val:.3f}; held-out vs "
          f"truth: diffusion-prior model {diff:.3f}, local homogeneous {local:.3f}")
    assert v_val < 0.4 * l_val, (v_val, l_val)  # measured 0.012 vs 0.350
    assert diff < 1.1 * local, (diff, local)  # measured 0.285 vs 0.281


def test_a_restarted_fit_reuses_the_volume_and_repeats_the_result(tmp_path, plate,
                                                                    diffusion_fit, capsys):
    import shutil

    from torchsss.fit import read_checkpoint

    first = read_checkpoint(diffusion_fit)
    (tmp_path / "m").mkdir()
    shutil.copy(diffusion_fit.with_name("model.volume.npz"), tmp_path / "m" / "model.volume.npz")
    # killed after the volume was written, before the fit's checkpoint: started again
    out = _fit(tmp_path, plate, "diffusion")
    again = read_checkpoint(out)
    assert again["history"]["volume"]["reused"]
    for k, t in first["model"].items():
        assert torch.equal(t, again["model"][k]), k
    # a volume of another config is not silently reused
    from torchsss.cli import main

    toml = tmp_path / "other.toml"
    toml.write_text(CONFIG.format(prior="diffusion", steps=4).replace("homogeneous_steps = 30",
                                                                      "homogeneous_steps = 31"))
    out.unlink()
    capsys.readouterr()
    assert main(["fit", "--data", str(plate), "--out", str(out), "--config", str(toml),
                 "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a volume of another config" in err[0], err
    # --overwrite replaces the volume with the fit
    assert main(["fit", "--data", str(plate), "--out", str(out), "--config", str(toml),
                 "--quiet", "--no-report", "--overwrite"]) == 0
    assert not read_checkpoint(out)["history"]["volume"]["reused"]
    assert not list(out.parent.glob(".model.volume.npz.old-*"))


def test_bad_prior_settings_are_one_line_errors(tmp_path, plate, capsys):
    from torchsss.cli import main

    for body, msg in (('[model]\nprior = "volume"\n', "model.prior must be one of"),
                      ("[model]\nvoxel_mm = -1.0\n", "model.voxel_mm must be >= 0"),
                      ("[volume]\nrtol = 2.0\n", "volume.rtol must lie in (0, 1)")):
        toml = tmp_path / "bad.toml"
        toml.write_text(body)
        assert main(["fit", "--data", str(plate), "--out", str(tmp_path / "x.pt"), "--config",
                     str(toml)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err

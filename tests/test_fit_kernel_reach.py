"""The local kernels must reach past the steep part of the profile: on a homogeneous flat plate
(the simulator's analytic near field: exact near the hit) the prior with the TRUE coefficients
predicts the 1.5-3 mm ring well with the automatic kernel size (4.5 mm at 0.5 mm texels, k = 19)
and badly with k = 7, where the global term's vertex-level interpolation takes over at 1.5 mm."""

from __future__ import annotations

import pytest
import torch

from torchsss.data.dataset import ImpulseDataset
from torchsss.fit import build_model, load_config, load_impulses, predict
from torchsss.fit.config import auto_kernel_size
from torchsss.physics import materials
from torchsss.simulate import simulate_dataset


def test_auto_kernel_size():
    assert auto_kernel_size(1.0) == 11
    assert auto_kernel_size(0.5) == 19
    assert auto_kernel_size(0.25) == 19  # capped
    assert auto_kernel_size(2.0) == 7


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "plate"
    simulate_dataset(root, object="plate", size_mm=16.0, n_faces=2000, voxel_mm=0.5,
                     texels_per_mm=2.0, impulses=6, material="homogeneous:Marble", seed=2,
                     view_dirs=[[0.0, 0.0, 1.0]], wavelengths_nm=[635.0], progress=False,
                     preview=False)
    return ImpulseDataset(root)


def _ring_error(ds, kernel_size):
    mat = materials.get("marble")
    cfg = load_config(overrides={"model": {
        "residuals": False, "kernel_size": kernel_size, "sigma_a": [float(mat.sigma_a[0])],
        "sigma_s_prime": [float(mat.sigma_s_prime[0])], "eta": float(mat.eta)}})
    model, _ = build_model(ds.atlas, cfg, 1)
    data = load_impulses(ds, model.valid_index)
    pos = model.local.position.detach().double()
    # hits at least 3 mm inside the top face (an edge is not a half-space)
    keep = [i for i in range(len(data))
            if float(pos[data.texel[i], :2].abs().max()) < 8.0 - 3.0]
    assert keep, "the seeded plan must put a hit inside the face"
    pred = predict(model, data, keep).double()
    truth = data.truth[keep].double()
    d = torch.cdist(pos[data.texel[keep]], pos)
    ring = (d >= 1.5) & (d < 3.0)
    return float(torch.sqrt(((pred - truth) ** 2 * ring).sum() / (truth**2 * ring).sum()))


@pytest.mark.slow
def test_automatic_kernel_reaches_past_the_steep_profile(plate):
    e_auto, e_7 = _ring_error(plate, 0), _ring_error(plate, 7)
    print(f"1.5-3 mm ring rel L2 with the true coefficients: auto {e_auto:.3f}, k=7 {e_7:.3f}")
    assert e_auto < 0.07  # measured 0.019 with the exact handoff (0.054 split; k = 7: 0.214)
    assert e_auto < 0.3 * e_7

"""The prior's profile must be right for the data: on diffusion-simulated impulses of a
homogeneous medium (the simulator's finite-volume solve, not the model's code), the prior with
the TRUE coefficients predicts the responses far better with the exact Robin half-space profile
(the model's default) than with the classical dipole, which is ~2x high at the source."""

from __future__ import annotations

import pytest
import torch

from torchsss.data.dataset import ImpulseDataset
from torchsss.fit import build_model, evaluate, load_config, load_impulses
from torchsss.physics import materials
from torchsss.simulate import simulate_dataset

ARGS = dict(object="sphere", size_mm=16.0, n_faces=1280, voxel_mm=0.5, texels_per_mm=2.0,
            impulses=4, material="homogeneous:Marble", seed=5, progress=False, preview=False)


@pytest.fixture(scope="module")
def homogeneous_marble(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "marble"
    simulate_dataset(root, **ARGS)
    return ImpulseDataset(root)


def _oracle_error(ds, profile):
    mat = materials.get("marble")
    cfg = load_config(overrides={"model": {
        # short kernels with the split handoff, as measured below: the exact handoff's global
        # term overshoots within ~1 mm of the source at this vertex spacing (robin 0.331 with
        # it), which is about the handoff, not the profile this test compares
        "profile": profile, "residuals": False, "kernel_size": 5, "handoff": "split",
        "sigma_a": [float(v) for v in mat.sigma_a],
        "sigma_s_prime": [float(v) for v in mat.sigma_s_prime], "eta": float(mat.eta)}})
    model, _ = build_model(ds.atlas, cfg, len(ds.wavelengths_nm))
    data = load_impulses(ds, model.valid_index)
    ev = evaluate(model, data)
    whole = sum(ev["rel_l2_truth"]) / len(ev["rel_l2_truth"])
    far = sum(ev["rel_l2_truth_far"]) / len(ev["rel_l2_truth_far"])
    return whole, far


@pytest.mark.slow
def test_robin_prior_fits_diffusion_data_and_the_dipole_does_not(homogeneous_marble):
    torch.manual_seed(0)
    robin_whole, robin_far = _oracle_error(homogeneous_marble, "robin")
    dip_whole, dip_far = _oracle_error(homogeneous_marble, "dipole")
    print(f"oracle held-out rel L2: robin {robin_whole:.3f} (>= 2 mm {robin_far:.3f}), "
          f"dipole {dip_whole:.3f} (>= 2 mm {dip_far:.3f})")
    assert robin_whole < 0.7 * dip_whole
    assert robin_whole < BOUND_WHOLE and robin_far < BOUND_FAR


# Measured 2026-12-16 on this test's data: robin 0.278 (>= 2 mm 0.185), dipole 0.464 (0.189).
# The floor is the truth's, not the profile's: a 0.5 mm voxel solve does not resolve a source
# 0.45 mm deep (DESIGN.md: the peak texel 1.47x off, 8-24 % over the face), the voxelized
# 16 mm sphere is not a half-space, and the point source is splatted trilinearly. Bounds hold
# ~20 % margin over the measured values of this seeded dataset.
BOUND_WHOLE = 0.33
BOUND_FAR = 0.22

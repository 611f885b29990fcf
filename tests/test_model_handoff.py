"""The exact handoff between the terms (``HierarchicalTransfer(handoff="exact")``): the global
pattern holds every vertex pair and the local kernels give back the global term's share inside
their window, so an impulse's response is the local kernel alone on the window's entries and the
global term alone beyond (checked against the naive loops of ``model_fixtures``); the forward
and impulse paths agree; float64 gradcheck through the handoff; old ("split") models unchanged."""

from __future__ import annotations

import pytest
import torch
from model_fixtures import (
    DT,
    all_pairs_beyond,
    default_dtype,
    delta_textures,
    naive_global,
    naive_local,
    plane_geometry,
)

from torchsss.model import GlobalTransfer, HierarchicalTransfer, LocalTransfer, ModulationTexture
from torchsss.model.prior import PhysicalPrior


def exact_model(geo, split=0.8, C=2, seed=0, scale=0.2):
    with default_dtype(DT):
        torch.manual_seed(seed)
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.02, 0.05][:C]), torch.tensor([1.0, 2.0][:C]), 1.3,
                              N, split, radial_scale_mm=0.5, radial_max_mm=10.0, radial_knots=6,
                              profile="dipole")
        u, v = all_pairs_beyond(geo["vertices"], 0.0)
        glob = GlobalTransfer(prior, geo["valid_index"], geo["texture_size"],
                              geo["texel_vertices"], geo["texel_weights"], geo["area"],
                              geo["vertices"], u, v, min_pair_distance_mm=0.0)
        loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                            geo["area"], geo["neighbours"])
        mod = ModulationTexture(geo["valid_index"], geo["texture_size"], C)
        model = HierarchicalTransfer(glob, loc, mod, handoff="exact")
        with torch.no_grad():
            for p in model.residual_parameters():
                p.normal_(0.0, scale)
    return model


@pytest.fixture(scope="module")
def model():
    return exact_model(plane_geometry(H=6, W=8, k=5, two_charts=True))


def test_window_entries_are_the_local_kernel_and_the_rest_the_global_term(model):
    texel = torch.tensor([7, model.n_texels - 1])  # one by a seam, one at a corner
    channel = torch.tensor([0, 1])
    E = delta_textures(model, texel, channel)
    loc = naive_local(model, E)  # (n, C, N): the local kernel alone
    glob = naive_global(model, E)  # the global term alone, every vertex pair
    with torch.no_grad():
        got = model.impulse_response(texel, channel)
        fwd = model(E).flatten(2)[:, :, model.valid_index]
    table, near = model.local.table, model.local.near
    for i, (s, c) in enumerate(zip(texel.tolist(), channel.tolist(), strict=True)):
        window = torch.zeros(model.n_texels, dtype=torch.bool)
        window[(near & (table == s)).any(1)] = True  # exit texels whose window reads s
        ref = torch.where(window, torch.as_tensor(loc[i, c]), torch.as_tensor(glob[i, c]))
        assert window.sum() > 1 and (~window).sum() > 1
        torch.testing.assert_close(got[i], ref, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(fwd[i, c], ref, rtol=1e-9, atol=1e-12)


def test_local_weights_give_back_the_global_share(model):
    with torch.no_grad():
        raw, applied = model.local.weights(), model.local_weights()
    assert bool((applied <= raw + 1e-15).all())  # only the global term's share is removed
    assert float((raw - applied).abs().max()) > 0


def test_gradcheck_through_the_handoff():
    m = exact_model(plane_geometry(H=4, W=5, k=3), split=0.6, C=1, scale=0.1)
    texel, channel = torch.tensor([3, 9]), torch.tensor([0, 0])
    res = m.global_.pair_residual
    base = res.detach().clone().requires_grad_(True)

    def g(r):  # the response as a function of the pair residual (T, and so the handoff share)
        m.global_._parameters["pair_residual"] = r
        return m.impulse_response(texel, channel)

    try:
        assert torch.autograd.gradcheck(g, (base,), eps=1e-6, atol=1e-8)
    finally:
        m.global_._parameters["pair_residual"] = res


def test_split_handoff_models_keep_their_pattern():
    from model_fixtures import make_model

    m = make_model(plane_geometry(H=6, W=8, k=5, two_charts=True))
    assert m.handoff == "split"
    assert float(m.global_.pair_dist.min()) > m.split_radius_mm
    with torch.no_grad():
        torch.testing.assert_close(m.local_weights(), m.local.weights())
    with pytest.raises(ValueError, match="handoff must be one of"):
        HierarchicalTransfer(m.global_, m.local, m.modulation, handoff="smooth")

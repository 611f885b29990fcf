"""Tests for torchsss.model.hierarchical: the impulse fast path against the general path, zero
residuals == the physical model, one split radius and one registered prior, errors, ONNX."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from model_fixtures import (
    DT,
    delta_textures,
    make_model,
    naive_global,
    naive_local,
    plane_geometry,
)

from torchsss.model import HierarchicalTransfer, LocalTransfer, PhysicalPrior


class TestHierarchicalTransfer:
    def test_impulse_fast_path_equals_general_path(self):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
        model = make_model(geo, split=1.01)
        texel = torch.tensor([0, 7, 20, 21, 47, 47])
        channel = torch.tensor([0, 1, 1, 0, 0, 1])
        fast = model.impulse_response(texel, channel)
        slow = model(delta_textures(model, texel, channel))
        slow = slow.flatten(2)[torch.arange(6), channel][:, model.valid_index]
        assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-15)
        # ... and their gradients agree too.
        gf = torch.autograd.grad(fast.sum(), model.prior.log_sigma_a)[0]
        gs = torch.autograd.grad(slow.sum(), model.prior.log_sigma_a)[0]
        assert torch.allclose(gf, gs, rtol=1e-10, atol=1e-14)

    def test_zero_residuals_are_exactly_the_physical_model(self):
        geo = plane_geometry(H=6, W=7, k=5)
        model = make_model(geo, split=1.01)
        with torch.no_grad():
            for p in model.residual_parameters():
                p.zero_()
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        got = model(E).flatten(2)[:, :, model.valid_index].detach().numpy()
        assert np.allclose(got, naive_local(model, E) + naive_global(model, E), rtol=1e-10)
        # ... and the same as a model built without any learned correction.
        phys = make_model(geo, split=1.01, residuals=False)
        phys.load_state_dict(model.state_dict(), strict=False)
        with torch.no_grad():
            phys.prior.log_sigma_a.copy_(model.prior.log_sigma_a)
            phys.prior.log_sigma_s_prime.copy_(model.prior.log_sigma_s_prime)
        assert torch.equal(phys(E), model(E))

    @pytest.mark.parametrize("medium_mm", [0.6, 1.4])
    def test_medium_average_against_loops(self, medium_mm):
        """``medium_mm``: pairs at least that far apart take the maps averaged over the medium
        (a double loop over texels in the reference), in both terms and on both paths."""
        geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
        model = make_model(geo, split=1.01, medium_mm=medium_mm)
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        got = model(E).flatten(2)[:, :, model.valid_index].detach().numpy()
        assert np.allclose(got, naive_local(model, E) + naive_global(model, E), rtol=1e-10)
        texel, channel = torch.tensor([0, 20, 47]), torch.tensor([0, 1, 1])
        fast = model.impulse_response(texel, channel)
        slow = model(delta_textures(model, texel, channel))
        slow = slow.flatten(2)[torch.arange(3), channel][:, model.valid_index]
        assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-15)
        # ... and the average changes the response (veins differ from the ends' mean) ...
        plain = make_model(geo, split=1.01)
        assert not np.allclose(plain(E).detach().numpy(), model(E).detach().numpy(), rtol=1e-3)
        # ... except on homogeneous maps, where the medium is the ends' medium
        with torch.no_grad():
            for m in (model, plain):
                m.prior.log_sigma_a.fill_(-3.0)
                m.prior.log_sigma_s_prime.fill_(0.2)
        assert torch.allclose(plain(E), model(E), rtol=1e-12)

    def test_split_radius_in_one_place(self):
        geo = plane_geometry()
        m = make_model(geo, split=0.8)
        assert m.split_radius_mm == m.local.prior.split_radius_mm == m.global_.prior.split_radius_mm
        assert float(m.global_.pair_dist.min()) > 0.8
        assert float(m.local.dist[m.local.near].max()) <= 0.8
        other = make_model(geo, split=0.8)
        with pytest.raises(ValueError, match=r"must share one PhysicalPrior"):
            HierarchicalTransfer(m.global_, other.local, m.modulation)

    def test_prior_registered_once(self):
        m = make_model(plane_geometry())
        assert m.global_.prior is m.prior and m.local.prior is m.prior
        keys = list(m.state_dict())
        assert not [k for k in keys if ".prior." in k], keys
        assert {"prior.log_sigma_a", "prior.log_sigma_s_prime", "prior.log_eta_minus_1",
                "prior.radial"} <= set(keys)
        tree = [c for _, c in m.named_modules(remove_duplicate=False)]
        assert sum(isinstance(c, PhysicalPrior) for c in tree) == 1
        # parameters() keeps the order it had with the prior under global_ (optimizer state)
        names = [n for n, _ in m.named_parameters(remove_duplicate=False)]
        assert names == ["global_.pair_residual", "global_.vertex_residual", "prior.log_sigma_a",
                         "prior.log_sigma_s_prime", "prior.log_eta_minus_1", "prior.radial",
                         "local.texel_residual", "modulation.log_rho"]
        # the terms follow the model's prior through a copy and a dtype change
        c = copy.deepcopy(m).float()
        assert c.global_.prior is c.prior and c.local.prior is c.prior
        assert c.global_.prior.log_sigma_a.dtype == torch.float32
        # a state dict loads strictly into a fresh model and gives the same output
        fresh = make_model(plane_geometry(), seed=1)
        fresh.load_state_dict(m.state_dict(), strict=True)
        E = torch.rand(1, 2, *m.texture_size, dtype=DT)
        assert torch.equal(fresh(E), m(E))

    def test_a_term_on_its_own_owns_its_prior(self):
        geo = plane_geometry()
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.0,
                                  profile="dipole")
        loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                            geo["area"], geo["neighbours"])
        assert loc.prior is prior and "prior.log_sigma_a" in loc.state_dict()
        assert any(p is prior.log_sigma_a for p in loc.parameters())

    def test_dtype_shapes_and_errors(self):
        geo = plane_geometry()
        m = make_model(geo)
        out = m(torch.rand(3, 2, *m.texture_size, dtype=DT))
        assert out.shape == (3, 2, *m.texture_size) and out.dtype == DT
        with pytest.raises(ValueError, match=r"HierarchicalTransfer.forward\(\): E must be a "
                                             r"\(B, C, H, W\) tensor; got \(2, 6, 7\)"):
            m(torch.rand(2, 6, 7, dtype=DT))
        with pytest.raises(ValueError, match=r"channel must lie in \[0, 1\]"):
            m.impulse_response(torch.tensor([0]), torch.tensor([2]))
        with pytest.raises(ValueError, match=r"texels must be valid atlas texels; got \(row 0"):
            two = plane_geometry(two_charts=True)
            make_model(two).texel_index(torch.tensor([0]), torch.tensor([3]))


@pytest.mark.onnx
def test_forward_exports_to_onnx_and_matches_onnxruntime(tmp_path):
    import onnxruntime as ort

    geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
    model = make_model(geo, split=1.01).float()
    E = torch.rand(2, 2, *model.texture_size)
    path = tmp_path / "m.onnx"
    with torch.no_grad():
        torch.onnx.export(model, (E,), str(path), dynamo=False, input_names=["E"],
                          output_names=["B"], dynamic_axes={"E": {0: "batch"}})
        ref = model(E).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"E": E.numpy()})[0]
    assert np.allclose(got, ref, rtol=1e-4, atol=1e-7 * float(np.abs(ref).max()))


def test_medium_model_exports_frozen_to_onnx(tmp_path):
    """``torchsss export``'s path (the frozen inference form) carries the medium average: the
    weights are evaluated once in torch, so onnxruntime needs no sparse product."""
    import onnxruntime as ort

    from torchsss.deploy.onnx import export_onnx

    geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
    model = make_model(geo, split=1.01, medium_mm=0.6)
    E = torch.rand(2, 2, *model.texture_size, dtype=DT)
    path = tmp_path / "m.onnx"
    export_onnx(model, path, example_input=E.float())
    with torch.no_grad():
        ref = model(E).float().numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: E.float().numpy()})[0]
    assert np.allclose(got, ref, rtol=1e-4, atol=1e-6 * float(np.abs(ref).max()))

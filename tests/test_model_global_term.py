"""Tests for torchsss.model.global_term: the global term against a dense loop, reciprocity,
pattern errors, gradcheck; the modulation texture."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_fixtures import DT, WithPrior, make_model, naive_global, plane_geometry

from torchsss.model import GlobalTransfer, ModulationTexture, PhysicalPrior


class TestGlobalTransfer:
    def test_equals_dense_reference(self):
        geo = plane_geometry()
        model = make_model(geo)
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        far = model.global_(E).flatten(2)[:, :, model.valid_index] * model.modulation.rho()
        assert np.allclose(far.detach().numpy(), naive_global(model, E), rtol=1e-10, atol=0)

    def test_reciprocal_by_construction(self):
        geo = plane_geometry(H=7, W=8)
        model = make_model(geo, scale=0.4)
        N = model.n_texels
        t = torch.arange(N)
        # Columns of the texel-to-texel transfer matrix, channel 1, from the impulse path.
        R = model.global_.impulse_response(t, torch.ones(N, dtype=torch.long)).detach()
        assert torch.allclose(R, R.T, rtol=1e-12, atol=0)
        assert float(R.abs().max()) > 0

    def test_pairs_must_lie_beyond_the_split(self):
        geo = plane_geometry()
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.5,
                                  profile="dipole")
        args = (prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
                geo["texel_weights"], geo["area"], geo["vertices"])
        with pytest.raises(ValueError, match=r"farther apart than split_radius_mm=1.5"):
            GlobalTransfer(*args, torch.tensor([0]), torch.tensor([1]))  # 1 mm apart
        with pytest.raises(ValueError, match=r"each unordered pair must appear once"):
            GlobalTransfer(*args, torch.tensor([0, 8]), torch.tensor([8, 0]))
        with pytest.raises(ValueError, match=r"pairs must join two different vertices"):
            GlobalTransfer(*args, torch.tensor([3]), torch.tensor([3]))
        with pytest.raises(ValueError, match=r"pair_u must be an integer tensor"):
            GlobalTransfer(*args, torch.tensor([0.0]), torch.tensor([8]))

    def test_gradcheck(self):
        geo = plane_geometry(H=4, W=5, vstep=2)
        model = make_model(geo, split=0.6)
        E = torch.rand(1, 2, *model.texture_size, dtype=DT)
        names = ["prior.log_sigma_a", "prior.log_sigma_s_prime", "prior.log_eta_minus_1",
                 "prior.radial", "term.pair_residual", "term.vertex_residual"]
        g = WithPrior(model.prior, model.global_)
        params = dict(g.named_parameters())
        inputs = tuple(params[n].detach().clone().requires_grad_() for n in names)

        def f(*xs):
            return torch.func.functional_call(g, dict(zip(names, xs, strict=True)), (E,))

        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-8, rtol=1e-5)



class TestModulationTexture:
    def test_forward_and_gradcheck(self):
        vi = torch.tensor([0, 2, 3])
        m = ModulationTexture(vi, (2, 2), 2).to(DT)
        with torch.no_grad():
            m.log_rho.normal_()
        x = torch.rand(1, 2, 2, 2, dtype=DT)
        out = m(x)
        assert float(out[0, 0, 0, 1]) == 0.0
        assert torch.allclose(out.flatten(2)[0, :, vi], x.flatten(2)[0, :, vi] * m.rho())
        lr = m.log_rho.detach().clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda p: torch.func.functional_call(m, {"log_rho": p}, (x,)), (lr,))

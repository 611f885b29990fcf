"""Tests for torchsss.model.local_term: the local term against a naive loop, across seams,
against kornia's filter2d, the split radius, errors, gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_fixtures import (
    DT,
    WithPrior,
    default_dtype,
    make_model,
    naive_local,
    plane_geometry,
)

from torchsss.model import LocalTransfer, PhysicalPrior


class TestLocalTransfer:
    @pytest.mark.parametrize("two_charts", [False, True])
    def test_equals_naive_loop(self, two_charts):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=two_charts)
        model = make_model(geo, split=1.01)
        if two_charts:
            assert model.local.seam_t.numel() > 0
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        got = model.local(E).flatten(2)[:, :, model.valid_index].detach().numpy()
        assert np.allclose(got, naive_local(model, E), rtol=1e-10, atol=0)

    def test_kernels_cross_seams(self):
        # The same surface in one chart and in two charts (one of them flipped) gives the same
        # local response at every surface texel.
        one = plane_geometry(H=6, W=8, k=5)
        two = plane_geometry(H=6, W=8, k=5, two_charts=True)
        outs = []
        for geo in (one, two):
            m = make_model(geo, split=1.01, residuals=False, homogeneous=True)
            src_surface = torch.tensor([3 * 8 + 3, 2 * 8 + 4, 5 * 8 + 4])  # near the seam
            inv = torch.empty_like(geo["surface_of_valid"])
            inv[geo["surface_of_valid"]] = torch.arange(inv.numel())
            resp = m.local.impulse_response(inv[src_surface], torch.zeros(3, dtype=torch.long))
            outs.append(resp.detach()[:, inv])  # back to surface order
        assert torch.allclose(outs[0], outs[1], rtol=1e-12, atol=0)

    def test_homogeneous_interior_matches_kornia_filter2d(self):
        import kornia

        geo = plane_geometry(H=9, W=9, k=5)
        m = make_model(geo, split=1.01, residuals=False, homogeneous=True, scale=0.0)
        W = m.local.weights().detach()  # (C, N, 25)
        centre = 4 * 9 + 4
        E = torch.rand(1, 2, 9, 9, dtype=DT)
        got = m.local(E).detach()
        for c in range(2):
            kern = W[c, centre].reshape(1, 5, 5)
            ref = kornia.filters.filter2d(E[:, c : c + 1], kern, border_type="constant")
            assert torch.allclose(got[0, c, 2:7, 2:7], ref[0, 0, 2:7, 2:7], rtol=1e-12)

    def test_duplicate_neighbours_count_once(self):
        geo = plane_geometry(H=4, W=4, k=3)
        nb = geo["neighbours"].clone()
        nb[5, 0] = nb[5, 1]  # the table lists texel nb[5, 1] twice for texel 5
        N = nb.shape[0]
        with default_dtype(DT):
            prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.0,
                                  profile="dipole")
            loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                                geo["area"], nb, texel_residual=False)
        assert int(loc.table[5, 0]) == -1 and int(loc.table[5, 1]) == int(nb[5, 1])
        assert float(loc.weights()[0, 5, 0]) == 0.0

    def test_split_radius_limits_the_window(self):
        geo = plane_geometry(H=6, W=6, k=5)
        m = make_model(geo, split=0.6)  # only the 4-neighbourhood (0.5 mm) and the centre
        Wk = m.local.weights().detach()
        live = (Wk[0] > 0).sum(1)
        assert int(live.max()) == 5

    def test_errors(self):
        geo = plane_geometry(H=4, W=4, k=3)
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.0,
                                  profile="dipole")
        args = (prior, geo["valid_index"], geo["texture_size"], geo["position"], geo["area"])
        with pytest.raises(ValueError, match=r"k\*k columns for an odd k; got 4"):
            LocalTransfer(*args, geo["neighbours"][:, :4])
        with pytest.raises(ValueError, match=r"neighbours must hold -1 or indices below 16"):
            LocalTransfer(*args, geo["neighbours"] + 1)
        loc = LocalTransfer(*args, geo["neighbours"])
        with pytest.raises(ValueError, match=r"LocalTransfer.forward\(\): E must have shape "
                                             r"\(B, 1, 4, 4\); got \(1, 1, 4, 5\)"):
            loc(torch.zeros(1, 1, 4, 5))

    def test_gradcheck(self):
        geo = plane_geometry(H=4, W=4, k=3, two_charts=True)
        model = make_model(geo, split=0.8)
        E = torch.rand(1, 2, *model.texture_size, dtype=DT)
        loc = WithPrior(model.prior, model.local)
        names = ["prior.log_sigma_a", "prior.log_sigma_s_prime", "prior.log_eta_minus_1",
                 "prior.radial", "term.texel_residual"]
        params = dict(loc.named_parameters())
        inputs = tuple(params[n].detach().clone().requires_grad_() for n in names)

        def f(*xs):
            return torch.func.functional_call(loc, dict(zip(names, xs, strict=True)), (E,))

        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-8, rtol=1e-5)


def test_weights_by_row_chunks_equal_the_whole():
    """Without a gradient (freezing, export) the kernels are evaluated by chunks of rows; the
    result is the one-pass evaluation exactly, texel factors and residuals included."""
    from model_fixtures import make_model, plane_geometry

    torch.manual_seed(0)
    m = make_model(plane_geometry(H=6, W=8, k=5, two_charts=True), split=1.01)
    m.local.texel_factor = torch.nn.Parameter(0.1 * torch.randn(m.channels, m.n_texels))
    with torch.no_grad():
        for p in m.residual_parameters():
            p.normal_(0.0, 0.1)
    whole = m.local.weights()  # with a gradient: one pass
    with torch.no_grad():
        for rows in (1, 7, 48):
            part = m.local.weights(chunk_entries=rows * m.channels * 25)
            assert torch.equal(part, whole.detach()), rows

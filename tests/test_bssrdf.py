"""torchsss.physics.bssrdf: S_d against its definition, the single-scattering BRDF against
Chandrasekhar's exact single scattering and PHYSICS.md sec. 6.2."""

import math

import numpy as np
import pytest
import torch

from torchsss.physics import bssrdf, dipole, optics

F64 = torch.float64


def _hemisphere(n_mu=200):
    x, w = np.polynomial.legendre.leggauss(n_mu)
    mu = torch.tensor(0.5 * (x + 1), dtype=F64)
    return mu, torch.tensor(0.5 * w, dtype=F64)


class TestDiffuseBSSRDF:
    def test_equals_definition(self):
        torch.manual_seed(0)
        sa, sp, eta = torch.tensor([0.01, 0.02, 0.05]), torch.tensor([1.0, 1.2, 2.0]), 1.4
        m = bssrdf.DiffuseBSSRDF.from_parameters(sa, sp, eta)
        n = torch.tensor([0.0, 0.0, 1.0]).expand(5, 3)
        xi, xo = torch.randn(5, 3), torch.randn(5, 3)
        xi[:, 2] = xo[:, 2] = 0
        wi = torch.nn.functional.normalize(torch.randn(5, 3).abs(), dim=-1)
        wo = torch.nn.functional.normalize(torch.randn(5, 3).abs(), dim=-1)
        got = m(xi, n, wi, xo, n, wo)
        r = (xi - xo).norm(dim=-1, keepdim=True)
        ref = (optics.fresnel_transmittance(wi[:, 2:], eta) * dipole.dipole_rd(r, sa, sp, eta)
               * optics.fresnel_transmittance(wo[:, 2:], eta) / math.pi)
        assert got.shape == (5, 3)
        torch.testing.assert_close(got, ref)

    def test_below_horizon_is_zero(self):
        m = bssrdf.DiffuseBSSRDF.from_parameters(torch.tensor([0.01]), torch.tensor([1.0]))
        n = torch.tensor([[0.0, 0.0, 1.0]])
        x = torch.zeros(1, 3)
        down = torch.tensor([[0.0, 0.6, -0.8]])
        assert m(x, n, down, x, n, n).item() == 0.0

    def test_outgoing_integral_normalization(self):
        # PHYSICS.md sec. 1.3: int (1/pi) F_t(w_o) cos dw_o = 1 - F_dr,ext: 0.9389 at 1.3
        mu, w = _hemisphere()
        integral = 2 * (optics.fresnel_transmittance(mu, 1.3) * mu * w).sum()
        assert integral.item() == pytest.approx(0.9389, abs=1e-4)

    def test_gradcheck_all_inputs_and_parameters(self):
        n = torch.nn.functional.normalize(torch.tensor([[0.1, 0.0, 1.0]], dtype=F64), dim=-1)
        wi = torch.nn.functional.normalize(torch.tensor([[0.3, 0.1, 0.9]], dtype=F64), dim=-1)
        wo = torch.nn.functional.normalize(torch.tensor([[-0.2, 0.4, 0.8]], dtype=F64), dim=-1)
        xi = torch.tensor([[0.5, 0.2, 0.0]], dtype=F64)
        xo = torch.tensor([[-0.3, 0.1, 0.0]], dtype=F64)
        sa = torch.tensor([0.02, 0.1], dtype=F64)
        sp = torch.tensor([1.5, 0.8], dtype=F64)
        eta = torch.tensor(1.3, dtype=F64)
        args = [t.clone().requires_grad_() for t in (xi, n, wi, xo, n, wo, sa, sp, eta)]
        for model in ("dipole", "better-dipole"):
            assert torch.autograd.gradcheck(
                lambda *a, m=model: bssrdf.diffuse_bssrdf(*a, model=m), args)
        # the module, through its own parameters
        m = bssrdf.DiffuseBSSRDF.from_parameters(sa, sp, eta, model="better-dipole")
        names = [k for k, _ in m.named_parameters()]

        def f(*params):
            return torch.func.functional_call(m, dict(zip(names, params, strict=True)),
                                              (xi, n, wi, xo, n, wo))

        assert torch.autograd.gradcheck(f, [p.detach().clone().requires_grad_()
                                            for p in m.parameters()])

    def test_gradcheck(self):
        m = bssrdf.DiffuseBSSRDF.from_parameters(torch.tensor([0.02], dtype=F64),
                                                 torch.tensor([1.5], dtype=F64),
                                                 torch.tensor(1.3, dtype=F64))
        n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
        wi = torch.nn.functional.normalize(torch.tensor([[0.3, 0.1, 0.9]], dtype=F64), dim=-1)
        wo = torch.nn.functional.normalize(torch.tensor([[-0.2, 0.4, 0.8]], dtype=F64), dim=-1)
        xi = torch.tensor([[0.5, 0.2, 0.0]], dtype=F64, requires_grad=True)
        xo = torch.tensor([[-0.3, 0.1, 0.0]], dtype=F64)
        assert torch.autograd.gradcheck(lambda a: m(a, n, wi, xo, n, wo), (xi,))

    def test_errors(self):
        m = bssrdf.DiffuseBSSRDF.from_parameters(torch.tensor([0.01]), torch.tensor([1.0]))
        msg = r"DiffuseBSSRDF\(\): x_i must have shape \(\.\.\., 3\)"
        with pytest.raises(ValueError, match=msg):
            m(torch.zeros(2), torch.zeros(3), torch.zeros(3), torch.zeros(3), torch.zeros(3),
              torch.zeros(3))
        with pytest.raises(ValueError, match="model must be one of"):
            bssrdf.DiffuseBSSRDF.from_parameters(torch.tensor([0.01]), torch.tensor([1.0]),
                                                 model="pbd")


class TestSingleScattering:
    @pytest.mark.parametrize("omega", [0.3, 0.9, 0.99])
    def test_index_matched_exact_single_scattering(self, omega):
        # eta = 1, g = 0, normal incidence: R_1 = (omega/2)(1 - ln 2) (Chandrasekhar)
        mu, w = _hemisphere()
        wo = torch.stack([torch.sqrt(1 - mu**2), torch.zeros_like(mu), mu], -1)
        n = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand_as(wo)
        f = bssrdf.single_scattering_brdf(n, wo, n, torch.tensor([1 - omega], dtype=F64),
                                          torch.tensor([omega], dtype=F64), 0.0, 1.0)[:, 0]
        R1 = 2 * math.pi * (f * mu * w).sum().item()
        assert R1 == pytest.approx(omega / 2 * (1 - math.log(2)), rel=1e-10)

    @pytest.mark.parametrize("eta,ref", [(1.3, 0.0681), (1.5, 0.0483)])
    def test_mismatched_against_physics_table(self, eta, ref):
        # PHYSICS.md sec. 6.2 "exact SS", albedo 0.9, per unit flux entering
        mu, w = _hemisphere(400)
        wo = torch.stack([torch.sqrt(1 - mu**2), torch.zeros_like(mu), mu], -1)
        n = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand_as(wo)
        f = bssrdf.single_scattering_brdf(n, wo, n, torch.tensor([0.1], dtype=F64),
                                          torch.tensor([0.9], dtype=F64), 0.0, eta)[:, 0]
        per_entering = 2 * math.pi * (f * mu * w).sum() / optics.fresnel_transmittance(
            torch.tensor(1.0, dtype=F64), eta)
        assert per_entering.item() == pytest.approx(ref, abs=1e-4)

    def test_reciprocity(self):
        torch.manual_seed(1)
        n = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(6, 3)
        a = torch.nn.functional.normalize(torch.rand(6, 3, dtype=F64) + 0.1, dim=-1)
        b = torch.nn.functional.normalize(torch.rand(6, 3, dtype=F64) + 0.1, dim=-1)
        args = (torch.tensor([0.05], dtype=F64), torch.tensor([2.0], dtype=F64), 0.6, 1.4)
        torch.testing.assert_close(bssrdf.single_scattering_brdf(a, b, n, *args),
                                   bssrdf.single_scattering_brdf(b, a, n, *args))

    def test_hg_normalized(self):
        mu, w = _hemisphere(400)
        c = 2 * mu - 1
        for g in (0.0, 0.5, 0.9, -0.3):
            total = 2 * math.pi * 2 * (bssrdf.henyey_greenstein(c, g) * w).sum()
            assert total.item() == pytest.approx(1.0, abs=1e-6)

    def test_edge_cases_have_no_nan(self):
        # eta < 1 beyond the critical angle, grazing and below-horizon directions at eta = 1
        n = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(4, 3)
        th = torch.tensor([72.0, 90.0, 100.0, 30.0], dtype=F64).deg2rad()
        w = torch.stack([torch.sin(th), torch.zeros_like(th), torch.cos(th)], -1)
        w = w.clone().requires_grad_()
        for eta_v in (0.8, 1.0, 1.3):
            eta = torch.tensor(eta_v, dtype=F64, requires_grad=True)
            f = bssrdf.single_scattering_brdf(w, n[:1].expand(4, 3) * 0 + n, n,
                                              torch.tensor([0.1], dtype=F64),
                                              torch.tensor([0.9], dtype=F64), 0.3, eta)
            assert torch.isfinite(f).all()
            gw, ge = torch.autograd.grad(f.sum(), (w, eta))
            assert torch.isfinite(gw).all() and torch.isfinite(ge).all()
        f = bssrdf.single_scattering_brdf(w.detach(), n, n, torch.tensor([0.1], dtype=F64),
                                          torch.tensor([0.9], dtype=F64), 0.0, 0.8)
        assert f[0].item() == 0.0 and f[3].item() > 0  # 72 deg is beyond asin(0.8) = 53 deg

    def test_gradcheck(self):
        n = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=F64)
        wi = torch.nn.functional.normalize(torch.tensor([[0.3, 0.1, 0.9], [0.5, -0.2, 0.6]],
                                                        dtype=F64), dim=-1).requires_grad_()
        wo = torch.nn.functional.normalize(torch.tensor([[-0.2, 0.4, 0.8], [0.1, 0.1, 0.9]],
                                                        dtype=F64), dim=-1).requires_grad_()
        sa = torch.tensor([0.05, 0.2], dtype=F64, requires_grad=True)
        ss = torch.tensor([2.0, 1.0], dtype=F64, requires_grad=True)
        eta = torch.tensor(1.4, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda a, b, c, d, e: bssrdf.single_scattering_brdf(a, b, n, c, d, 0.4, e),
            (wi, wo, sa, ss, eta))
        c = torch.linspace(-0.9, 0.9, 5, dtype=F64, requires_grad=True)
        g = torch.tensor(0.6, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(bssrdf.henyey_greenstein, (c, g))

    def test_jensen_bssrdf_one_parameter_set(self):
        m = bssrdf.JensenBSSRDF(torch.tensor([0.01], dtype=F64), torch.tensor([2.0], dtype=F64),
                                g=0.5, eta=1.3)
        assert m.sigma_a.dtype == F64
        torch.testing.assert_close(m.sigma_s_prime, torch.tensor([1.0], dtype=F64))
        n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
        x = torch.zeros(1, 3, dtype=F64)
        y = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
        (m.diffuse(x, n, n, y, n, n).sum() + m.single_scattering(n, n, n).sum()).backward()
        assert m.log_sigma_s.grad is not None and m.log_sigma_a.grad is not None
        with torch.no_grad():
            m.log_sigma_s += 1.0  # one update moves both terms
        ref = bssrdf.diffuse_bssrdf(x, n, n, y, n, n, m.sigma_a, m.sigma_s * 0.5, m.eta)
        torch.testing.assert_close(m(x, n, n, y, n, n), ref)
        ss = bssrdf.single_scattering_brdf(n, n, n, m.sigma_a, m.sigma_s, 0.5, m.eta)
        torch.testing.assert_close(m.single_scattering(n, n, n), ss)
        assert "g=0.5" in repr(m) and "mm^-1" in repr(m)

"""torchsss.physics.optics against closed forms, PHYSICS.md spot values and scipy quadrature."""

import math

import numpy as np
import pytest
import scipy.integrate as si
import torch

from torchsss.physics import optics

F64 = torch.float64


def fresnel_ref(theta_i: float, eta: float) -> float:
    """Textbook Fresnel from angles (Born and Wolf), written independently of the code."""
    s = math.sin(theta_i) / eta
    if s >= 1:
        return 1.0
    tt = math.asin(s)
    if theta_i == 0:
        return ((eta - 1) / (eta + 1)) ** 2
    rs = math.sin(theta_i - tt) / math.sin(theta_i + tt)
    rp = math.tan(theta_i - tt) / math.tan(theta_i + tt)
    return 0.5 * (rs * rs + rp * rp)


class TestFresnelReflectance:
    def test_normal_incidence_closed_form(self):
        for eta in [1.0, 1.3, 1.33, 1.5, 2.4, 0.7]:
            f = optics.fresnel_reflectance(torch.tensor(1.0, dtype=F64), eta)
            assert f.item() == pytest.approx(((eta - 1) / (eta + 1)) ** 2, abs=1e-15)

    @pytest.mark.parametrize("eta,table", [
        # PHYSICS.md sec. 2.1 spot values
        (1.3, {30: 0.017962, 45: 0.023817, 60: 0.053400, 75: 0.201336, 85: 0.573996}),
        (1.5, {30: 0.041523, 45: 0.050240, 60: 0.089187, 75: 0.253061, 85: 0.612800}),
    ])
    def test_spot_values(self, eta, table):
        deg = torch.tensor(list(table), dtype=F64)
        f = optics.fresnel_reflectance(torch.cos(torch.deg2rad(deg)), eta)
        np.testing.assert_allclose(f.numpy(), list(table.values()), atol=1e-6)

    def test_against_angle_formula(self):
        for eta in [1.3, 1.5, 1 / 1.3, 1 / 1.5]:
            th = np.linspace(0.01, 1.55, 37)
            f = optics.fresnel_reflectance(torch.tensor(np.cos(th)), eta).numpy()
            ref = [fresnel_ref(t, eta) for t in th]
            np.testing.assert_allclose(f, ref, atol=1e-12)

    def test_brewster_angle_p_polarization_vanishes(self):
        # at Brewster's angle r_par = 0, so F_r = r_perp^2 / 2 = ((n^2-1)/(n^2+1))^2 / 2
        for eta in [1.3, 1.5]:
            tb = math.atan(eta)
            f = optics.fresnel_reflectance(torch.tensor(math.cos(tb), dtype=F64), eta).item()
            assert f == pytest.approx(0.5 * ((eta**2 - 1) / (eta**2 + 1)) ** 2, abs=1e-14)

    def test_total_internal_reflection(self):
        eta = 1 / 1.3  # light inside eta = 1.3 heading out
        crit = math.asin(1 / 1.3)
        assert math.degrees(crit) == pytest.approx(50.285, abs=1e-3)
        beyond = torch.cos(torch.tensor([crit + 1e-6, 1.0, 1.4, math.pi / 2], dtype=F64))
        assert torch.all(optics.fresnel_reflectance(beyond, eta) == 1.0)
        before = optics.fresnel_reflectance(torch.tensor(math.cos(crit - 1e-3), dtype=F64), eta)
        assert before.item() < 1.0
        # PHYSICS.md: internal incidence at 1.3, 45 deg -> 0.092946
        f45 = optics.fresnel_reflectance(torch.tensor(math.cos(math.pi / 4), dtype=F64), eta)
        assert f45.item() == pytest.approx(0.092946, abs=1e-6)

    def test_grazing(self):
        for eta in [1.0, 1.5, 0.7]:
            assert optics.fresnel_reflectance(torch.tensor(0.0, dtype=F64), eta).item() == 1.0

    def test_transmittance_complements(self):
        c = torch.linspace(0, 1, 11, dtype=F64)
        t = optics.fresnel_transmittance(c, 1.4)
        torch.testing.assert_close(t, 1 - optics.fresnel_reflectance(c, 1.4))

    def test_broadcast_dtype_device(self, device):
        c = torch.rand(4, 1, device=device)
        eta = torch.tensor([1.2, 1.3, 1.5], device=device)
        out = optics.fresnel_reflectance(c, eta)
        assert out.shape == (4, 3) and out.dtype == torch.float32 and out.device == c.device

    def test_gradcheck(self):
        c = torch.tensor([0.2, 0.5, 0.9, 1.0 - 1e-3], dtype=F64, requires_grad=True)
        eta = torch.tensor([1.3, 1.5, 0.9, 1.1], dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(optics.fresnel_reflectance, (c, eta))
        assert torch.autograd.gradcheck(optics.fresnel_transmittance, (c, eta))

    def test_grazing_one_sided_derivative(self):
        # dF_r/dcos at cos = 0+ against a one-sided difference of the textbook formula
        c = torch.tensor(0.0, dtype=F64, requires_grad=True)
        (g,) = torch.autograd.grad(optics.fresnel_reflectance(c, 1.3), c)
        h = 1e-7
        fd = (fresnel_ref(math.acos(h), 1.3) - 1.0) / h
        assert g.item() == pytest.approx(fd, rel=1e-4)
        assert g.item() == pytest.approx(-6.48, abs=0.01)

    def test_polynomial_range(self):
        with pytest.raises(ValueError, match=r"fresnel_diffuse_reflectance\(method='polynomial'\)"
                                             r"\(\): eta must lie in \[1.0, 3.0\]; got 4.0"):
            optics.fresnel_diffuse_reflectance(4.0)
        with pytest.raises(ValueError, match=r"eta must lie in \[1.0, 3.0\]; got 0.5"):
            optics.boundary_factor_A(0.5)
        assert 0 < optics.fresnel_diffuse_reflectance(4.0, method="exact").item() < 1

    def test_gradient_finite_at_edges(self):
        c = torch.tensor([0.0, 1.0], dtype=F64, requires_grad=True)
        eta = torch.tensor(1.0, dtype=F64, requires_grad=True)
        optics.fresnel_reflectance(c, eta).sum().backward()
        assert torch.isfinite(c.grad).all() and torch.isfinite(eta.grad).all()

    def test_errors(self):
        with pytest.raises(ValueError, match=r"fresnel_reflectance\(\): cos_theta_i must lie in"):
            optics.fresnel_reflectance(torch.tensor([1.2]), 1.3)
        with pytest.raises(ValueError, match=r"fresnel_reflectance\(\): eta must be > 0; got"):
            optics.fresnel_reflectance(torch.tensor([0.5]), 0.0)
        with pytest.raises(ValueError, match=r"eta must be finite; got nan"):
            optics.fresnel_transmittance(torch.tensor([0.5]), float("nan"))
        with pytest.raises(ValueError, match=r"must broadcast together"):
            optics.fresnel_reflectance(torch.rand(3), torch.full((2,), 1.3))


def _moment_quad(eta: float, i: int, internal: bool) -> float:
    rel = 1 / eta if internal else eta
    crit = math.sqrt(max(0.0, 1 - rel**2)) if rel < 1 else 0.0

    def f(mu):
        return fresnel_ref(math.acos(mu), rel) * mu**i

    pts = [crit] if 0 < crit < 1 else None
    return si.quad(f, 0, 1, points=pts, epsabs=1e-14, epsrel=1e-13, limit=200)[0]


class TestFresnelMoments:
    @pytest.mark.parametrize("eta", [1.0, 1.1, 1.3, 1.5, 2.0, 0.8])
    @pytest.mark.parametrize("i", [0, 1, 2, 3])
    @pytest.mark.parametrize("internal", [True, False])
    def test_exact_against_scipy(self, eta, i, internal):
        got = optics.fresnel_moment(torch.tensor(eta, dtype=F64), i, internal=internal).item()
        assert got == pytest.approx(_moment_quad(eta, i, internal), abs=1e-11)

    def test_table_values(self):
        # PHYSICS.md sec. 2.2: exact F_dr,int = 2 C1, 3 C2, F_dr,ext
        eta = torch.tensor([1.1, 1.3, 1.5, 2.0], dtype=F64)
        np.testing.assert_allclose(
            optics.fresnel_diffuse_reflectance(eta, "exact").numpy(),
            [0.194345, 0.444457, 0.596346, 0.790149], atol=1e-6)
        np.testing.assert_allclose(
            (3 * optics.fresnel_moment(eta, 2)).numpy(),
            [0.087920, 0.300267, 0.464431, 0.704870], atol=1e-6)
        np.testing.assert_allclose(
            (2 * optics.fresnel_moment(eta, 1, internal=False)).numpy(),
            [0.025157, 0.061132, 0.091778, 0.160597], atol=1e-6)

    def test_polynomial_close_to_exact(self):
        eta = torch.linspace(1.1, 2.0, 19, dtype=F64)
        poly = optics.fresnel_diffuse_reflectance(eta, "polynomial")
        exact = optics.fresnel_diffuse_reflectance(eta, "exact")
        # PHYSICS.md sec. 2.2: the fits are good to about 1e-3 (1.0e-3 at eta = 2.0)
        assert (poly - exact).abs().max() < 1.5e-3
        for i in (1, 2):
            fit = optics.fresnel_moment(eta, i, method="polynomial")
            assert (fit - optics.fresnel_moment(eta, i)).abs().max() < 3e-3

    def test_polynomial_formula(self):
        e = 1.3
        f = optics.fresnel_diffuse_reflectance(torch.tensor(e, dtype=F64), "polynomial").item()
        assert f == pytest.approx(-1.440 / e**2 + 0.710 / e + 0.668 + 0.0636 * e, abs=1e-15)
        assert f == pytest.approx(0.444763, abs=1e-6)

    def test_reciprocity_identity(self):
        eta = torch.linspace(1.05, 2.5, 12, dtype=F64)
        f_int = optics.fresnel_diffuse_reflectance(eta, "exact")
        f_ext = 2 * optics.fresnel_moment(eta, 1, internal=False)
        torch.testing.assert_close(1 - f_int, (1 - f_ext) / eta**2, atol=1e-13, rtol=0)

    def test_exact_at_index_match(self):
        one = torch.tensor(1.0, dtype=F64)
        f_dr = optics.fresnel_diffuse_reflectance(one, "exact").item()
        assert f_dr == pytest.approx(0, abs=1e-15)
        assert optics.boundary_factor_A(one, "exact").item() == pytest.approx(1.0, abs=1e-14)
        # the polynomial is a fit: 0.0016 at eta = 1 (PHYSICS.md sec. 2.2)
        assert optics.fresnel_diffuse_reflectance(one).item() == pytest.approx(0.0016, abs=1e-12)

    def test_boundary_factor(self):
        A = optics.boundary_factor_A(torch.tensor([1.3, 1.5], dtype=F64))
        np.testing.assert_allclose(A.numpy(), [2.602064, 3.959497], atol=1e-6)

    def test_gradcheck_eta(self):
        eta = torch.tensor([0.8, 1.2, 1.45], dtype=F64, requires_grad=True)
        eta_poly = torch.tensor([1.05, 1.2, 2.5], dtype=F64, requires_grad=True)
        for m, e in (("exact", eta), ("polynomial", eta_poly)):
            assert torch.autograd.gradcheck(
                lambda x, m=m: optics.fresnel_diffuse_reflectance(x, m), (e,))
            assert torch.autograd.gradcheck(lambda x, m=m: optics.boundary_factor_A(x, m), (e,))
        for i in (0, 1, 2, 3):
            for internal in (True, False):
                assert torch.autograd.gradcheck(
                    lambda x, i=i, s=internal: optics.fresnel_moment(x, i, internal=s), (eta,))
        for i in (1, 2):
            assert torch.autograd.gradcheck(
                lambda x, i=i: optics.fresnel_moment(x, i, method="polynomial"), (eta_poly,))

    def test_moment_gradient_at_index_match_is_finite(self):
        for i in (0, 1, 2):
            e = torch.tensor(1.0, dtype=F64, requires_grad=True)
            (g,) = torch.autograd.grad(optics.fresnel_moment(e, i), e)
            assert torch.isfinite(g)

    def test_derivative_against_finite_difference_of_scipy(self):
        e0, h = 1.4, 1e-5
        eta = torch.tensor(e0, dtype=F64, requires_grad=True)
        (g,) = torch.autograd.grad(optics.fresnel_diffuse_reflectance(eta, "exact"), eta)
        fd = (2 * _moment_quad(e0 + h, 1, True) - 2 * _moment_quad(e0 - h, 1, True)) / (2 * h)
        assert g.item() == pytest.approx(fd, rel=1e-5)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"method must be one of \['polynomial', 'exact'\]"):
            optics.fresnel_diffuse_reflectance(1.3, method="fast")
        with pytest.raises(ValueError, match=r"fresnel_moment\(\): i must be 1 or 2"):
            optics.fresnel_moment(1.3, 3, method="polynomial")
        with pytest.raises(ValueError, match=r"boundary_factor_A\b.*|eta must be > 0"):
            optics.boundary_factor_A(-1.0)


class TestModules:
    def test_fresnel_transmittance_module(self):
        m = optics.FresnelTransmittance(1.4)
        c = torch.rand(5)
        torch.testing.assert_close(m(c), optics.fresnel_transmittance(c, 1.4))
        assert "eta=1.4" in repr(m)
        m(c).sum().backward()
        assert m.log_eta.grad is not None
        m64 = optics.FresnelTransmittance(torch.tensor(1.4, dtype=F64))
        c64 = torch.tensor([0.2, 0.7], dtype=F64)
        assert torch.autograd.gradcheck(
            lambda le: torch.func.functional_call(m64, {"log_eta": le}, (c64,)),
            (m64.log_eta.detach().clone().requires_grad_(),))

    def test_boundary_module_gradcheck(self):
        m = optics.BoundaryFactorA(torch.tensor(1.3, dtype=F64), method="exact")

        def f(log_eta):
            return torch.func.functional_call(m, {"log_eta": log_eta}, ())

        assert torch.autograd.gradcheck(f, (m.log_eta.detach().clone().requires_grad_(),))
        torch.testing.assert_close(m(), optics.boundary_factor_A(torch.tensor(1.3, dtype=F64),
                                                                 "exact"))

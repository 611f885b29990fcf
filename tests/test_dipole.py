"""torchsss.physics.dipole against PHYSICS.md tables, a slow reference loop and scipy quadrature."""

import math

import numpy as np
import pytest
import scipy.integrate as si
import torch

from torchsss.physics import dipole

F64 = torch.float64


def rd_reference(r, sigma_a, sigma_sp, eta):
    """Jensen 2001 dipole written out in plain Python floats (the slow, obvious version)."""
    st = sigma_a + sigma_sp
    ap = sigma_sp / st
    s_tr = math.sqrt(3 * sigma_a * st)
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    A = (1 + fdr) / (1 - fdr)
    zr = 1 / st
    zv = zr + 4 * A / (3 * st)
    dr, dv = math.hypot(r, zr), math.hypot(r, zv)
    return ap / (4 * math.pi) * (zr * (1 + s_tr * dr) * math.exp(-s_tr * dr) / dr**3
                                 + zv * (1 + s_tr * dv) * math.exp(-s_tr * dv) / dv**3)


class TestDipoleRd:
    def test_skimmilk_table(self):
        # PHYSICS.md sec. 1.3, Skimmilk red (sigma_s' = 0.70, sigma_a = 0.0014 /mm), eta = 1.3
        r = torch.tensor([0, 0.1, 0.5, 1, 2, 5, 10, 20], dtype=F64)
        ref = [4.08225497e-2, 4.05355693e-2, 3.45720394e-2, 2.31436913e-2, 9.19040035e-3,
               1.66232423e-3, 3.60425711e-4, 4.73435630e-5]
        np.testing.assert_allclose(dipole.dipole_rd(r, 0.0014, 0.70, 1.3).numpy(), ref, rtol=1e-8)

    def test_unit_medium_table(self):
        r = torch.tensor([0, 0.5, 1, 2, 5], dtype=F64)
        np.testing.assert_allclose(
            dipole.dipole_rd(r, 0.1, 0.9, 1.0).numpy(),
            [7.24061554e-2, 5.24320941e-2, 2.67647778e-2, 7.05048374e-3, 3.20365308e-4], rtol=1e-8)
        np.testing.assert_allclose(
            dipole.dipole_rd(r, 0.1, 0.9, 1.5).numpy(),
            [6.43579657e-2, 4.50443343e-2, 2.09511459e-2, 4.38355216e-3, 1.83310500e-4], rtol=1e-8)

    def test_matches_reference_loop(self):
        rng = np.random.default_rng(0)
        for _ in range(20):
            r, sa, sp, eta = rng.uniform(0, 10), rng.uniform(0, 0.5), rng.uniform(0.1, 5), \
                rng.uniform(1.0, 1.8)
            got = dipole.dipole_rd(torch.tensor(r, dtype=F64), sa, sp, eta).item()
            assert got == pytest.approx(rd_reference(r, sa, sp, eta), rel=1e-12)

    @pytest.mark.parametrize("sa,sp,eta", [(0.1, 0.9, 1.3), (0.0021, 2.19, 1.5), (0.5, 1.0, 1.0)])
    def test_radial_integral_equals_closed_form_total(self, sa, sp, eta):
        def f(x):
            rd = dipole.dipole_rd(torch.tensor(x, dtype=F64), sa, sp, eta)
            return 2 * math.pi * x * rd.item()

        integral = si.quad(f, 0, np.inf, limit=400, epsabs=1e-13, epsrel=1e-12)[0]
        total = dipole.total_diffuse_reflectance(torch.tensor(sp / (sa + sp), dtype=F64), eta)
        assert integral == pytest.approx(total.item(), abs=1e-8)

    def test_broadcast_per_channel_per_texel(self):
        r = torch.rand(7, 1)
        sa = torch.tensor([0.01, 0.02, 0.05])
        sp = torch.tensor([1.0, 1.5, 2.0])
        out = dipole.dipole_rd(r, sa, sp, 1.3)
        assert out.shape == (7, 3) and out.dtype == torch.float32
        for c in range(3):
            torch.testing.assert_close(out[:, c], dipole.dipole_rd(r[:, 0], sa[c], sp[c], 1.3))
        # per-texel parameter maps
        maps = dipole.dipole_rd(torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5) * 0.1 + 0.01,
                                torch.rand(3, 1, 1) + 1, 1.4)
        assert maps.shape == (2, 3, 4, 5)

    def test_dtype_and_device_preserved(self, device):
        r = torch.linspace(0, 5, 10, dtype=F64, device=device)
        out = dipole.dipole_rd(r, 0.01, 1.0, 1.3)
        assert out.dtype == F64 and out.device == r.device

    def test_edge_cases_finite(self):
        # r = 0, sigma_a = 0 (Spectralon), huge r (underflow to 0), alpha' -> 0
        r = torch.tensor([0.0, 1e-9, 1.0, 1e4], dtype=F64, requires_grad=True)
        sa = torch.tensor(0.0, dtype=F64, requires_grad=True)
        sp = torch.tensor(11.6, dtype=F64, requires_grad=True)
        eta = torch.tensor(1.3, dtype=F64, requires_grad=True)
        for fn in (dipole.dipole_rd, dipole.better_dipole_rd):
            out = fn(r, sa, sp, eta)
            assert torch.isfinite(out).all() and out[-1] >= 0
            grads = torch.autograd.grad(out.sum(), (r, sa, sp, eta))
            assert all(torch.isfinite(g).all() for g in grads)
        big = dipole.dipole_rd(torch.tensor([1e5]), 0.1, 1.0, 1.3)
        assert big.item() == 0.0
        small_albedo = dipole.dipole_rd(torch.tensor([1.0], dtype=F64), 1e3, 1e-9, 1.3)
        assert torch.isfinite(small_albedo).all() and small_albedo.item() >= 0

    def test_sigma_a_zero_gradient_matches_one_sided_difference(self):
        # dR/dsigma_a at 0 is finite (R depends on sigma_tr^2 = 3 sigma_a sigma_t' to first order)
        # but R(sigma_a) = R0 + c1 sigma_a + c32 sigma_a^1.5 + ..., so plain finite differences
        # converge slowly; fit those terms to one-sided samples and read off c1.
        sa = torch.tensor(0.0, dtype=F64, requires_grad=True)
        r = torch.tensor(2.0, dtype=F64)
        h = np.array([1, 2, 3, 4, 6, 8]) * 1e-6
        basis = np.stack([np.ones_like(h), h, h**1.5, h**2, h**2.5], 1)
        for fn in (dipole.dipole_rd, dipole.better_dipole_rd):
            (g0,) = torch.autograd.grad(fn(r, sa, 1.0, 1.3), sa)
            vals = np.array([fn(r, x, 1.0, 1.3).item() for x in h])
            coef = np.linalg.lstsq(basis, vals - fn(r, 0.0, 1.0, 1.3).item(), rcond=None)[0]
            assert g0.item() == pytest.approx(coef[1], rel=1e-5)
        (g,) = torch.autograd.grad(dipole.dipole_rd(r, sa, 1.0, 1.3), sa)
        vals = np.array([rd_reference(2.0, x, 1.0, 1.3) for x in h])
        coef = np.linalg.lstsq(basis, vals - rd_reference(2.0, 0.0, 1.0, 1.3), rcond=None)[0]
        assert g.item() == pytest.approx(coef[1], rel=1e-5)

    def test_gradcheck(self):
        r = torch.tensor([0.05, 0.3, 1.0, 4.0], dtype=F64, requires_grad=True)
        sa = torch.tensor([0.01, 0.1, 1e-4, 0.3], dtype=F64, requires_grad=True)
        sp = torch.tensor([1.0, 2.0, 0.5, 1.5], dtype=F64, requires_grad=True)
        # (F_dr has a kink at eta = 1 exactly: total internal reflection starts there)
        eta = torch.tensor([1.3, 1.05, 1.5, 1.2], dtype=F64, requires_grad=True)
        for fn in (dipole.dipole_rd, dipole.better_dipole_rd):
            for fr in ("polynomial", "exact"):
                assert torch.autograd.gradcheck(lambda *a, fn=fn, fr=fr: fn(*a, fresnel=fr),
                                                (r, sa, sp, eta))

    def test_errors(self):
        one = torch.tensor([1.0])
        with pytest.raises(ValueError, match=r"dipole_rd\(\): r must be >= 0; got -1.0"):
            dipole.dipole_rd(-one, 0.1, 1.0, 1.3)
        with pytest.raises(ValueError, match=r"dipole_rd\(\): sigma_a must be >= 0; got -0.5"):
            dipole.dipole_rd(one, -0.5, 1.0, 1.3)
        with pytest.raises(ValueError, match=r"sigma_s_prime must be finite; got inf"):
            dipole.dipole_rd(one, 0.1, float("inf"), 1.3)
        with pytest.raises(ValueError, match=r"better_dipole_rd\(\): eta must be > 0; got 0.0"):
            dipole.better_dipole_rd(one, 0.1, 1.0, 0.0)
        with pytest.raises(ValueError, match=r"dipole_rd\(\): arguments must broadcast together"):
            dipole.dipole_rd(torch.rand(3), torch.rand(4), 1.0, 1.3)
        with pytest.raises(ValueError, match=r"sigma_a \+ sigma_s_prime must be > 0"):
            dipole.dipole_rd(one, 0.0, 0.0, 1.3)
        with pytest.raises(ValueError, match=r"tensors must share one device"):
            dipole.dipole_rd(torch.ones(1, device="meta"), torch.ones(1), 1.0, 1.3)


class TestBetterDipole:
    def test_table(self):
        r = torch.tensor([0, 0.5, 1, 2, 5], dtype=F64)
        np.testing.assert_allclose(
            dipole.better_dipole_rd(r, 0.1, 0.9, 1.5).numpy(),
            [2.61212072e-2, 1.97572155e-2, 1.10426673e-2, 3.47957836e-3, 2.59348897e-4],
            rtol=1e-7)

    @pytest.mark.parametrize("eta", [1.0, 1.3, 1.5])
    def test_radial_integral_equals_closed_form_total(self, eta):
        def f(x):
            return 2 * math.pi * x * dipole.better_dipole_rd(torch.tensor(x, dtype=F64),
                                                             0.1, 0.9, eta).item()

        integral = si.quad(f, 0, np.inf, limit=400, epsabs=1e-13, epsrel=1e-12)[0]
        total = dipole.total_diffuse_reflectance(torch.tensor(0.9, dtype=F64), eta,
                                                 model="better-dipole")
        assert integral == pytest.approx(total.item(), abs=1e-8)


class TestAnnulus:
    @pytest.mark.parametrize("model", ["dipole", "better-dipole"])
    @pytest.mark.parametrize("sa", [0.1, 1e-3, 0.0])
    def test_against_quadrature(self, model, sa):
        fn = dipole.profile_function(model)
        edges = [0.0, 0.05, 0.3, 1.0, 2.5, 8.0]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            def f(x):
                return 2 * math.pi * x * fn(torch.tensor(x, dtype=F64), sa, 0.9, 1.3).item()

            ref = si.quad(f, lo, hi, epsabs=1e-15, epsrel=1e-13)[0] / (math.pi * (hi**2 - lo**2))
            got = dipole.dipole_rd_annulus(torch.tensor(lo, dtype=F64), torch.tensor(hi, dtype=F64),
                                           sa, 0.9, 1.3, model=model)
            assert got.item() == pytest.approx(ref, rel=1e-10)

    @pytest.mark.parametrize("model", ["dipole", "better-dipole"])
    def test_gradcheck_and_sigma_a_zero(self, model):
        lo = torch.tensor([0.0, 0.5, 2.0], dtype=F64)
        hi = torch.tensor([0.5, 2.0, 6.0], dtype=F64)
        sa = torch.tensor([0.02, 0.1, 0.01], dtype=F64, requires_grad=True)
        sp = torch.tensor([1.0, 2.0, 0.9], dtype=F64, requires_grad=True)
        eta = torch.tensor(1.4, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(
            lambda a, b, c: dipole.dipole_rd_annulus(lo, hi, a, b, c, model=model), (sa, sp, eta))
        # gradient at sigma_a = 0 against the linear coefficient of a one-sided fit
        z = torch.zeros(3, dtype=F64, requires_grad=True)
        sp0, eta0 = sp.detach(), eta.detach()
        (g,) = torch.autograd.grad(dipole.dipole_rd_annulus(lo, hi, z, sp0, eta0, model=model)
                                   .sum(), z)

        def at(x):
            return dipole.dipole_rd_annulus(lo, hi, torch.full((3,), x, dtype=F64), sp0, eta0,
                                            model=model).numpy()

        h = np.array([1, 2, 3, 4, 6, 8]) * 1e-6
        basis = np.stack([h, h**1.5, h**2, h**2.5], 1)
        vals = np.stack([at(x) - at(0.0) for x in h])
        coef = np.linalg.lstsq(basis, vals, rcond=None)[0]
        np.testing.assert_allclose(g.numpy(), coef[0], rtol=1e-5)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"dipole_rd_annulus\(\): r_hi must be > r_lo; "
                                             r"got \(r_lo, r_hi\) = \[\(1.0, 1.0\)\]"):
            dipole.dipole_rd_annulus(torch.tensor([1.0]), torch.tensor([1.0]), 0.1, 1.0, 1.3)
        with pytest.raises(ValueError, match=r"model must be one of \['dipole', 'better-dipole'\]"):
            dipole.dipole_rd_annulus(0.0, 1.0, 0.1, 1.0, 1.3, model="pbd")


class TestTotals:
    def test_table(self):
        a = torch.tensor([0.5, 0.9, 0.99], dtype=F64)
        np.testing.assert_allclose(dipole.total_diffuse_reflectance(a, 1.0)[:2].numpy(),
                                   [0.0877329, 0.3852911], atol=1e-7)
        assert dipole.total_diffuse_reflectance(a, 1.0)[2].item() == pytest.approx(0.7464691,
                                                                                  abs=1e-7)
        np.testing.assert_allclose(
            dipole.total_diffuse_reflectance(torch.tensor(0.9, dtype=F64),
                                             torch.tensor([1.3, 1.5], dtype=F64)).numpy(),
            [0.2991292, 0.2746581], atol=1e-7)
        better = {1.0: [0.0460719, 0.3440871, 0.7380471], 1.3: [0.0289353, 0.2434219, 0.6420332],
                  1.5: [0.0216334, 0.1872273, 0.5664837]}
        for eta, ref in better.items():
            got = dipole.total_diffuse_reflectance(a, eta, model="better-dipole")
            np.testing.assert_allclose(got.numpy(), ref, atol=1e-7)

    def test_limits_and_monotone(self):
        a = torch.linspace(0, 1, 2001, dtype=F64)
        for model in dipole.MODELS:
            R = dipole.total_diffuse_reflectance(a, 1.4, model=model)
            assert R[0].item() == 0.0 and R[-1].item() == pytest.approx(1.0, abs=1e-12)
            assert torch.all(R[1:] > R[:-1])

    def test_gradcheck(self):
        a = torch.tensor([0.1, 0.6, 0.95], dtype=F64, requires_grad=True)
        eta = torch.tensor(1.33, dtype=F64, requires_grad=True)
        for model in dipole.MODELS:
            assert torch.autograd.gradcheck(
                lambda x, e, m=model: dipole.total_diffuse_reflectance(x, e, model=m), (a, eta))


class TestInverse:
    def test_round_trip_whole_range(self):
        a = torch.cat([torch.linspace(0, 1, 501, dtype=F64),
                       1 - torch.logspace(-12, -1, 50, dtype=F64),
                       torch.logspace(-12, -1, 50, dtype=F64)])
        for eta in (1.0, 1.3, 1.5, 2.0):
            R = dipole.total_diffuse_reflectance(a, eta)
            back = dipole.alpha_prime_from_reflectance(R, eta)
            # compare in R (the map is steep near alpha' = 1) and in alpha'
            assert (dipole.total_diffuse_reflectance(back, eta) - R).abs().max() < 1e-12
            assert (back - a).abs().max() < 1e-10

    def test_monotone(self):
        R = torch.linspace(0, 1, 1001, dtype=F64)
        a = dipole.alpha_prime_from_reflectance(R, 1.3)
        assert torch.all(a[1:] > a[:-1])
        assert a[0].item() == 0.0 and a[-1].item() == 1.0

    def test_implicit_gradient(self):
        R = torch.tensor([0.05, 0.3, 0.8, 0.97], dtype=F64, requires_grad=True)
        eta = torch.tensor([1.3, 1.5, 1.05, 1.4], dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(dipole.alpha_prime_from_reflectance, (R, eta))
        # dalpha/dR = 1 / (dR/dalpha) at the root
        a = dipole.alpha_prime_from_reflectance(R, eta).detach().requires_grad_()
        (dR,) = torch.autograd.grad(dipole.total_diffuse_reflectance(a, eta.detach()).sum(), a)
        (da,) = torch.autograd.grad(dipole.alpha_prime_from_reflectance(R, eta.detach()).sum(), R)
        torch.testing.assert_close(da, 1 / dR)

    def test_edges_finite_gradient(self):
        R = torch.tensor([0.0, 1.0], dtype=F64, requires_grad=True)
        a = dipole.alpha_prime_from_reflectance(R, 1.3)
        (g,) = torch.autograd.grad(a.sum(), R)
        assert torch.isfinite(g).all()

    def test_float32(self):
        R = torch.tensor([0.2, 0.7])
        a = dipole.alpha_prime_from_reflectance(R, 1.3)
        assert a.dtype == torch.float32
        torch.testing.assert_close(dipole.total_diffuse_reflectance(a, 1.3), R)

    def test_errors(self):
        with pytest.raises(ValueError,
                           match=r"alpha_prime_from_reflectance\(\): R must lie in \[0.0, 1.0\]"):
            dipole.alpha_prime_from_reflectance(torch.tensor([1.2]), 1.3)


class TestCoefficientsFromAlbedo:
    def test_round_trip(self):
        albedo = torch.tensor([0.2, 0.5, 0.8, 0.95], dtype=F64)
        mfp = torch.tensor([0.5, 2.0, 5.0, 10.0], dtype=F64)
        sa, sp = dipole.coefficients_from_albedo(albedo, mfp, 1.3)
        st = sa + sp
        torch.testing.assert_close(dipole.total_diffuse_reflectance(sp / st, 1.3), albedo)
        torch.testing.assert_close(1 / torch.sqrt(3 * sa * st), mfp)

    def test_gradcheck(self):
        albedo = torch.tensor([0.3, 0.9], dtype=F64, requires_grad=True)
        mfp = torch.tensor([1.0, 4.0], dtype=F64, requires_grad=True)
        eta = torch.tensor(1.3, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(dipole.coefficients_from_albedo, (albedo, mfp, eta))

    def test_float32_near_albedo_one(self):
        sa, sp = dipole.coefficients_from_albedo(torch.tensor([0.9999, 0.99999]),
                                                 torch.tensor(5.0), 1.3)
        assert sa.dtype == torch.float32 and torch.isfinite(sa).all() and torch.isfinite(sp).all()
        ref_sa, ref_sp = dipole.coefficients_from_albedo(
            torch.tensor([0.9999, 0.99999]).double(), torch.tensor(5.0, dtype=F64), 1.3)
        torch.testing.assert_close(sa.double(), ref_sa, rtol=1e-6, atol=0)
        torch.testing.assert_close(sp.double(), ref_sp, rtol=1e-6, atol=0)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"coefficients_from_albedo\(\): albedo must be < 1"):
            dipole.coefficients_from_albedo(1.0, 1.0, 1.3)
        with pytest.raises(ValueError, match=r"coefficients_from_albedo\(\): mfp must be > 0"):
            dipole.coefficients_from_albedo(0.5, 0.0, 1.3)


class TestModules:
    @pytest.mark.parametrize("cls,fn", [(dipole.DipoleRd, dipole.dipole_rd),
                                        (dipole.BetterDipoleRd, dipole.better_dipole_rd)])
    def test_module_equals_functional(self, cls, fn):
        sa = torch.tensor([0.0021, 0.0041, 0.0071])
        sp = torch.tensor([2.19, 2.62, 3.00])
        m = cls(sa, sp, 1.5)
        r = torch.rand(4, 6) * 5
        out = m(r)
        assert out.shape == (4, 6, 3)
        torch.testing.assert_close(out, fn(r[..., None], sa, sp, 1.5))
        text = repr(m)
        assert "mm^-1" in text and "0.0021" in text and "2.19" in text

    def test_gradcheck_parameters(self):
        m = dipole.DipoleRd(torch.tensor([0.01, 0.1], dtype=F64),
                            torch.tensor([1.0, 2.0], dtype=F64), torch.tensor(1.3, dtype=F64))
        r = torch.tensor([0.1, 1.0, 3.0], dtype=F64)

        for cls in (dipole.DipoleRd, dipole.BetterDipoleRd):
            mod = cls(torch.tensor([0.01, 0.1], dtype=F64), torch.tensor([1.0, 2.0], dtype=F64),
                      torch.tensor(1.3, dtype=F64))
            names = [k for k, _ in mod.named_parameters()]

            def f(*params, mod=mod, names=names):
                return torch.func.functional_call(mod, dict(zip(names, params, strict=True)),
                                                  (r,))

            assert torch.autograd.gradcheck(f, [p.detach().clone().requires_grad_()
                                                for p in mod.parameters()])
        m(r).sum().backward()
        assert all(p.grad is not None for p in m.parameters())

    def test_zero_absorption_start_can_learn(self):
        # Spectralon (sigma_a = 0) starts at the physical floor, from where Adam can move it
        m = dipole.DipoleRd(torch.tensor([0.0]), torch.tensor([1.5]), 1.3, learn_eta=False)
        assert m.sigma_a.item() == pytest.approx(dipole.SIGMA_A_FLOOR)
        r = torch.linspace(0.2, 10, 50)
        target = dipole.dipole_rd(r, 0.01, 1.5, 1.3)
        opt = torch.optim.Adam([m.log_sigma_a], lr=0.1)
        for _ in range(300):
            opt.zero_grad()
            loss = ((m(r)[:, 0].log() - target.log()) ** 2).mean()
            loss.backward()
            opt.step()
        assert m.sigma_a.item() == pytest.approx(0.01, rel=0.05)

    def test_fit_recovers_parameters(self):
        # a module is a learnable profile: recover sigma_a, sigma_s' from a clean profile
        r = torch.linspace(0.2, 10, 60, dtype=F64)
        target = dipole.dipole_rd(r, 0.02, 1.5, 1.3)
        m = dipole.DipoleRd(torch.tensor([0.05], dtype=F64), torch.tensor([1.0], dtype=F64),
                            torch.tensor(1.3, dtype=F64), learn_eta=False)
        opt = torch.optim.LBFGS(m.parameters(), max_iter=200, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = ((m(r)[:, 0].log() - target.log()) ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        assert m.sigma_a.item() == pytest.approx(0.02, rel=1e-5)
        assert m.sigma_s_prime.item() == pytest.approx(1.5, rel=1e-5)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"DipoleRd\(\): sigma_s_prime must be > 0"):
            dipole.DipoleRd(torch.tensor([0.1]), torch.tensor([0.0]), 1.3)

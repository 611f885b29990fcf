"""Tests for torchsss.model.prior: the footprint rule against quadrature, the prior's
maps, radial correction and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from model_fixtures import DT, default_dtype, naive_radial, rd

from torchsss.model import PhysicalPrior, footprint_rd
from torchsss.physics import dipole


class TestFootprint:
    def test_one_sample_is_the_centre_value(self):
        d = torch.tensor([0.0, 0.3, 2.0], dtype=DT)
        got = footprint_rd(d, 0.5, 1.0, 0.0, 0.01, 1.5, 1.4, samples=1, profile="dipole")
        assert torch.allclose(got, dipole.dipole_rd(d, 0.01, 1.5, 1.4), rtol=1e-14)

    @pytest.mark.parametrize("profile", ["dipole", "robin"])
    @pytest.mark.parametrize("d, cphi, sphi, h", [(0.0, 1.0, 0.0, 0.5), (0.0, 1.0, 0.0, 1.0),
                                                  (0.5, 1.0, 0.0, 0.5),
                                                  (0.7071, 0.7071, 0.7071, 0.5)])
    def test_converges_to_the_footprint_integral(self, profile, d, cphi, sphi, h):
        """Against brute-force adaptive quadrature of the profile's own reference over the
        square (the dipole's closed form; the Robin profile's Hankel integral, tabulated in
        r for the quadrature by a dense spline)."""
        from scipy.integrate import dblquad
        from scipy.interpolate import CubicSpline

        from torchsss.physics.optics import boundary_factor_A
        from torchsss.physics.robin import robin_halfspace_exitance

        sa, ssp, eta = 0.01, 1.5, 1.4
        if profile == "dipole":
            def ref_rd(r):
                return rd(r, sa, ssp, eta)
        else:
            A = float(boundary_factor_A(torch.tensor(eta, dtype=DT)))
            rr = np.linspace(0.0, 2.5, 400)
            spline = CubicSpline(rr, robin_halfspace_exitance(rr, sa, ssp, A))

            def ref_rd(r):
                return float(spline(r))

        def f(b, a):  # the source square, shifted by d along (cphi, sphi)
            return ref_rd(math.hypot(d * cphi + a * h, d * sphi + b * h))

        ref = dblquad(f, -0.5, 0.5, -0.5, 0.5, epsabs=1e-12)[0]
        tol = 2e-3 if profile == "dipole" else 8e-3  # the Robin table is good to 0.7 %
        got = float(footprint_rd(torch.tensor(d, dtype=DT), h, cphi, sphi, sa, ssp, eta,
                                 samples=12, profile=profile))
        assert got == pytest.approx(ref, rel=tol)
        default = float(footprint_rd(torch.tensor(d, dtype=DT), h, cphi, sphi, sa, ssp, eta,
                                     profile=profile))
        assert default == pytest.approx(ref, rel=tol + 5e-3)

    def test_bad_samples(self):
        with pytest.raises(ValueError, match=r"footprint_rd\(\): samples must be >= 1"):
            footprint_rd(torch.tensor(0.1), 0.5, 1.0, 0.0, 0.01, 1.5, 1.4, samples=0)

    def test_bad_profile(self):
        with pytest.raises(ValueError, match=r"profile_rd\(\): profile must be one of"):
            footprint_rd(torch.tensor(0.1), 0.5, 1.0, 0.0, 0.01, 1.5, 1.4, profile="gauss")
        with pytest.raises(ValueError, match=r"PhysicalPrior\(\): profile must be one of"):
            PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0, profile="x")


class TestPhysicalPrior:
    def test_maps_and_eta(self):
        p = PhysicalPrior(torch.tensor([0.01, 0.02]), torch.tensor([1.0, 2.0]), 1.4, 5, 1.0)
        assert p.sigma_a().shape == (2, 5)
        assert torch.allclose(p.sigma_a()[:, 3], torch.tensor([0.01, 0.02]))
        assert float(p.eta().detach()) == pytest.approx(1.4)
        h = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0,
                          homogeneous=True)
        assert h.log_sigma_a.shape == (1, 1) and h.sigma_s_prime().shape == (1, 5)

    def test_radial_is_piecewise_linear_and_zero_at_init(self):
        p = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0,
                          radial_scale_mm=0.5, radial_max_mm=10.0, radial_knots=6,
                          radial_energy="free").to(DT)
        d = torch.linspace(0, 12, 37, dtype=DT)
        assert torch.equal(p.radial_log(d), torch.zeros(1, 37, dtype=DT))
        with torch.no_grad():
            p.radial.normal_()
        ref = naive_radial(p, d.numpy(), 0)
        assert np.allclose(p.radial_log(d)[0].detach().numpy(), ref, atol=1e-12)
        ch = torch.zeros(37, dtype=torch.long)
        assert torch.allclose(p.radial_log(d, ch), p.radial_log(d)[0])

    def test_preserved_radial_energy_is_the_closed_form_total(self):
        """``radial_energy = "preserve"``: whatever the correction, ``int 2 pi r R_d e^g dr``
        (a 200k-point trapezoid here) stays the dipole's closed-form total diffuse reflectance
        (Jensen et al. 2001) of the maps' geometric mean, while ``"free"`` changes it; the
        applied correction differs from the raw one by a constant per channel."""
        sa, ss, eta = torch.tensor([0.01, 0.05]), torch.tensor([1.0, 2.0]), 1.4
        g = torch.Generator().manual_seed(4)
        ps = {e: PhysicalPrior(sa, ss, eta, 3, 1.0, radial_scale_mm=0.5, radial_max_mm=200.0,
                               radial_knots=12, profile="dipole", radial_energy=e).to(DT)
              for e in ("preserve", "free")}
        knots = 0.5 * torch.randn(2, 12, generator=g, dtype=DT)
        r = torch.linspace(0.0, 200.0, 200_001, dtype=DT)
        rd_r = dipole.dipole_rd(r, sa.to(DT)[:, None], ss.to(DT)[:, None], eta)
        alpha = (ss / (sa + ss)).to(DT)
        closed = dipole.total_diffuse_reflectance(alpha, eta)
        for e, p in ps.items():
            with torch.no_grad():
                p.radial.copy_(knots)
            f = 2 * math.pi * r * rd_r * p.radial_log(r).exp()
            total = torch.trapezoid(f.detach(), r, dim=1)
            if e == "preserve":
                torch.testing.assert_close(total, closed, rtol=2e-3, atol=0.0)
            else:
                assert float((total / closed - 1).abs().min()) > 0.05
        diff = ps["preserve"].radial_log(r[:50]) - ps["free"].radial_log(r[:50])
        torch.testing.assert_close(diff, diff[:, :1].expand_as(diff), rtol=0, atol=1e-12)
        # a texel map: the offset follows the maps' geometric mean
        pm = PhysicalPrior(torch.tensor([[0.005, 0.02]]), torch.tensor([[1.0, 4.0]]), eta, 2, 1.0,
                           radial_knots=12, profile="dipole").to(DT)
        ph = PhysicalPrior(torch.tensor([0.01]), torch.tensor([2.0]), eta, 2, 1.0,
                           radial_knots=12, profile="dipole").to(DT)
        with torch.no_grad():
            pm.radial.copy_(knots[:1])
            ph.radial.copy_(knots[:1])
        torch.testing.assert_close(pm.radial_offset(), ph.radial_offset(), rtol=1e-12, atol=0)

    def test_preserved_radial_gradcheck(self):
        p = PhysicalPrior(torch.tensor([[0.01, 0.03]]), torch.tensor([[1.0, 1.5]]), 1.4, 2, 1.0,
                          radial_scale_mm=0.5, radial_max_mm=20.0, radial_knots=5,
                          profile="dipole").to(DT)
        d = torch.tensor([0.0, 0.3, 2.0, 7.5, 30.0], dtype=DT)
        ch = torch.zeros(5, dtype=torch.long)
        with torch.no_grad():
            p.radial.copy_(0.3 * torch.randn(1, 5, dtype=DT,
                                             generator=torch.Generator().manual_seed(2)))
        # gradcheck perturbs its inputs in place: pass the parameters the prior reads
        assert torch.autograd.gradcheck(lambda k, la: p.radial_log(d, ch),
                                        (p.radial, p.log_sigma_a))
        assert torch.autograd.gradcheck(lambda k, ls: p.radial_log(d), (p.radial,
                                                                        p.log_sigma_s_prime))

    def test_medium_average_gradcheck_and_rows(self):
        """The medium average ``log(B exp(m))``: rows of ``B`` sum to 1, constants stay, and its
        gradient in the log maps passes gradcheck (float64)."""
        g = torch.Generator().manual_seed(4)
        pos = torch.rand(30, 3, generator=g, dtype=DT) * 3.0
        with default_dtype(DT):
            p = PhysicalPrior(torch.full((2, 30), 0.02), torch.full((2, 30), 1.0), 1.4, 30, 1.0,
                              medium_mm=0.8, positions=pos, areas=torch.rand(30, dtype=DT) + 0.5)
        B = p.medium_op.to_dense()
        torch.testing.assert_close(B.sum(1), torch.ones(30, dtype=DT), rtol=1e-12, atol=0)
        assert (B > 0).sum() < 30 * 30  # cut at 3 widths: a sparse operator
        torch.testing.assert_close(p.medium_log_params()[0], p.log_sigma_a, rtol=1e-12, atol=0)
        with torch.no_grad():
            p.log_sigma_a.copy_(torch.randn(2, 30, generator=g, dtype=DT) - 3.0)
        assert torch.autograd.gradcheck(lambda la: p.medium_log_params()[0], (p.log_sigma_a,))

    def test_medium_errors(self):
        args = (torch.tensor([0.1]), torch.tensor([1.0]), 1.3, 5, 1.0)
        with pytest.raises(ValueError, match=r"medium_mm must be >= 0; got -1"):
            PhysicalPrior(*args, medium_mm=-1.0, positions=torch.zeros(5, 3))
        with pytest.raises(ValueError, match=r"medium_mm > 0 needs the texel positions"):
            PhysicalPrior(*args, medium_mm=1.0)
        # homogeneous: nothing to average, no operator
        assert PhysicalPrior(*args, homogeneous=True, medium_mm=1.0).medium_op is None

    def test_radial_energy_choice(self):
        with pytest.raises(ValueError, match=r"radial_energy must be one of \['preserve', "
                                             r"'free'\]; got 'keep'"):
            PhysicalPrior(torch.tensor([0.1]), torch.tensor([1.0]), 1.3, 5, 1.0,
                          radial_energy="keep")

    @pytest.mark.parametrize("kw, msg", [
        ({"sigma_a": torch.tensor([-0.1])}, r"PhysicalPrior\(\): sigma_a must be > 0"),
        ({"eta": 0.9}, r"PhysicalPrior\(\): eta must be > 1; got 0.9"),
        ({"split_radius_mm": 0.0}, r"PhysicalPrior\(\): split_radius_mm must be > 0"),
        ({"sigma_a": torch.ones(1, 4)}, r"share a \(C,\) or \(C, N\) shape"),
    ])
    def test_errors(self, kw, msg):
        args = {"sigma_a": torch.tensor([0.1]), "sigma_s_prime": torch.tensor([1.0]), "eta": 1.3,
                "n_texels": 5, "split_radius_mm": 1.0}
        args.update(kw)
        with pytest.raises(ValueError, match=msg):
            PhysicalPrior(**args)


class TestProfileDispatch:
    def test_the_prior_evaluates_its_profile(self):
        from torchsss.physics.robin import robin_rd

        r = torch.tensor([0.0, 0.7, 3.0], dtype=DT)
        for profile, ref in (("robin", robin_rd), ("dipole", dipole.dipole_rd)):
            p = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0,
                              profile=profile).to(DT)
            assert p.profile == profile
            assert torch.allclose(p.rd(r, 0.02, 1.3), ref(r, 0.02, 1.3, p.eta()), rtol=1e-12)
            got = p.footprint_rd(r, 0.5, 1.0, 0.0, 0.02, 1.3, samples=4)
            want = footprint_rd(r, 0.5, 1.0, 0.0, 0.02, 1.3, p.eta(), 4, profile)
            assert torch.allclose(got, want, rtol=1e-12)

    def test_robin_is_the_default(self):
        p = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0)
        assert p.profile == "robin" and "profile=robin" in repr(p)

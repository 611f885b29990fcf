"""Tests for torchsss.model.prior: the footprint rule against quadrature, the prior's
maps, radial correction and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from model_fixtures import DT, naive_radial, rd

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
        with pytest.raises(ValueError, match=r"profile_rd\(\): name must be one of"):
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
                          radial_scale_mm=0.5, radial_max_mm=10.0, radial_knots=6).to(DT)
        d = torch.linspace(0, 12, 37, dtype=DT)
        assert torch.equal(p.radial_log(d), torch.zeros(1, 37, dtype=DT))
        with torch.no_grad():
            p.radial.normal_()
        ref = naive_radial(p, d.numpy(), 0)
        assert np.allclose(p.radial_log(d)[0].detach().numpy(), ref, atol=1e-12)
        ch = torch.zeros(37, dtype=torch.long)
        assert torch.allclose(p.radial_log(d, ch), p.radial_log(d)[0])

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

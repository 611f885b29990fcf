"""Tests for torchsss.physics.robin and .profiles: the tabulated Robin profile against the Hankel
integral it tabulates (an independent quadrature), its closed-form total, the documented facts
about the dipole's error, gradients, dtypes and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchsss.physics import dipole, optics, profiles, robin

DT = torch.float64


def _A(eta):
    return float(optics.boundary_factor_A(torch.tensor(eta, dtype=DT)))


class TestRobinRd:
    @pytest.mark.parametrize("sa, ssp, eta", [(0.0021, 2.19, 1.3), (0.01, 1.5, 1.4),
                                               (0.05, 0.8, 1.4), (0.3, 1.0, 1.55),
                                               (0.002, 5.0, 1.1)])
    def test_matches_the_hankel_integral(self, sa, ssp, eta):
        # radii chosen between table knots; the reference is fresh quadrature of eq. (1)
        r = np.array([0.0, 0.037, 0.31, 0.77, 1.9, 4.3, 9.7])
        ref = robin.robin_halfspace_exitance(r, sa, ssp, _A(eta))
        got = robin.robin_rd(torch.tensor(r, dtype=DT), sa, ssp, eta).numpy()
        keep = ref > 1e-8 * ref[0]
        np.testing.assert_allclose(got[keep], ref[keep], rtol=7e-3)

    def test_total_is_the_closed_form(self):
        # int R(r) 2 pi r dr = e^{-sigma_tr z0} / (1 + 2 A D sigma_tr)
        sa, ssp, eta = 0.01, 1.5, 1.4
        x, w = np.polynomial.legendre.leggauss(400)
        r = 0.5 * (x + 1) * 60.0
        wr = 0.5 * w * 60.0
        got = float((robin.robin_rd(torch.tensor(r, dtype=DT), sa, ssp, eta).numpy()
                     * 2 * np.pi * r * wr).sum())
        assert got == pytest.approx(robin.robin_halfspace_total(sa, ssp, _A(eta)), rel=3e-3)

    def test_the_dipole_is_2x_high_at_the_source_and_low_at_2mm(self):
        # DESIGN.md, measured facts: sigma_a 0.01, sigma_s' 1.5 /mm, eta 1.4
        r = torch.tensor([0.0, 2.0], dtype=DT)
        ratio = dipole.dipole_rd(r, 0.01, 1.5, 1.4) / robin.robin_rd(r, 0.01, 1.5, 1.4)
        assert 1.8 < float(ratio[0]) < 2.2
        assert float(ratio[1]) == pytest.approx(0.78, abs=0.03)

    def test_gradcheck(self):
        r = torch.tensor([0.13, 0.9, 3.3], dtype=DT, requires_grad=True)
        sa = torch.tensor([0.011, 0.05, 0.0031], dtype=DT, requires_grad=True)
        ssp = torch.tensor([1.37, 0.83, 2.1], dtype=DT, requires_grad=True)
        eta = torch.tensor(1.37, dtype=DT, requires_grad=True)
        assert torch.autograd.gradcheck(robin.robin_rd, (r, sa, ssp, eta), eps=1e-7, atol=1e-8,
                                        rtol=1e-4)

    def test_keeps_dtype_and_broadcasts(self):
        r = torch.linspace(0, 3, 7, dtype=torch.float32)[:, None]
        out = robin.robin_rd(r, torch.tensor([0.01, 0.02]), torch.tensor([1.0, 2.0]), 1.4)
        assert out.dtype == torch.float32 and out.shape == (7, 2)
        assert torch.isfinite(out).all() and (out > 0).all()

    def test_several_eta_values_at_once(self):
        r = torch.tensor([0.0, 0.4, 2.0], dtype=DT)
        eta = torch.tensor([1.3, 1.4, 1.3], dtype=DT)
        both = robin.robin_rd(r, 0.01, 1.5, eta)
        for i in range(3):
            one = robin.robin_rd(r[i:i + 1], 0.01, 1.5, float(eta[i]))
            assert float(both[i]) == pytest.approx(float(one[0]), rel=1e-12)

    def test_bad_coefficients_name_the_problem(self):
        with pytest.raises(ValueError, match="sigma_s_prime"):
            robin.robin_rd(torch.tensor([1.0]), 0.01, -1.0, 1.4)


class TestProfiles:
    def test_one_interface(self):
        r = torch.tensor([0.5, 1.0], dtype=DT)
        for name in profiles.PROFILES:
            out = profiles.profile_rd(name)(r, 0.01, 1.5, 1.4)
            assert out.shape == (2,) and (out > 0).all()
        assert profiles.profile_rd("dipole") is dipole.dipole_rd

    def test_unknown_profile(self):
        with pytest.raises(ValueError, match=r"profile_rd\(\): profile must be one of"):
            profiles.profile_rd("jensen")

"""Tests for physics.mc_profile: the Monte Carlo profile table (issue 12, the ``mc`` profile).

References from outside the code under test: scipy's multilinear interpolator on the shipped
table, the similarity law of transport, fresh ordinary (absorbing) Monte Carlo runs of media
between the table's nodes, and gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from torchsss._checks import TorchSSSValueError
from torchsss.physics import mc_profile
from torchsss.physics.mc_profile import mc_log_ratio, mc_rd, mc_table
from torchsss.physics.profile_fit import mc_rd_annulus, robin_rd_annulus

f64 = torch.float64


def test_interpolation_against_scipy():
    T = {k: v.numpy() for k, v in mc_table().items()}
    ref = RegularGridInterpolator((T["g"], T["eta"], T["s"], T["u"]), T["q"], method="linear")
    rng = np.random.default_rng(0)
    n = 400
    pts = np.stack([rng.uniform(T["g"][0], T["g"][-1], n),
                    rng.uniform(T["eta"][0], T["eta"][-1], n),
                    rng.uniform(T["s"][0], T["s"][-1], n), rng.uniform(0.0, T["u"][-1], n)], -1)
    rho = float(T["rho_scale"]) * np.expm1(pts[:, 3])
    got = mc_log_ratio(torch.as_tensor(rho), torch.as_tensor(pts[:, 2]), torch.as_tensor(pts[:, 0]),
                       torch.as_tensor(pts[:, 1])).numpy()
    np.testing.assert_allclose(got, ref(pts), rtol=0, atol=1e-10)


def test_one_medium_path_against_scipy():
    # one (g, eta) for all points (the model's case) takes a sliced grid_sample path
    T = {k: v.numpy() for k, v in mc_table().items()}
    ref = RegularGridInterpolator((T["g"], T["eta"], T["s"], T["u"]), T["q"], method="linear")
    rng = np.random.default_rng(1)
    s = rng.uniform(T["s"][0], T["s"][-1], 300)
    u = rng.uniform(0.0, T["u"][-1], 300)
    rho = float(T["rho_scale"]) * np.expm1(u)
    for g, eta in ((0.37, 1.21), (0.9, 1.0), (0.05, 1.52)):
        got = mc_log_ratio(torch.as_tensor(rho), torch.as_tensor(s), torch.tensor(g, dtype=f64),
                           torch.tensor(eta, dtype=f64)).numpy()
        pts = np.stack([np.full_like(s, g), np.full_like(s, eta), s, u], -1)
        np.testing.assert_allclose(got, ref(pts), rtol=0, atol=1e-10)


def test_border_values_are_held():
    T = mc_table()
    rho = torch.tensor([0.3, 1e4])
    s = torch.tensor(0.2, dtype=f64)
    # beyond g = 0.9, eta = 1.6 and the rho axis: the border's values
    a = mc_log_ratio(rho.to(f64), s, torch.tensor(0.97, dtype=f64), torch.tensor(1.8, dtype=f64))
    b = mc_log_ratio(rho.to(f64), s, T["g"][-1], T["eta"][-1])
    torch.testing.assert_close(a, b)
    far = mc_log_ratio(torch.tensor([float(mc_profile.RHO_MAX), 1e5], dtype=f64), s,
                       torch.tensor(0.5, dtype=f64), torch.tensor(1.3, dtype=f64))
    assert float(far[0]) == pytest.approx(float(far[1]), abs=1e-12)


def test_similarity_law():
    # transport in a half-space: R(r; k sigma_a, k sigma_s') = k^2 R(k r; sigma_a, sigma_s')
    r = torch.linspace(0.0, 6.0, 25, dtype=f64)
    base = mc_rd(r, 0.03, 1.1, 1.4, 0.7)
    for k in (0.5, 3.0):
        torch.testing.assert_close(mc_rd(r / k, 0.03 * k, 1.1 * k, 1.4, 0.7), k * k * base,
                                   rtol=1e-10, atol=0)


def test_gradcheck():
    r = torch.tensor([0.05, 0.7, 2.3, 6.0], dtype=f64, requires_grad=True)
    sa = torch.tensor(0.031, dtype=f64, requires_grad=True)
    sp = torch.tensor(1.17, dtype=f64, requires_grad=True)
    eta = torch.tensor(1.37, dtype=f64, requires_grad=True)
    g = torch.tensor(0.53, dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda *a: mc_rd(*a), (r, sa, sp, eta, g))


def test_missing_run_is_named(tmp_path):
    with pytest.raises(TorchSSSValueError, match=r"no white run for g = 0.0, eta = 1.0 among 0"):
        mc_profile.build_mc_table([])


# fresh ordinary Monte Carlo runs (implicit capture and roulette, not the white runs that made
# the table) of media between the table's nodes; sigma_s' = 1 /mm
CASES = [(0.37, 1.38, 0.985), (0.65, 1.22, 0.96)]


@pytest.mark.parametrize("g,eta,alpha_prime", CASES)
def test_against_fresh_monte_carlo(g, eta, alpha_prime):
    from torchsss.physics.montecarlo import simulate_halfspace

    sa = 1.0 / alpha_prime - 1.0
    edges = np.concatenate([[0.0], np.geomspace(0.05, 8.0, 24)])
    res = simulate_halfspace(sa, 1.0 / (1.0 - g), g, eta, 40_000, r_edges=edges, seed=21,
                             compile=False)
    lo, hi = torch.as_tensor(edges[:-1]), torch.as_tensor(edges[1:])
    args = (torch.tensor(sa), torch.tensor(1.0), torch.tensor(eta))
    m = mc_rd_annulus(lo, hi, *args, torch.tensor(g)).numpy()
    rob = robin_rd_annulus(lo, hi, *args).numpy()
    # within the run's noise and the table's accuracy (scripts/make_mc_table.py --check: a few
    # per cent between the nodes): |m - MC| <= 4 sigma + 4 %
    tol = 4.0 * res.Rd_stderr + 0.04 * res.Rd
    assert np.all(np.abs(m - res.Rd) <= tol), (m / res.Rd - 1.0)
    # where diffusion is far off (the innermost annuli, those measured to 5 %), the table is not
    near = (edges[1:] <= 0.5) & (res.Rd_stderr < 0.05 * res.Rd)
    assert near.sum() >= 2
    assert np.abs(rob[near] / res.Rd[near] - 1.0).max() > 0.3
    assert np.abs(m[near] / res.Rd[near] - 1.0).max() < 0.12


def test_profile_names():
    from torchsss.physics.profiles import MC_DEFAULT_G, parse_profile, profile_rd

    r = torch.linspace(0.0, 4.0, 9, dtype=f64)
    args = (r, torch.tensor(0.02, dtype=f64), torch.tensor(1.3, dtype=f64),
            torch.tensor(1.45, dtype=f64))
    torch.testing.assert_close(profile_rd("mc:0.5")(*args), mc_rd(*args, 0.5))
    torch.testing.assert_close(profile_rd("mc")(*args), mc_rd(*args, MC_DEFAULT_G))
    assert parse_profile("robin") == ("robin", None)
    for bad in ("mc:0.95", "mc:x", "monte-carlo"):
        with pytest.raises(TorchSSSValueError, match=r"profile"):
            parse_profile(bad)


def test_auto_profile_follows_the_data():
    from torchsss.fit import load_config
    from torchsss.fit.config import FitConfigError
    from torchsss.fit.loop import resolve_profile

    assert load_config().model.profile == "auto"
    assert resolve_profile("auto", "measured") == "mc"
    assert resolve_profile("auto", "diffusion") == "robin"
    assert resolve_profile("auto", None) == "robin"  # a dataset that does not say
    assert resolve_profile("dipole", "measured") == "dipole"
    assert load_config(overrides={"model": {"profile": "mc:0.9"}}).model.profile == "mc:0.9"
    with pytest.raises(FitConfigError, match=r"model.profile must be 'auto', one of .*got 'mc:1'"):
        load_config(overrides={"model": {"profile": "mc:1"}})


def test_prior_with_the_mc_profile():
    from torchsss.model.prior import PhysicalPrior

    p = PhysicalPrior(torch.tensor([0.02]), torch.tensor([1.3]), 1.45, 4, 2.0, profile="mc:0.7")
    r = torch.tensor([0.1, 1.0, 3.0])
    sa, sp = torch.tensor(0.02), torch.tensor(1.3)
    torch.testing.assert_close(p.rd(r, sa, sp), mc_rd(r, sa, sp, p.eta(), 0.7))

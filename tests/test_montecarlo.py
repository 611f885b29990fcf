"""Tests for physics.montecarlo: published and exact transport references, compared by z-tests
on the tally's own standard error (|z| < 4), energy balance, tallies' bookkeeping, errors."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.physics import montecarlo as mc
from torchsss.physics.optics import fresnel_reflectance

Z_MAX = 4.0


def zscore(value: float, ref: float, *stderrs: float) -> float:
    return (value - ref) / math.sqrt(sum(s * s for s in stderrs))


@functools.cache
def _h_nodes(omega: float, n: int = 200):
    x, wq = np.polynomial.legendre.leggauss(n)
    x, wq = 0.5 * (x + 1.0), 0.5 * wq
    kern = wq * x / (x[:, None] + x[None, :])
    H = np.ones(n)
    for _ in range(20000):
        H_new = 1.0 / (math.sqrt(1.0 - omega) + 0.5 * omega * kern @ H)
        if np.max(np.abs(H_new - H)) < 1e-14:
            break
        H = H_new
    return x, wq, H_new


def h_function(omega: float, mu: float) -> float:
    """Chandrasekhar's H(mu) for isotropic scattering (characteristic function omega / 2).

    Independent of the code under test: fixed-point iteration of
    1/H(mu) = sqrt(1 - omega) + (omega/2) int_0^1 mu' H(mu') / (mu + mu') dmu'
    on a 200-node Gauss-Legendre grid (Chandrasekhar 1960, Radiative Transfer, ch. V), then the
    same equation evaluated at ``mu``.
    """
    x, wq, H = _h_nodes(float(omega))
    return float(1.0 / (math.sqrt(1.0 - omega) + 0.5 * omega * np.sum(wq * x * H / (mu + x))))


def exact_reflectance(omega: float, mu0: float) -> float:
    # index-matched isotropic half-space, collimated at mu0: R = 1 - H(mu0) sqrt(1 - omega)
    return 1.0 - h_function(omega, mu0) * math.sqrt(1.0 - omega)


class TestHFunctionReference:
    def test_against_table(self):
        # PHYSICS.md 5.1 (two independent methods there): H(1) and H(0.5)
        assert h_function(0.9, 1.0) == pytest.approx(1.8500985, abs=2e-7)
        assert h_function(0.5, 0.5) == pytest.approx(1.1877351, abs=2e-7)
        assert h_function(0.99, 1.0) == pytest.approx(2.4727928, abs=2e-6)

    def test_zeroth_moment(self):
        # int_0^1 H dmu = 2 (1 - sqrt(1 - omega)) / omega
        omega = 0.8
        x, wq, H = _h_nodes(omega)
        assert float(np.sum(wq * H)) == pytest.approx(2 * (1 - math.sqrt(1 - omega)) / omega,
                                                      rel=1e-9)


class TestSimulateHalfspace:
    @pytest.mark.parametrize("omega,photons", [(0.5, 200_000), (0.9, 200_000), (0.99, 50_000)])
    def test_h_function_normal(self, omega, photons):
        r = mc.simulate_halfspace(1.0 - omega, omega, 0.0, 1.0, photons, seed=11)
        ref = exact_reflectance(omega, 1.0)
        assert abs(zscore(r.R_total, ref, r.R_total_stderr)) < Z_MAX
        assert r.R_specular == 0.0 and r.T_total == 0.0
        # single scattering at normal incidence, exact: (omega/2)(1 - ln 2)
        ss = 0.5 * omega * (1.0 - math.log(2.0))
        assert abs(zscore(r.R_single, ss, r.R_single_stderr)) < Z_MAX

    def test_h_function_oblique(self):
        # theta = 60 deg, eta = 1 (no refraction): R(mu0 = 0.5) = 1 - H(0.5) sqrt(1 - omega)
        omega = 0.9
        r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 60_000, theta=math.pi / 3, seed=12)
        assert abs(zscore(r.R_total, exact_reflectance(omega, 0.5), r.R_total_stderr)) < Z_MAX

    def test_giovanelli_n15(self):
        # mu_a = 10, mu_s = 90 per cm, g = 0, n = 1.5: Rd = 0.2600 incl. specular 0.04
        # (Giovanelli 1955, via the MCML 2.0 manual sec. 10.1.2); per mm: 1 and 9.
        r = mc.simulate_halfspace(1.0, 9.0, 0.0, 1.5, 200_000, seed=13)
        assert r.R_specular == pytest.approx(0.04, abs=1e-12)
        per_incident = r.R_specular + (1.0 - r.R_specular) * r.R_total
        se = (1.0 - r.R_specular) * r.R_total_stderr
        # the reference is given to 4 digits: its rounding (0.5e-4) enters as an error too
        assert abs(zscore(per_incident, 0.2600, se, 0.5e-4)) < Z_MAX

    def test_energy_balance(self):
        r = mc.simulate_halfspace(0.2, 1.8, 0.5, 1.4, 30_000, seed=14, dtype=torch.float64)
        assert r.energy_balance == pytest.approx(1.0, abs=1e-12)
        # roulette's net weight is zero in expectation
        assert abs(zscore(r.roulette, 0.0, r.roulette_stderr)) < Z_MAX
        assert abs(zscore(r.R_total + r.absorbed, 1.0, r.roulette_stderr)) < Z_MAX

    def test_profile_bookkeeping(self):
        # annulus averages times areas add up to R_total minus what escaped beyond the last edge
        edges = np.concatenate([[0.0], np.geomspace(0.01, 30.0, 40)])
        r = mc.simulate_halfspace(0.05, 0.95, 0.0, 1.3, 20_000, seed=15, r_edges=edges)
        area = np.pi * np.diff(edges**2)
        inside = float(np.sum(r.Rd * area))
        assert 0.0 <= r.R_total - inside < 2e-3
        assert r.Rd.shape == r.Rd_stderr.shape == (40,)
        assert np.all(r.Rd_stderr[r.Rd > 0] > 0)
        assert np.all(r.Rd_single <= r.Rd + 1e-15)
        # a truncated edge list still counts every escape in R_total
        r2 = mc.simulate_halfspace(0.05, 0.95, 0.0, 1.3, 20_000, seed=15, r_edges=[0.0, 0.5])
        assert r2.R_total == pytest.approx(r.R_total, rel=1e-12)
        assert r2.Rd[0] * np.pi * 0.25 < r2.R_total

    def test_oblique_grid(self):
        xe = np.linspace(-15.0, 15.0, 31)
        r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.4, 20_000, theta=math.radians(60), seed=16,
                                  xy_edges=xe)
        assert r.exitance.shape == r.exitance_stderr.shape == (30, 30)
        cell = np.diff(xe)[:, None] * np.diff(xe)[None, :]
        inside = float(np.sum(r.exitance * cell))
        assert 0.0 <= r.R_total - inside < 1e-3
        # the beam heads towards +x: the exitance's centroid is shifted that way, not in y
        xc = 0.5 * (xe[1:] + xe[:-1])
        mx = float(np.sum(r.exitance * cell * xc[:, None]) / inside)
        my = float(np.sum(r.exitance * cell * xc[None, :]) / inside)
        assert mx > 0.05 and abs(my) < 0.05
        assert r.R_specular == pytest.approx(mc.specular_reflectance(math.radians(60), 1.4))

    def test_reproducible(self):
        a = mc.simulate_halfspace(0.1, 0.9, 0.9, 1.4, 5_000, seed=3)
        b = mc.simulate_halfspace(0.1, 0.9, 0.9, 1.4, 5_000, seed=3)
        c = mc.simulate_halfspace(0.1, 0.9, 0.9, 1.4, 5_000, seed=4)
        assert a.R_total == b.R_total and np.array_equal(a.Rd, b.Rd)
        assert a.R_total != c.R_total

    def test_pool_and_dtype_agree(self):
        # a small pool (many launches per slot, compaction) and float64 state give the same
        # physics as the float32 default: compare two independent runs by their combined
        # standard error
        a = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.3, 30_000, seed=5)
        b = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.3, 30_000, seed=6, pool_size=512,
                                  dtype=torch.float64)
        assert abs(zscore(a.R_total, b.R_total, a.R_total_stderr, b.R_total_stderr)) < Z_MAX
        assert b.energy_balance == pytest.approx(1.0, abs=1e-12)

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"simulate_halfspace\(\): sigma_a must be "
                                                     r">= 0.0; got -1"):
            mc.simulate_halfspace(-1, 1, 0, 1.3, 100)
        with pytest.raises(TorchSSSValueError, match=r"g must be < 1.0; got 1"):
            mc.simulate_halfspace(0.1, 1, 1, 1.3, 100)
        with pytest.raises(TorchSSSValueError, match=r"eta must be >= 1.0; got 0.9"):
            mc.simulate_halfspace(0.1, 1, 0, 0.9, 100)
        with pytest.raises(TorchSSSValueError, match=r"photons must be an integer >= 1; got 0"):
            mc.simulate_halfspace(0.1, 1, 0, 1.3, 0)
        with pytest.raises(TorchSSSValueError, match=r"r_edges must be strictly increasing"):
            mc.simulate_halfspace(0.1, 1, 0, 1.3, 100, r_edges=[0, 2, 1])
        with pytest.raises(TorchSSSValueError, match=r"sigma_a \+ sigma_s must be > 0"):
            mc.simulate_halfspace(0, 0, 0, 1.3, 100)
        with pytest.raises(TorchSSSValueError, match=r"theta must be < "):
            mc.simulate_halfspace(0.1, 1, 0, 1.3, 100, theta=2.0)

    def test_save_npz(self, tmp_path):
        r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.3, 2_000, seed=1)
        path = tmp_path / "p.npz"
        r.save(path)
        with np.load(path) as z:
            for key in ("sigma_a", "sigma_s", "g", "eta", "photons", "r_edges", "Rd",
                        "Rd_stderr", "R_total", "R_total_stderr", "R_specular", "T_total"):
                assert key in z.files
            assert float(z["R_total"]) == r.R_total
            np.testing.assert_array_equal(z["Rd"], r.Rd)


class TestSimulateSlab:
    def test_mcml_benchmark(self):
        # MCML manual Table 6.1: mu_a = 10, mu_s = 90 per cm, g = 0.75, n = 1, d = 0.02 cm
        # van de Hulst 1980: Rd = 0.09739, Tt = 0.66096 (Tt includes the unscattered e^-2)
        r = mc.simulate_slab(1.0, 9.0, 0.75, 1.0, 0.2, 200_000, seed=21)
        assert abs(zscore(r.R_total, 0.09739, r.R_total_stderr, 0.5e-5)) < Z_MAX
        assert abs(zscore(r.T_total, 0.66096, r.T_total_stderr, 0.5e-5)) < Z_MAX
        assert abs(zscore(r.T_unscattered, math.exp(-2.0), r.T_unscattered_stderr)) < Z_MAX
        assert r.energy_balance == pytest.approx(1.0, abs=1e-12)

    def test_mismatched_slab_balance(self):
        r = mc.simulate_slab(0.5, 5.0, 0.9, 1.4, 1.0, 20_000, seed=22, theta=0.5)
        assert r.energy_balance == pytest.approx(1.0, abs=1e-12)
        assert r.T_total > 0 and r.R_total > 0 and r.absorbed > 0

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"simulate_slab\(\): thickness must be > "
                                                     r"0.0; got 0"):
            mc.simulate_slab(0.1, 1, 0, 1.3, 0, 100)


class TestFresnelInternal:
    def test_against_optics(self):
        # light inside eta heading out is light from 1 onto 1/eta in optics' convention
        c = torch.linspace(0.0, 1.0, 1001, dtype=torch.float64)
        for eta in (1.3, 1.5):
            ref = fresnel_reflectance(c, torch.tensor(1.0 / eta, dtype=torch.float64))
            got = mc.fresnel_reflectance_internal(c, eta)
            torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)

    def test_spot_values(self):
        c = torch.tensor([1.0, 0.0], dtype=torch.float64)
        R = mc.fresnel_reflectance_internal(c, 1.5)
        assert float(R[0]) == pytest.approx(0.04, abs=1e-15)
        assert float(R[1]) == 1.0
        # total internal reflection beyond the critical angle asin(1/eta)
        theta_c = math.asin(1 / 1.4)
        R2 = mc.fresnel_reflectance_internal(torch.tensor([math.cos(theta_c + 1e-3)]), 1.4)
        assert float(R2) == 1.0
        assert mc.specular_reflectance(0.0, 1.4) == pytest.approx((0.4 / 2.4) ** 2)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_h_function():
    r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 200_000, seed=7, device="cuda")
    assert abs(zscore(r.R_total, exact_reflectance(0.9, 1.0), r.R_total_stderr)) < Z_MAX
    assert r.energy_balance == pytest.approx(1.0, abs=1e-12)


@pytest.mark.compile
def test_compiled_kernel_h_function():
    # the torch.compile path runs the same physics (float32 state by default)
    r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 200_000, seed=8, compile=True)
    assert abs(zscore(r.R_total, exact_reflectance(0.9, 1.0), r.R_total_stderr)) < Z_MAX
    assert r.energy_balance == pytest.approx(1.0, abs=1e-12)
    # the compiled run leaves its mark in the cache: "auto" then counts a warm compile
    key = (False, False, True, "torch.float32", "cpu")
    assert mc.compile_marker(key).is_file()
    s = mc.simulate_slab(1.0, 9.0, 0.75, 1.0, 0.2, 100_000, seed=9, compile=True)
    assert abs(zscore(s.T_total, 0.66096, s.T_total_stderr, 0.5e-5)) < Z_MAX


def test_auto_compile_from_expected_cost(tmp_path, monkeypatch):
    """"auto" compiles when the compile time plus the compiled run is expected to cost less
    than the eager run: E (1 - r_e / r_c) > COMPILE_SECONDS * r_e, in interactions E."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    key = (False, False, False, "torch.float32", "cpu")
    r_e, r_c = mc.EAGER_EVENTS_PER_S[key[3]], mc.COMPILED_EVENTS_PER_S[key[3]]

    def break_even(state):  # interactions where the two costs are equal
        return mc.COMPILE_SECONDS[state] * r_e / (1.0 - r_e / r_c)

    per_photon = mc.expected_events(1, 0.99, 0.0)
    for state in ("cold", "warm"):
        if state == "warm":
            assert not mc.compile_marker(key).exists()
            mc.compile_marker(key).parent.mkdir(parents=True)
            mc.compile_marker(key).touch()
        n = break_even(state) / per_photon
        assert mc.auto_compile(int(n * 1.01) + 1, key, albedo=0.99, g=0.0)
        assert not mc.auto_compile(int(n * 0.99), key, albedo=0.99, g=0.0)
    assert mc.compile_marker(key).parent.parent == tmp_path
    # a user's first 1e6-photon run of MCML's case stays eager, cold or warm
    assert not mc.auto_compile(1_000_000, key, albedo=0.99, g=0.0)
    # off the CPU the rates were never measured: eager
    assert not mc.auto_compile(10**12, key[:4] + ("cuda",), albedo=0.99, g=0.0)


def test_expected_events_against_runs():
    # the estimate behind "auto", against measured interaction counts (within 25 %)
    for sa, ss, g, eta in ((0.01, 0.99, 0.0, 1.3), (0.01, 0.99, 0.9, 1.4), (0.1, 0.9, 0.0, 1.4)):
        r = mc.simulate_halfspace(sa, ss, g, eta, 4_000, seed=2)
        est = mc.expected_events(4_000, ss / (sa + ss), g)
        assert est / r.n_events == pytest.approx(1.0, abs=0.25)


def test_events_per_call_relaunch():
    # the fused kernel uncompiled (events_per_call given): several events per call with
    # in-call relaunches, small pool: same physics
    r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 40_000, seed=31, pool_size=512,
                              events_per_call=3)
    assert abs(zscore(r.R_total, exact_reflectance(0.9, 1.0), r.R_total_stderr)) < Z_MAX
    assert r.energy_balance == pytest.approx(1.0, abs=1e-12)


WHITE_SIGMA_A = (0.02, 0.1, 0.5)  # albedo 1 / (1 + sigma_a) = 0.980, 0.909, 0.667 at sigma_s = 1


@pytest.fixture(scope="module")
def white():
    return mc.simulate_halfspace(0.0, 1.0, 0.0, 1.0, 60_000, r_edges=np.linspace(0, 4, 17),
                                 seed=11, white_sigma_a=WHITE_SIGMA_A, max_path=400.0)


class TestWhiteMonteCarlo:
    """White Monte Carlo (``white_sigma_a``): one run at sigma_a = 0 gives the profiles of a
    family of absorbing media, each escape weighted by exp(-sigma_a L)."""

    WHITE = WHITE_SIGMA_A

    def test_totals_against_the_h_function(self, white):
        # matched boundary, isotropic scattering: R_total = 1 - H(1) sqrt(1 - omega), exact;
        # the cap (400 mean free paths) weighs at most exp(-0.02 * 400) = 3e-4 of a path
        for k, sa in enumerate(self.WHITE):
            omega = 1.0 / (1.0 + sa)
            z = zscore(white.R_white[k], exact_reflectance(omega, 1.0), white.R_white_stderr[k])
            assert abs(z) < Z_MAX, (sa, white.R_white[k], exact_reflectance(omega, 1.0))

    def test_profiles_against_absorbing_runs(self, white):
        # the same media run the ordinary way (implicit capture, roulette): bin by bin z-tests
        for k, sa in enumerate(self.WHITE[1:], start=1):
            d = mc.simulate_halfspace(sa, 1.0, 0.0, 1.0, 60_000, r_edges=white.r_edges, seed=12,
                                      compile=False)
            z = (white.Rd_white[k] - d.Rd) / np.hypot(white.Rd_white_stderr[k], d.Rd_stderr)
            assert np.abs(z).max() < Z_MAX + 0.5 and np.sqrt(np.mean(z * z)) < 1.6, z

    def test_cap_closes_the_energy_balance(self, white):
        # sigma_a = 0: nothing is absorbed; the photons the cap dropped are the roulette loss
        assert white.absorbed == 0.0
        assert white.roulette < 0.0
        assert white.energy_balance == pytest.approx(1.0, abs=1e-12)
        # the run's own profile is the sigma_a = 0 medium: the white weights only lower it
        assert np.all(white.Rd_white <= white.Rd[None, :] + 1e-15)
        assert white.max_path == 400.0 and white.white_sigma_a.tolist() == list(self.WHITE)

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match="white_sigma_a must be a non-empty list"):
            mc.simulate_halfspace(0.0, 1.0, 0.0, 1.0, 100, white_sigma_a=[0.1, -1.0])
        with pytest.raises(TorchSSSValueError, match="max_path caps a white run"):
            mc.simulate_halfspace(0.0, 1.0, 0.0, 1.0, 100, max_path=10.0)
        with pytest.raises(TorchSSSValueError, match="eager stepper only"):
            mc.simulate_halfspace(0.0, 1.0, 0.0, 1.0, 100, white_sigma_a=[0.1], compile=True)
        with pytest.raises(TorchSSSValueError, match="max_path must be > 0"):
            mc.simulate_halfspace(0.0, 1.0, 0.0, 1.0, 100, white_sigma_a=[0.1], max_path=0.0)


def test_white_zero_reproduces_the_run_and_the_cli(tmp_path, capsys):
    # white_sigma_a = 0 weighs every escape by exp(0) = 1: the run's own profile, exactly
    r = mc.simulate_slab(0.1, 1.0, 0.5, 1.3, 1.5, 3_000, r_edges=np.linspace(0, 3, 7), seed=2,
                         white_sigma_a=[0.0, 0.3])
    np.testing.assert_allclose(r.Rd_white[0], r.Rd, rtol=1e-12, atol=0)
    assert r.R_white[0] == pytest.approx(r.R_total, rel=1e-12)
    assert r.R_white[1] < r.R_white[0]
    from torchsss.cli import main

    out = tmp_path / "w.npz"
    assert main(["mc", "--sigma-a", "0", "--sigma-s", "1", "--eta", "1.4", "--photons", "2000",
                 "--white-sigma-a", "0.05,0.2", "--max-path", "200", "--out", str(out),
                 "--quiet", "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["white_sigma_a"] == [0.05, 0.2] and len(summary["R_white"]) == 2
    with np.load(out) as z:
        assert z["Rd_white"].shape == (2, 100) and float(z["max_path"]) == 200.0
    for argv, needle in ((["--white-sigma-a", "0.1,x"], "--white-sigma-a must be a comma"),
                         (["--max-path", "10"], "--max-path caps a white run")):
        assert main(["mc", "--sigma-a", "0", "--sigma-s", "1", "--eta", "1.4", "--photons",
                     "100", "--out", str(tmp_path / "x.npz"), "--quiet", *argv]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1

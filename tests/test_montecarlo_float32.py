"""physics.montecarlo with float32 photon state (the default since issue 13) and its eager
stepper: exact references at 1e6 photons by the same |z| < 4 tests as tests/test_montecarlo.py,
the energy balance, the sigma_s = 0 edge, groups of slots in threads, the CLI's precision flags."""

from __future__ import annotations

import math

import pytest
import torch
from test_montecarlo import Z_MAX, exact_reflectance, zscore

from torchsss.cli import main
from torchsss.physics import montecarlo as mc

# The energy balance R + T + absorbed - roulette = 1 with float32 state: every deposit is tallied
# as the float64 difference w - w_new of two float32 weights, which float64 holds exactly, and
# every roulette gain likewise, so float32 rounding of the state cannot enter the balance; what
# is left is float64 summation rounding (about 1e-16 an addition, under 1e-13 at 1e6 photons),
# hence the same 1e-12 as for float64 state. Rounding the float32 deposit w (1 - albedo) itself,
# as before issue 13, left 7.6e-9 at 2e5 photons (MCML's case).
BALANCE_ABS = 1e-12


def test_default_dtype_is_float32():
    import inspect

    for f in (mc.simulate_halfspace, mc.simulate_slab):
        assert inspect.signature(f).parameters["dtype"].default is torch.float32


@pytest.mark.parametrize("args,kw", [
    ((0.2, 1.8, 0.5, 1.4, 30_000), {}),  # HG, mismatched
    ((0.01, 0.99, 0.0, 1.3, 30_000), {"theta": 0.6}),  # MCML's albedo, oblique
    ((0.5, 5.0, 0.9, 1.4, 1.0, 20_000), {}),  # slab: both faces
])
def test_energy_balance_float32(args, kw):
    f = mc.simulate_slab if len(args) == 6 else mc.simulate_halfspace
    r = f(*args, seed=41, dtype=torch.float32, **kw)
    assert r.energy_balance == pytest.approx(1.0, abs=BALANCE_ABS)
    assert abs(zscore(r.roulette, 0.0, r.roulette_stderr)) < Z_MAX


def test_h_function_1e6_float32():
    # eta = 1, isotropic, omega = 0.9: R = 1 - H(1) sqrt(1 - omega), single scattering
    # (omega/2)(1 - ln 2), at the photon count a user runs (stderr ~3e-4)
    r = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 1_000_000, seed=51)
    assert abs(zscore(r.R_total, exact_reflectance(0.9, 1.0), r.R_total_stderr)) < Z_MAX
    ss = 0.45 * (1.0 - math.log(2.0))
    assert abs(zscore(r.R_single, ss, r.R_single_stderr)) < Z_MAX
    assert r.energy_balance == pytest.approx(1.0, abs=BALANCE_ABS)


def test_mcml_values_1e6_float32():
    # MCML manual Table 6.1 (van de Hulst): slab mu_a 1, mu_s 9 /mm, g 0.75, n 1, d 0.2 mm
    s = mc.simulate_slab(1.0, 9.0, 0.75, 1.0, 0.2, 1_000_000, seed=52)
    assert abs(zscore(s.R_total, 0.09739, s.R_total_stderr, 0.5e-5)) < Z_MAX
    assert abs(zscore(s.T_total, 0.66096, s.T_total_stderr, 0.5e-5)) < Z_MAX
    assert abs(zscore(s.T_unscattered, math.exp(-2.0), s.T_unscattered_stderr)) < Z_MAX
    # Giovanelli 1955 (MCML 2.0 manual 10.1.2): n = 1.5, Rd 0.2600 incl. specular 0.04
    r = mc.simulate_halfspace(1.0, 9.0, 0.0, 1.5, 1_000_000, seed=53)
    per_incident = r.R_specular + (1.0 - r.R_specular) * r.R_total
    se = (1.0 - r.R_specular) * r.R_total_stderr
    assert abs(zscore(per_incident, 0.2600, se, 0.5e-4)) < Z_MAX


def test_float32_and_float64_agree_in_mcml_case():
    # MCML's case (albedo 0.99, g 0, eta 1.3): float32 and float64 state by their combined
    # stderr; bench_mc.py --precision compares them at 4e6 photons each
    # (a 4096-slot pool: 10 photons a slot, so the run is not all tail)
    a = mc.simulate_halfspace(0.01, 0.99, 0.0, 1.3, 40_000, seed=54, pool_size=4096)
    b = mc.simulate_halfspace(0.01, 0.99, 0.0, 1.3, 40_000, seed=55, pool_size=4096,
                              dtype=torch.float64)
    assert abs(zscore(a.R_total, b.R_total, a.R_total_stderr, b.R_total_stderr)) < Z_MAX
    assert abs(zscore(a.absorbed, b.absorbed, a.absorbed_stderr, b.absorbed_stderr)) < Z_MAX


def test_no_scattering_ends():
    # sigma_s = 0: every photon deposits all at its first interaction (the roulette then ends
    # the weightless walk); nothing comes back, all is absorbed
    r = mc.simulate_halfspace(1.0, 0.0, 0.0, 1.3, 2_000, seed=56, max_iterations=10_000)
    assert r.R_total == 0.0 and r.absorbed == pytest.approx(1.0, abs=1e-12)
    assert r.n_events >= 2_000


def test_workers_same_physics_and_reproducible():
    a = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 100_000, seed=57, workers=2)
    assert abs(zscore(a.R_total, exact_reflectance(0.9, 1.0), a.R_total_stderr)) < Z_MAX
    assert a.energy_balance == pytest.approx(1.0, abs=BALANCE_ABS)
    b = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 100_000, seed=57, workers=2)
    assert a.R_total == b.R_total and (a.Rd == b.Rd).all()
    c = mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 100_000, seed=57)
    assert c.R_total != a.R_total  # one group: another stream
    with pytest.raises(ValueError, match=r"workers must be an integer >= 1; got 0"):
        mc.simulate_halfspace(0.1, 0.9, 0.0, 1.0, 100, workers=0)


def test_eager_restores_torch_threads():
    before = torch.get_num_threads()
    mc.simulate_halfspace(0.1, 0.9, 0.0, 1.3, 2_000, seed=58)
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("flags,dtype", [([], torch.float32), (["--float64"], torch.float64),
                                         (["--dtype", "float64"], torch.float64),
                                         (["--float32"], torch.float32)])
def test_cli_precision(tmp_path, monkeypatch, flags, dtype):
    seen = {}
    real = mc.simulate_halfspace

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(mc, "simulate_halfspace", spy)
    out = tmp_path / "p.npz"
    assert main(["mc", "--sigma-a", "0.1", "--sigma-s", "0.9", "--eta", "1.3", "--photons",
                 "2000", "--out", str(out), "--quiet", *flags]) == 0
    assert seen["dtype"] is dtype and seen["compile"] == "auto" and out.is_file()


def test_cli_workers_error(tmp_path, capsys):
    rc = main(["mc", "--sigma-a", "0.1", "--sigma-s", "0.9", "--eta", "1.3", "--photons", "100",
               "--out", str(tmp_path / "p.npz"), "--workers", "0"])
    assert rc == 2
    assert "--workers must be >= 1; got 0" in capsys.readouterr().err

"""``energy_radius``: the radius beyond which a profile carries a given share of its energy,
checked against the classical dipole's closed-form cumulative energy (``dipole_rd_annulus``)."""

import math

import pytest
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.physics.dipole import dipole_rd_annulus
from torchsss.physics.profiles import energy_radius, profile_rd


def _tail(R, sa, ss, eta):
    """1 - E(R) / E(inf) of the dipole from its antiderivative (exact)."""
    def energy(r):
        return float(dipole_rd_annulus(0.0, r, sa, ss, eta)) * math.pi * r * r
    return 1.0 - energy(R) / energy(1e6)


@pytest.mark.parametrize("sa,ss,eta", [(0.0021, 2.19, 1.5), (0.05, 1.0, 1.3), (0.3, 5.0, 1.4)])
@pytest.mark.parametrize("fraction", [1e-2, 1e-4])
def test_dipole_energy_radius_matches_closed_form(sa, ss, eta, fraction):
    R, ratio = energy_radius("dipole", [sa], [ss], eta, fraction)
    assert _tail(R, sa, ss, eta) <= fraction * (1 + 1e-3)
    assert _tail(0.995 * R, sa, ss, eta) > fraction  # the smallest such radius, to the grid
    rd = profile_rd("dipole")
    t = torch.tensor
    want = float(rd(t(R), t(sa), t(ss), t(eta)) / rd(t(0.0), t(sa), t(ss), t(eta)))
    assert ratio == pytest.approx(want, rel=1e-6)


def test_energy_radius_takes_the_widest_channel():
    sa, ss = [0.0021, 0.0041, 0.0071], [2.19, 2.62, 3.0]
    R = energy_radius("robin", sa, ss, 1.5, 1e-3)[0]
    per = [energy_radius("robin", [a], [s], 1.5, 1e-3)[0] for a, s in zip(sa, ss, strict=True)]
    assert R == max(per) and per[0] > per[2]  # red reaches farthest in marble


@pytest.mark.parametrize("kw,msg", [({"fraction": 0.0}, "fraction must lie in"),
                                    ({"fraction": 1.5}, "fraction must lie in"),
                                    ({"sigma_a": [-1.0]}, "must be positive")])
def test_energy_radius_bad_input(kw, msg):
    args = {"name": "robin", "sigma_a": [0.01], "sigma_s_prime": [1.0], "eta": 1.3,
            "fraction": 1e-3} | kw
    with pytest.raises(TorchSSSValueError, match=msg):
        energy_radius(**args)


def test_energy_beyond_inverts_energy_radius():
    from torchsss.physics.profiles import energy_beyond

    sa, ss = [0.0021, 0.0041], [2.19, 2.62]
    R = energy_radius("robin", sa, ss, 1.5, 1e-3)[0]
    assert energy_beyond("robin", sa, ss, 1.5, R) == pytest.approx(1e-3, rel=2e-2)
    assert energy_beyond("dipole", [0.05], [1.0], 1.3, 7.0) == pytest.approx(
        _tail(7.0, 0.05, 1.0, 1.3), rel=1e-4)

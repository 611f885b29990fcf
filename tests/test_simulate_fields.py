"""Material fields: presets, seeds, arbitrary wavelengths, spectra, errors."""

from __future__ import annotations

import numpy as np
import pytest

from torchsss._checks import TorchSSSValueError
from torchsss.physics import materials
from torchsss.simulate import Medium, Spectrum, make_field, preset_names
from torchsss.simulate.fields import fbm, gradient_noise

BOUNDS = [[-10.0, -8.0, -5.0], [10.0, 8.0, 5.0]]


def _pts(n=4000, seed=0):
    return np.random.default_rng(seed).uniform(BOUNDS[0], BOUNDS[1], size=(n, 3))


class TestPresets:
    @pytest.mark.parametrize("name", ["marble-veined", "skin-layered", "inclusions",
                                      "homogeneous:Marble"])
    def test_shapes_positive_and_seeded(self, name):
        f = make_field(name, seed=4, bounds=BOUNDS)
        sa, ss = f(_pts())
        assert sa.shape == ss.shape == (3, 4000)
        assert np.all(sa > 0) and np.all(ss > 0)
        sa2, _ = make_field(name, seed=4, bounds=BOUNDS)(_pts())
        assert np.array_equal(sa, sa2)
        assert 1.0 <= f.eta <= 2.0

    def test_seed_changes_the_field(self):
        a = make_field("marble-veined", seed=1, bounds=BOUNDS)(_pts())[0]
        b = make_field("marble-veined", seed=2, bounds=BOUNDS)(_pts())[0]
        assert not np.allclose(a, b)

    @pytest.mark.parametrize("wl", [[550.0], [450.0, 500.0, 550.0, 600.0, 650.0]])
    def test_any_number_of_wavelengths(self, wl):
        for name in ("marble-veined", "skin-layered", "inclusions"):
            f = make_field(name, wavelengths_nm=wl, bounds=BOUNDS)
            sa, ss = f(_pts(100))
            assert sa.shape == (len(wl), 100) and f.num_channels == len(wl)

    def test_homogeneous_matches_materials(self):
        f = make_field("homogeneous:Skin1")
        sa, ss = f(_pts(5))
        m = materials.get("Skin1")
        np.testing.assert_allclose(sa[:, 0], m.sigma_a.numpy())
        np.testing.assert_allclose(ss[:, 0], m.sigma_s_prime.numpy())
        assert f.eta == m.eta

    def test_marble_veins(self):
        f = make_field("marble-veined", seed=0, bounds=BOUNDS)
        p = _pts(20000)
        w = f.vein_weight(p)
        assert w.min() >= 0 and w.max() <= 1
        assert 0.02 < np.mean(w > 0.5) < 0.3  # thin veins, not most of the volume
        sa, ss = f(p)
        base = materials.get("Marble").sigma_a.numpy()
        plain = sa[:, w < 1e-9]
        np.testing.assert_allclose(plain, np.broadcast_to(base[:, None], plain.shape), rtol=1e-6)
        assert np.all(sa[:, w > 0.99] > 10 * base[:, None])

    def test_layers(self):
        f = make_field("skin-layered", seed=0, bounds=BOUNDS)
        # well away from the undulating interfaces (amplitude 0.25 mm): 0.2, 1.5, 4 mm deep
        p = np.array([[0, 0, 5 - 0.1], [0, 0, 5 - 1.5], [0, 0, 5 - 4.0]])
        assert f.layer_index(p).tolist() == [0, 1, 2]
        sa, ss = f(p)
        assert sa[2, 0] > sa[2, 1] > sa[2, 2]  # melanin > blood > fat at 476 nm
        assert ss[0, 0] > ss[0, 2]

    def test_inclusions(self):
        f = make_field("inclusions", seed=3, bounds=BOUNDS)
        c = np.asarray(f.centers_mm)
        idx = f.inclusion_index(c)
        assert np.all(idx >= 0)
        assert f.inclusion_index(np.array([[100.0, 0, 0]]))[0] == -1

    def test_names(self):
        names = preset_names()
        assert {"marble-veined", "skin-layered", "inclusions"} <= set(names)
        assert "homogeneous:Marble" in names

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"make_field\(\): name must be one of"):
            make_field("granite")
        with pytest.raises(TorchSSSValueError, match=r"make_field\(\): wavelengths_nm must be"):
            make_field("marble-veined", wavelengths_nm=[])
        with pytest.raises(TorchSSSValueError, match=r"make_field\(\): bounds must be"):
            make_field("inclusions", bounds=[[0, 0, 0], [0, 1, 1]])
        f = make_field("marble-veined")
        with pytest.raises(TorchSSSValueError, match=r"points must have shape \(N, 3\)"):
            f(np.zeros((4, 2)))


class TestSpectrum:
    def test_log_linear_interpolation(self):
        s = Spectrum((500.0, 600.0), (1.0, 4.0))
        assert s.at([550.0])[0] == pytest.approx(2.0)  # geometric mean
        assert s.at([400.0, 700.0]).tolist() == [1.0, 4.0]  # held at the ends

    def test_rgb_medium_at_nominal(self):
        m = Medium.rgb("x", (0.1, 0.2, 0.3), (1.0, 2.0, 3.0))
        np.testing.assert_allclose(m.sigma_a.at([635.0, 532.0, 476.0]), [0.1, 0.2, 0.3])

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"Spectrum\(\): values must be finite"):
            Spectrum((500.0,), (0.0,))


class TestNoise:
    def test_range_and_determinism(self):
        p = _pts(5000)
        n = gradient_noise(p / 3.0, seed=1)
        assert np.abs(n).max() <= 1.0 and n.std() > 0.1
        assert np.array_equal(n, gradient_noise(p / 3.0, seed=1))
        assert np.abs(fbm(p / 3.0)).max() <= 1.0

    def test_zero_on_lattice(self):
        # gradient noise vanishes at integer lattice points
        p = np.array([[0.0, 0, 0], [1, 2, 3], [-4, 5, 7]])
        np.testing.assert_allclose(gradient_noise(p), 0.0, atol=1e-12)

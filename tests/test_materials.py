"""torchsss.physics.materials: the tables as published (PHYSICS.md sec. 4) and the lookup rules."""

import numpy as np
import pytest
import torch

from torchsss.physics import dipole, materials


class TestGet:
    def test_jensen_marble(self):
        m = materials.get("Marble")
        np.testing.assert_array_equal(m.sigma_s_prime.numpy(), [2.19, 2.62, 3.00])
        np.testing.assert_array_equal(m.sigma_a.numpy(), [0.0021, 0.0041, 0.0071])
        assert m.eta == 1.5 and "Jensen" in m.citation
        # PHYSICS.md sec. 4.1: Marble at eta = 1.5 -> R_d total 0.83019, 0.79096, 0.75261
        np.testing.assert_allclose(dipole.total_diffuse_reflectance(m.alpha_prime, m.eta).numpy(),
                                   [0.83019, 0.79096, 0.75261], atol=1e-5)

    @pytest.mark.parametrize("name,totals", [
        # PHYSICS.md sec. 4.1, derived at eta = 1.3 with the closed form
        ("Apple", [0.84642, 0.84068, 0.52785]), ("Skin1", [0.43596, 0.22733, 0.131]),
        ("Ketchup", [0.16384, 0.0063369, 0.0018298]), ("Wholemilk", [0.9077, 0.88087, 0.75941]),
        ("Chicken1", [0.31368, 0.15581, 0.12644]),
    ])
    def test_derived_totals(self, name, totals):
        m = materials.get(name)
        assert m.eta == 1.3
        got = dipole.total_diffuse_reflectance(m.alpha_prime, m.eta).numpy()
        np.testing.assert_allclose(got, totals, rtol=2e-4)

    def test_names_and_case(self):
        names = materials.names()
        jensen = ["Apple", "Chicken1", "Chicken2", "Cream", "Ketchup", "Marble", "Potato",
                  "Skimmilk", "Skin1", "Skin2", "Spectralon", "Wholemilk"]
        assert names[:12] == jensen and len(names) == 12 + 35
        assert materials.get("sKiN1").name == "Skin1"
        assert materials.get("lowfat-milk").name == "Lowfat Milk"
        assert materials.get("Head & Shoulders Shampoo").sigma_a.shape == (3,)

    def test_narasimhan_reduced_values(self):
        m = materials.get("Lowfat Milk")
        np.testing.assert_allclose(m.sigma_s_prime.numpy(), [0.89187, 1.5136, 2.532])
        assert m.eta == 1.33 and "Narasimhan" in m.citation
        # consistency with Mitsuba's unreduced sigma_s and g (PHYSICS.md sec. 4.2)
        np.testing.assert_allclose(m.sigma_s_prime.numpy(),
                                   np.array([13.1157, 15.4445, 17.9572])
                                   * (1 - np.array([0.932, 0.902, 0.859])), rtol=2e-4)

    def test_absorbing_flag(self):
        assert materials.get("Espresso").kind == "absorbing"
        assert materials.get("Coke").kind == "absorbing"
        assert materials.get("Marble").kind == "translucent"
        assert materials.get("Ketchup").translucent  # red channel scatters
        for n in materials.names():
            m = materials.get(n)
            assert m.translucent == bool((m.alpha_prime >= 0.5).any())

    def test_every_preset_gives_finite_profiles(self):
        r = torch.tensor([0.0, 1.0, 10.0], dtype=torch.float64)
        for n in materials.names():
            m = materials.get(n)
            for fn in (dipole.dipole_rd, dipole.better_dipole_rd):
                out = fn(r[:, None], m.sigma_a, m.sigma_s_prime, m.eta)
                assert torch.isfinite(out).all() and (out >= 0).all(), n

    def test_unknown_lists_known(self):
        with pytest.raises(ValueError, match=r"get\(\): name must be one of the presets "
                                             r"\['Apple', 'Chicken1'.*got 'jade'"):
            materials.get("jade")

"""Measured scattering parameters of translucent materials (sigma_s', sigma_a in mm^-1, R, G, B).

Sources:
    [J01] Jensen, Marschner, Levoy, Hanrahan 2001, "A Practical Model for Subsurface Light
          Transport", table of measured parameters; values as in pbrt-v2 ``volume.cpp`` /
          pbrt-v3 ``medium.cpp`` / pbrt-v4 ``media.cpp`` (struct comment: mm^-1).
    [N06] Narasimhan, Gupta, Donner, Ramamoorthi, Nayar, Jensen 2006, "Acquiring Scattering
          Properties of Participating Media by Dilution"; the reduced values (sigma_s' with g = 0)
          of pbrt-v3/v4. pbrt-v2 lists the raw values at the measurement dilution under the same
          names; those are not sigma_s' and are not used here.

Choices where sources disagree (../shared/research/PHYSICS.md sec. 4):
    * Chicken1/Chicken2 red sigma_a: 0.015/0.018 (pbrt and every table derived from it) rather
      than Mitsuba 0.6's 0.0015/0.0018; the paper was not at hand to settle it.
    * eta: Jensen 2001 rendered its measured materials with eta = 1.3; Marble gets 1.5 (Mitsuba's
      value; its closed-form diffuse reflectance 0.830/0.791/0.753 matches the paper's table better
      than eta = 1.3 does). The Narasimhan liquids get 1.33 (water; Mitsuba's value).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchsss._checks import TorchSSSValueError

__all__ = ["Material", "get", "names", "CHANNELS"]

CHANNELS = ("R", "G", "B")

_J01 = "Jensen et al. 2001 (via pbrt-v3/v4 media tables)"
_N06 = "Narasimhan et al. 2006 (reduced values as in pbrt-v3/v4)"


@dataclass(frozen=True)
class Material:
    """A homogeneous material preset.

    Attributes:
        name: display name.
        sigma_a: absorption coefficient, shape ``(C,)`` [mm^-1], float64.
        sigma_s_prime: reduced scattering coefficient, shape ``(C,)`` [mm^-1], float64.
        eta: relative index of refraction.
        citation: where the numbers come from.
        channels: the names of the ``C`` channels (``("R", "G", "B")`` for these tables).
    """

    name: str
    sigma_a: torch.Tensor
    sigma_s_prime: torch.Tensor
    eta: float
    citation: str
    channels: tuple[str, ...] = CHANNELS

    @property
    def sigma_t_prime(self) -> torch.Tensor:
        return self.sigma_a + self.sigma_s_prime

    @property
    def alpha_prime(self) -> torch.Tensor:
        """Reduced albedo sigma_s' / sigma_t' per channel."""
        return self.sigma_s_prime / self.sigma_t_prime

    @property
    def translucent(self) -> bool:
        """False for presets that absorb more than they scatter (alpha' < 0.5 in every channel).

        The diffusion dipole assumes alpha' close to 1; for these (espresso, cola, wine, ...) light
        hardly spreads under the surface and the dipole is not a meaningful model.
        """
        return bool((self.alpha_prime >= 0.5).any())

    @property
    def kind(self) -> str:
        return "translucent" if self.translucent else "absorbing"


# name: (sigma_s' R, G, B), (sigma_a R, G, B), eta, citation
_TABLE: dict[str, tuple[tuple[float, ...], tuple[float, ...], float, str]] = {
    "Apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046), 1.3, _J01),
    "Chicken1": ((0.15, 0.21, 0.38), (0.015, 0.077, 0.19), 1.3, _J01),
    "Chicken2": ((0.19, 0.25, 0.32), (0.018, 0.088, 0.20), 1.3, _J01),
    "Cream": ((7.38, 5.47, 3.15), (0.0002, 0.0028, 0.0163), 1.3, _J01),
    "Ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45), 1.3, _J01),
    "Marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071), 1.5, _J01),
    "Potato": ((0.68, 0.70, 0.55), (0.0024, 0.0090, 0.12), 1.3, _J01),
    "Skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142), 1.3, _J01),
    "Skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48), 1.3, _J01),
    "Skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145), 1.3, _J01),
    "Spectralon": ((11.6, 20.4, 14.9), (0.00, 0.00, 0.00), 1.3, _J01),
    "Wholemilk": ((2.55, 3.21, 3.77), (0.0011, 0.0024, 0.014), 1.3, _J01),
    "Lowfat Milk": ((0.89187, 1.5136, 2.532), (0.002875, 0.00575, 0.0115), 1.33, _N06),
    "Reduced Milk": ((2.4858, 3.1669, 4.5214), (0.0025556, 0.0051111, 0.012778), 1.33, _N06),
    "Regular Milk": ((4.5513, 5.8294, 7.136), (0.0015333, 0.0046, 0.019933), 1.33, _N06),
    "Espresso": ((0.72378, 0.84557, 1.0247), (4.7984, 6.5751, 8.8493), 1.33, _N06),
    "Mint Mocha Coffee": ((0.31602, 0.38538, 0.48131), (3.772, 5.8228, 7.82), 1.33, _N06),
    "Lowfat Soy Milk": ((0.30576, 0.34233, 0.61664), (0.0014375, 0.0071875, 0.035937), 1.33,
                        _N06),
    "Regular Soy Milk": ((0.59223, 0.73866, 1.4693), (0.0019167, 0.0095833, 0.065167), 1.33,
                         _N06),
    "Lowfat Chocolate Milk": ((0.64925, 0.83916, 1.1057), (0.0115, 0.0368, 0.1564), 1.33, _N06),
    "Regular Chocolate Milk": ((1.4585, 2.1289, 2.9527), (0.010063, 0.043125, 0.14375), 1.33,
                               _N06),
    "Coke": ((8.9053e-05, 8.372e-05, 0.0), (0.10014, 0.16503, 0.2468), 1.33, _N06),
    "Pepsi": ((6.1697e-05, 4.2564e-05, 0.0), (0.091641, 0.14158, 0.20729), 1.33, _N06),
    "Sprite": ((6.0306e-06, 6.4139e-06, 6.5504e-06), (0.001886, 0.0018308, 0.0020025), 1.33,
               _N06),
    "Gatorade": ((0.0024574, 0.003007, 0.0037325), (0.024794, 0.019289, 0.008878), 1.33, _N06),
    "Chardonnay": ((1.7982e-05, 1.3758e-05, 1.2023e-05), (0.010782, 0.011855, 0.023997), 1.33,
                   _N06),
    "White Zinfandel": ((1.7501e-05, 1.9069e-05, 1.288e-05), (0.012072, 0.016184, 0.019843),
                        1.33, _N06),
    "Merlot": ((2.1129e-05, 0.0, 0.0), (0.11632, 0.25191, 0.29434), 1.33, _N06),
    "Budweiser Beer": ((2.4356e-05, 2.4079e-05, 1.0564e-05), (0.011492, 0.024911, 0.057786),
                       1.33, _N06),
    "Coors Light Beer": ((5.0922e-05, 4.301e-05, 0.0), (0.006164, 0.013984, 0.034983), 1.33,
                         _N06),
    "Clorox": ((0.0024035, 0.0031373, 0.003991), (0.0033542, 0.014892, 0.026297), 1.33, _N06),
    "Apple Juice": ((0.00013612, 0.00015836, 0.000227), (0.012957, 0.023741, 0.052184), 1.33,
                    _N06),
    "Cranberry Juice": ((0.00010402, 0.00011646, 7.8139e-05), (0.039437, 0.094223, 0.12426),
                        1.33, _N06),
    "Grape Juice": ((5.382e-05, 0.0, 0.0), (0.10404, 0.23958, 0.29325), 1.33, _N06),
    "Ruby Grapefruit Juice": ((0.011002, 0.010927, 0.011036), (0.085867, 0.18314, 0.25262),
                              1.33, _N06),
    "White Grapefruit Juice": ((0.22826, 0.23998, 0.32748), (0.0138, 0.018831, 0.056781), 1.33,
                               _N06),
    "Shampoo": ((0.0007176, 0.0008303, 0.0009016), (0.014107, 0.045693, 0.061717), 1.33, _N06),
    "Strawberry Shampoo": ((0.00015671, 0.00015947, 1.518e-05), (0.01449, 0.05796, 0.075823),
                           1.33, _N06),
    "Head & Shoulders Shampoo": ((0.023805, 0.028804, 0.034306), (0.084621, 0.15688, 0.20365),
                                 1.33, _N06),
    "Lemon Tea Powder": ((0.040224, 0.045264, 0.051081), (2.4288, 4.5757, 7.2127), 1.33, _N06),
    "Orange Powder": ((0.00015617, 0.00017482, 0.0001762), (0.001449, 0.003441, 0.007863), 1.33,
                      _N06),
    "Pink Lemonade Powder": ((0.00012103, 0.00013073, 0.00012528),
                             (0.001165, 0.002366, 0.003195), 1.33, _N06),
    "Cappuccino Powder": ((1.8436, 2.5851, 2.1662), (35.844, 49.547, 61.084), 1.33, _N06),
    "Salt Powder": ((0.027333, 0.032451, 0.031979), (0.28415, 0.3257, 0.34148), 1.33, _N06),
    "Sugar Powder": ((0.00022272, 0.00025513, 0.000271), (0.012638, 0.031051, 0.050124), 1.33,
                     _N06),
    "Suisse Mocha Powder": ((2.7979, 3.5452, 4.3365), (17.502, 27.004, 35.433), 1.33, _N06),
    "Pacific Ocean Surface Water": ((0.0001764, 0.00032095, 0.00019617),
                                    (0.031845, 0.031324, 0.030147), 1.33, _N06),
}


def _key(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


_INDEX = {_key(n): n for n in _TABLE}


def names() -> list[str]:
    """The preset names, in table order (Jensen 2001 first, then Narasimhan 2006)."""
    return list(_TABLE)


def get(name: str) -> Material:
    """The preset ``name`` (case, spaces and punctuation ignored: ``"skin1"``, ``"lowfat-milk"``).

    Raises:
        TorchSSSValueError: for an unknown name, listing the known ones.
    """
    if not isinstance(name, str) or _key(name) not in _INDEX:
        raise TorchSSSValueError(
            f"get(): name must be one of the presets {names()}; got {name!r}"
        )
    canonical = _INDEX[_key(name)]
    sp, sa, eta, cite = _TABLE[canonical]
    return Material(
        name=canonical,
        sigma_a=torch.tensor(sa, dtype=torch.float64),
        sigma_s_prime=torch.tensor(sp, dtype=torch.float64),
        eta=eta,
        citation=cite,
    )

"""The public names that DESIGN.md promises (users and checks rely on them)."""

import importlib

import pytest

PUBLIC = {
    "torchsss.physics.optics": ["fresnel_reflectance", "fresnel_transmittance",
                        "fresnel_diffuse_reflectance", "boundary_factor_A", "fresnel_moment"],
    "torchsss.physics.dipole": ["dipole_rd", "DipoleRd", "better_dipole_rd", "BetterDipoleRd",
                        "total_diffuse_reflectance", "alpha_prime_from_reflectance",
                        "coefficients_from_albedo", "dipole_rd_annulus"],
    "torchsss.physics.materials": ["get", "names", "Material"],
    "torchsss.physics.bssrdf": ["diffuse_bssrdf", "DiffuseBSSRDF", "single_scattering_brdf",
                        "henyey_greenstein", "JensenBSSRDF"],
}


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names(module):
    mod = importlib.import_module(module)
    missing = [n for n in PUBLIC[module] if not hasattr(mod, n)]
    assert not missing, f"{module} lacks {missing}"


def test_lazy_package_attributes():
    import torchsss

    mod = importlib.import_module("torchsss.physics.dipole")
    assert torchsss.physics.dipole.dipole_rd is mod.dipole_rd
    with pytest.raises(AttributeError):
        torchsss.not_a_module  # noqa: B018

"""One interface for the radial diffusion profiles ``R_d(r; sigma_a, sigma_s', eta)``.

Every profile here is a function ``(r, sigma_a, sigma_s_prime, eta) -> R_d`` [mm^-2 per unit
flux entering], elementwise, broadcasting and differentiable in all four arguments:

=================  ==========================================================================
``robin``          the exact half-space solution of the diffusion equation with the Robin
                   boundary (:mod:`torchsss.physics.robin`; table accurate to 0.7 %): what a
                   diffusion solver converges to, the default prior
``dipole``         the classical dipole (Jensen et al. 2001): 2x high at r = 0, 22 % low at
                   2 mm for marble against ``robin``
``better-dipole``  d'Eon 2012
=================  ==========================================================================

Imports only ``torchsss._checks`` and the other physics modules.
"""

from __future__ import annotations

from torchsss._checks import check_choice

__all__ = ["PROFILES", "profile_rd"]

PROFILES = ("robin", "dipole", "better-dipole")


def profile_rd(name: str):
    """The ``R_d`` function of the profile ``name`` (one of ``PROFILES``)."""
    check_choice("profile_rd", "name", name, PROFILES)
    if name == "robin":
        from torchsss.physics.robin import robin_rd

        return robin_rd
    from torchsss.physics.dipole import better_dipole_rd, dipole_rd

    return dipole_rd if name == "dipole" else better_dipole_rd

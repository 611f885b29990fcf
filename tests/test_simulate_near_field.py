"""The simulator's analytic near field: the hit resolved by the exact Robin half-space solution
plus a voxel-solved remainder (``SurfaceSimulator(near_field="analytic")``).

References from outside the code under test: the image representation (3) by adaptive
``scipy.integrate.quad``, the Hankel-transform exitance (1) (a different formula for the same
boundary problem), finite differences for the PDE and the gradient, and for heterogeneous media
the same simulator at half the voxel size.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from torchsss.geometry.atlas import build_atlas
from torchsss.geometry.mesh import builtin
from torchsss.physics.robin import robin_halfspace_exitance, robin_halfspace_fluence
from torchsss.simulate import VoxelGrid
from torchsss.simulate.fields import make_field
from torchsss.simulate.surface import SurfaceSimulator

SA, SS, A = 0.0021, 2.19, 2.9  # marble, red; A of eta ~ 1.4


class TestHalfspaceFluence:
    def test_image_integral_against_quad(self):
        st = SA + SS
        D = 1.0 / (3.0 * st)
        tr = np.sqrt(SA / D)
        z0, ell = 1.0 / st, 2.0 * A * D

        def G(R):
            return np.exp(-tr * R) / (4.0 * np.pi * D * R)

        for rho, z in [(0.0, 0.0), (0.2, 0.1), (1.0, 0.5), (3.0, 2.0), (0.01, 0.0), (8.0, 0.3)]:
            line = quad(lambda u, rho=rho, z=z: np.exp(-u) * G(np.hypot(rho, z + z0 + ell * u)),
                        0, 80,
                        limit=400, epsrel=1e-13)[0]
            ref = G(np.hypot(rho, z - z0)) + G(np.hypot(rho, z + z0)) - 2.0 * line
            got = float(robin_halfspace_fluence(rho, z, SA, SS, A)[0])
            assert got == pytest.approx(ref, rel=1e-7)

    def test_boundary_value_is_the_hankel_exitance(self):
        r = np.array([0.0, 0.05, 0.3, 1.0, 2.0, 5.0, 12.0])
        phi = robin_halfspace_fluence(r, 0.0, SA, SS, A)[0]
        np.testing.assert_allclose(phi / (2.0 * A), robin_halfspace_exitance(r, SA, SS, A),
                                   rtol=1e-6)

    def test_robin_boundary_condition(self):
        D = 1.0 / (3.0 * (SA + SS))
        r = np.linspace(0.0, 6.0, 13)
        phi, _, dz = robin_halfspace_fluence(r, 0.0, SA, SS, A)
        np.testing.assert_allclose(phi - 2.0 * A * D * dz, 0.0, atol=1e-8 * phi.max())

    @pytest.mark.parametrize(("rho", "z"), [(1.0, 0.7), (0.3, 1.5), (2.5, 0.2)])
    def test_diffusion_equation_and_gradient(self, rho, z):
        sa, ss = 0.05, 2.0  # a stronger absorber, so sigma_a phi is not lost in the FD error
        D = 1.0 / (3.0 * (sa + ss))
        e = 1e-3

        def f(a, b):
            return float(robin_halfspace_fluence(a, b, sa, ss, A)[0])

        lap = ((f(rho + e, z) - 2 * f(rho, z) + f(rho - e, z)) / e**2
               + (f(rho + e, z) - f(rho - e, z)) / (2 * e * rho)
               + (f(rho, z + e) - 2 * f(rho, z) + f(rho, z - e)) / e**2)
        assert abs(-D * lap + sa * f(rho, z)) < 1e-3 * sa * f(rho, z)
        _, dr, dz = robin_halfspace_fluence(rho, z, sa, ss, A)
        assert float(dr) == pytest.approx((f(rho + e, z) - f(rho - e, z)) / (2 * e), rel=1e-5)
        assert float(dz) == pytest.approx((f(rho, z + e) - f(rho, z - e)) / (2 * e), rel=1e-5)


class _Uniform:
    """A homogeneous one-channel field (the exact half-space solution applies)."""

    num_channels, eta, wavelengths_nm = 1, 1.4, [635.0]

    def __init__(self, sa, ss):
        self.sa, self.ss = sa, ss

    def __call__(self, x):
        n = len(x)
        return np.full((1, n), self.sa), np.full((1, n), self.ss)


def _footprint_reference(sim, t, sel, sa, ss, n=10):
    """Mean of the exact Robin exitance (1) over each texel's footprint, for a source below
    texel ``t`` of a flat +z face."""
    a, w = np.polynomial.legendre.leggauss(n)
    a, w = 0.5 * a, 0.5 * w
    ax = sim.footprint_axes[sel]
    P = (sim.positions[sel][:, None, None, :] + a[None, :, None, None] * ax[:, None, None, 0]
         + a[None, None, :, None] * ax[:, None, None, 1])
    rr = np.linalg.norm(P[..., :2] - sim.positions[t][:2], axis=-1)
    rt = np.linspace(0.0, float(rr.max()) + 0.01, 8001)
    M = np.interp(rr, rt, robin_halfspace_exitance(rt, sa, ss, sim.solver(0).A))
    return np.einsum("kab,a,b->k", M, w, w)


@pytest.fixture(scope="module")
def plate():
    mesh = builtin("plate", 20.0, n_faces=3000)
    return mesh, build_atlas(mesh, 2.0)


class TestHomogeneousPlate:
    """DESIGN target: <= 2 % in the hit texel and <= 1 % beyond 2 mm against the exact solution."""

    @pytest.mark.parametrize("near_field", ["analytic", "voxel"])
    def test_against_exact_halfspace(self, plate, near_field):
        mesh, atlas = plate
        sa, ss = 0.05, 2.0
        sim = SurfaceSimulator(VoxelGrid.from_mesh(mesh, 0.5), _Uniform(sa, ss), atlas,
                               near_field=near_field)
        top = np.flatnonzero(sim.normals[:, 2] > 0.9)
        t = int(top[np.argmin(np.linalg.norm(sim.positions[top] - [0.23, -0.41, 3.0], axis=1))])
        flat = int(sim.valid[t])
        R = sim.impulse_responses(0, [[flat // sim.W, flat % sim.W]], [1.0])[0]
        got = R.reshape(-1)[sim.valid]
        d = np.linalg.norm(sim.positions - sim.positions[t], axis=1)
        sel = top[d[top] < 6.0]
        ref = _footprint_reference(sim, t, sel, sa, ss)
        hit = float(got[t] / ref[np.flatnonzero(sel == t)[0]])
        far = d[sel] >= 2.0
        err_far = float(np.sqrt(np.sum((got[sel][far] - ref[far]) ** 2) / np.sum(ref[far] ** 2)))
        if near_field == "analytic":
            assert abs(hit - 1.0) < 0.02
            assert err_far < 0.01
        else:  # the plain voxel solve is what the analytic near field fixes
            assert abs(hit - 1.0) > 0.05


class TestNearAnEdge:
    def test_hits_past_a_voxel_from_an_edge_are_resolved(self):
        """Hits 1-2 mm from a homogeneous plate's edge: the analytic split reaches past the
        edge (not the plain voxel fallback) and at 0.5 mm voxels agrees with itself at 0.25 mm
        (an independent discretization of the same problem) within 3 %; the plain voxel solve
        at 0.5 mm is > 10 % off the same reference."""
        mesh = builtin("plate", 16.0, n_faces=3000)
        atlas = build_atlas(mesh, 4.0)
        out, analytic = {}, {}
        for h, mode in [(0.5, "analytic"), (0.25, "analytic"), (0.5, "voxel")]:
            sim = SurfaceSimulator(VoxelGrid.from_mesh(mesh, h), _Uniform(0.02, 1.5), atlas,
                                   near_field=mode)
            top = np.flatnonzero(sim.normals[:, 2] > 0.9)
            z = sim.positions[top, 2].max()
            ts = [int(top[np.argmin(np.linalg.norm(sim.positions[top] - [8.0 - e, 0.1, z],
                                                   axis=1))]) for e in (0.875, 1.375, 1.875)]
            assert np.allclose(8.0 - sim.positions[ts, 0], [1.0, 1.5, 2.0])
            if mode == "analytic":
                analytic[h] = [sim._near_split(0, t)["analytic"] for t in ts]
            rc = [[int(sim.valid[t]) // sim.W, int(sim.valid[t]) % sim.W] for t in ts]
            out[(h, mode)] = sim.impulse_responses(0, rc, np.ones(3)).reshape(3, -1)
        assert all(analytic[0.5]) and all(analytic[0.25])
        ref = out[(0.25, "analytic")]

        def err(v):
            return np.sqrt(np.sum((v - ref) ** 2, axis=1) / np.sum(ref**2, axis=1))

        assert np.all(err(out[(0.5, "analytic")]) < 0.03)
        assert np.all(err(out[(0.5, "voxel")]) > 0.10)


    def test_crease_and_corner_hits_fall_back(self):
        """A texel on a crease or a corner (its source lies at the other face): the split would
        be wrong there (half the energy, negative texels), so the impulse is a plain voxel
        solve, finite and non-negative."""
        mesh = builtin("plate", 16.0, n_faces=3000)
        sim = SurfaceSimulator(VoxelGrid.from_mesh(mesh, 0.5), _Uniform(0.02, 1.5),
                               build_atlas(mesh, 2.0))
        P, z = sim.positions, sim.positions[:, 2].max()
        on_x = (np.abs(P[:, 0] - 8.0) < 1e-4) & (np.abs(P[:, 2] - z) < 1e-4)
        crease = np.flatnonzero(on_x & (np.abs(P[:, 1]) < 1.0))
        corner = np.flatnonzero(on_x & (np.abs(P[:, 1] - 8.0) < 1e-4))
        ts = [int(crease[0]), int(corner[0])]
        assert not any(sim._near_split(0, t)["analytic"] for t in ts)
        rc = [[int(sim.valid[t]) // sim.W, int(sim.valid[t]) % sim.W] for t in ts]
        R = sim.impulse_responses(0, rc, np.ones(2))
        assert np.all(np.isfinite(R)) and R.min() >= 0 and np.all(R.reshape(2, -1).max(1) > 0)


class TestHeterogeneous:
    def test_converges_faster_than_the_voxel_solve(self):
        """A veined plate: the analytic near field at 0.5 mm is within a few per cent of itself
        at 0.25 mm; the plain voxel solve at 0.5 mm is 5x farther."""
        mesh = builtin("plate", 12.0, n_faces=2000)
        atlas = build_atlas(mesh, 2.0)
        field = make_field("marble-veined", seed=3, wavelengths_nm=[476.0], bounds=mesh.bounds)
        out = {}
        for h, mode in [(0.5, "voxel"), (0.5, "analytic"), (0.25, "analytic")]:
            sim = SurfaceSimulator(VoxelGrid.from_mesh(mesh, h), field, atlas, near_field=mode)
            top = np.flatnonzero(sim.normals[:, 2] > 0.9)
            inner = top[np.abs(sim.positions[top, :2]).max(axis=1) < 3.0]
            ts = np.random.default_rng(0).choice(inner, 4, replace=False)
            rc = [[int(sim.valid[t]) // sim.W, int(sim.valid[t]) % sim.W] for t in ts]
            out[(h, mode)] = sim.impulse_responses(0, rc, np.ones(len(rc))).reshape(len(rc), -1)
        ref = out[(0.25, "analytic")]

        def err(v):
            return np.sqrt(np.sum((v - ref) ** 2, axis=1) / np.sum(ref**2, axis=1))

        e_an, e_vox = err(out[(0.5, "analytic")]), err(out[(0.5, "voxel")])
        assert np.median(e_an) < 0.05
        assert np.all(e_an < e_vox / 5.0)


def test_texel_axes_span_the_texel_area(plate):
    _, atlas = plate
    sim = SurfaceSimulator(VoxelGrid.from_mesh(builtin("plate", 20.0, n_faces=3000), 1.0),
                           _Uniform(0.05, 2.0), atlas)
    ax = sim.footprint_axes
    area = np.linalg.norm(np.cross(ax[:, 0], ax[:, 1]), axis=1)
    # interior texels keep their footprint exactly (the chart-border texels absorb the rim)
    np.testing.assert_allclose(np.median(area / sim.areas), 1.0, rtol=1e-5)
    np.testing.assert_allclose(area, 0.25, rtol=1e-5)  # 2 texels per mm on flat faces


def test_bad_near_field_arguments(plate):
    mesh, atlas = plate
    grid = VoxelGrid.from_mesh(mesh, 1.0)
    with pytest.raises(ValueError, match="near_field"):
        SurfaceSimulator(grid, _Uniform(0.05, 2.0), atlas, near_field="exact")
    with pytest.raises(ValueError, match="near_radius_mm must be > 4 voxels"):
        SurfaceSimulator(grid, _Uniform(0.05, 2.0), atlas, near_radius_mm=2.0)

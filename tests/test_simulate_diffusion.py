"""The diffusion solver: exact Robin half-space (Hankel quadrature) agreement converging with the
voxel size, the dipole's own error stated, energy balance, reciprocity, and the pieces."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import torch
from scipy.integrate import quad
from scipy.special import j0

from torchsss._checks import TorchSSSValueError
from torchsss.physics.dipole import dipole_rd
from torchsss.physics.robin import robin_halfspace_exitance, robin_halfspace_total
from torchsss.simulate import (
    DiffusionSolver,
    VoxelGrid,
    make_field,
    nested_dissection,
)
from torchsss.simulate.diffusion import boundary_A

# A scattering, moderately absorbing medium: sigma_tr = 0.55 / mm, so a 12 x 12 x 6 mm box is
# 3 decay lengths from the source to its sides and its bottom.
SA, SS, ETA = 0.05, 2.0, 1.4
Z0 = 1.0 / (SA + SS)
BOX = (12.0, 12.0, 6.0)
GX, GW = np.polynomial.legendre.leggauss(4)


def _jensen_A(eta):
    # A from the polynomial F_dr (Jensen 2001 / DESIGN.md), written out independently
    f = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    return (1 + f) / (1 - f)


def _box_top(h):
    """FV exitance on the top face of the box for a source one mfp below its centre, and the
    exact Robin half-space exitance averaged over each face (4 x 4 Gauss points)."""
    g = VoxelGrid.box(BOX, h)
    s = DiffusionSolver(g, SA, SS, ETA)
    q = g.trilinear([[0.0, 0.0, BOX[2] / 2 - Z0]])
    phi = s.solve(q)
    m = s.face_exitance(phi)[:, 0]
    top = g.faces["normal"][:, 2] > 0.5
    c = g.faces["center"][top]
    X = c[:, 0, None, None] + (GX * h / 2)[None, :, None]
    Y = c[:, 1, None, None] + (GX * h / 2)[None, None, :]
    W = GW[:, None] * GW[None, :] / 4
    # the exact profile tabulated finely (0.006 mm) and interpolated: linear-interpolation error
    # ~2e-5 relative, far below the grid errors tested
    rt = np.linspace(0.0, float(np.hypot(X, Y).max()) + 0.01, 1501)
    Mt = robin_halfspace_exitance(rt, SA, SS, s.A)
    ref = (np.interp(np.hypot(X, Y), rt, Mt) * W).sum(axis=(1, 2))
    return s, q, phi, np.hypot(c[:, 0], c[:, 1]), m[top], ref


def _rel_l2(a, b):
    return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))


@pytest.fixture(scope="module")
def box_runs():
    return {h: _box_top(h) for h in (1.0, 0.5)}


class TestRobinReference:
    def test_matches_adaptive_quadrature(self):
        A = _jensen_A(ETA)
        D = 1 / (3 * (SA + SS))

        def f(k, r):
            mu = np.sqrt(k * k + SA / D)
            return k * j0(k * r) * np.exp(-mu * Z0) / (1 + 2 * A * D * mu) / (2 * np.pi)

        r = np.array([0.0, 0.3, 1.0, 2.5, 6.0, 10.0])
        got = robin_halfspace_exitance(r, SA, SS, A)
        want = [quad(f, 0, 150, args=(x,), limit=5000, epsabs=1e-15)[0] for x in r]
        np.testing.assert_allclose(got, want, rtol=1e-8)

    def test_total_is_transform_at_zero(self):
        A = _jensen_A(ETA)
        x, w = np.polynomial.legendre.leggauss(40)
        edges = np.linspace(0.0, 40.0, 21)  # M(40 mm) / M(0) ~ 1e-11
        r = (0.5 * (edges[:-1, None] + edges[1:, None]) + 1.0 * x[None, :]).ravel()
        wr = np.tile(w, 20)
        tot = np.sum(robin_halfspace_exitance(r, SA, SS, A) * 2 * np.pi * r * wr)
        assert tot == pytest.approx(robin_halfspace_total(SA, SS, A), rel=1e-5)
        # no absorption: everything comes back out
        assert robin_halfspace_total(1e-12, SS, A) == pytest.approx(1.0, abs=1e-5)

    def test_dipole_own_error(self):
        # DESIGN.md measured fact: sigma_a = 0.01, sigma_s' = 1.5, eta = 1.4: the dipole is about
        # 22% low at r = 2 mm and about 2x high at r = 0 against the exact Robin solution.
        sa, ss = 0.01, 1.5
        A = _jensen_A(1.4)
        r = np.array([0.0, 2.0])
        exact = robin_halfspace_exitance(r, sa, ss, A)
        dip = dipole_rd(torch.tensor(r), sa, ss, 1.4).numpy()
        assert dip[1] / exact[1] == pytest.approx(0.78, abs=0.03)
        assert dip[0] / exact[0] == pytest.approx(2.0, abs=0.25)

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"robin_halfspace_exitance\(\): sigma_a"):
            robin_halfspace_exitance([1.0], -1.0, 1.0, 2.0)


class TestBoxAgainstExact:
    def test_boundary_factor_is_the_dipoles(self):
        assert boundary_A(ETA) == pytest.approx(_jensen_A(ETA), rel=1e-12)

    def test_agreement_and_convergence(self, box_runs):
        err = {}
        for h, (_, _, _, r, m, ref) in box_runs.items():
            near, far = r < 2.0, (r >= 2.0) & (r < 5.0)
            err[h] = (_rel_l2(m[near], ref[near]), _rel_l2(m[far], ref[far]))
        # measured here: h = 1: near 0.107, far 0.14; h = 0.5: near 0.089, far 0.023
        assert err[0.5][1] < 0.04
        assert err[0.5][0] < 0.12
        # second order beyond 2 mm (ratio 4 ideal). Within 2 mm both grids are coarser than
        # the source depth (0.49 mm); the near field converges only below h ~ z0 / 2 (see
        # scripts/diffusion_convergence.py)
        assert err[1.0][1] / err[0.5][1] > 3.0

    def test_against_dipole_with_its_own_error(self, box_runs):
        _, _, _, r, m, ref = box_runs[0.5]
        ring = (r >= 1.0) & (r < 5.0)
        dip = dipole_rd(torch.tensor(r[ring]), SA, SS, ETA).numpy()
        fv_vs_dipole = _rel_l2(m[ring], dip)
        exact_vs_dipole = _rel_l2(ref[ring], dip)
        # the dipole is not the diffusion solution: over r = 1..5 mm it is 31% RMS off the exact
        # Robin solution (19% low at 1 mm, 27% low at 2 mm); the grid (h = 0.5) is 5.4% off it
        assert 0.2 < exact_vs_dipole < 0.4
        assert abs(fv_vs_dipole - exact_vs_dipole) < 0.06
        assert _rel_l2(m[ring], ref[ring]) < fv_vs_dipole / 3

    def test_total_exitance_vs_exact(self, box_runs):
        s, q, phi, _, _, _ = box_runs[0.5]
        top = s.grid.faces["normal"][:, 2] > 0.5
        fv_top = float((s.face_exitance(phi)[top, 0]).sum() * s.grid.pitch**2)
        assert fv_top == pytest.approx(robin_halfspace_total(SA, SS, s.A), rel=0.02)


class TestEnergyBalance:
    def test_homogeneous_box(self, box_runs):
        for s, q, phi, *_ in box_runs.values():
            eb = s.energy_balance(q, phi)
            assert np.all(eb["relative_error"] < 1e-6)

    def test_inhomogeneous_marble(self):
        g = VoxelGrid.box((10.0, 8.0, 6.0), 0.5)
        f = make_field("marble-veined", seed=3, bounds=[[-5, -4, -3], [5, 4, 3]])
        sa, ss = f(g.centers)
        assert sa[2].max() / sa[2].min() > 10  # veins really are there
        rng = np.random.default_rng(0)
        pts = rng.uniform([-4, -3, -2], [4, 3, 2], size=(5, 3))
        for c in range(3):
            s = DiffusionSolver(g, sa[c], ss[c], 1.5)
            q = g.trilinear(pts)
            eb = s.energy_balance(q, s.solve(q))
            assert np.all(eb["relative_error"] < 1e-6)
            assert np.allclose(eb["injected"], 1.0)


class TestReciprocity:
    # the direct solve is symmetric to rounding; the multigrid CG to its residual (1e-10)
    @pytest.mark.parametrize("method, rel", [("lu", 1e-10), ("cg", 1e-8)])
    def test_green_function_symmetric(self, method, rel):
        # inhomogeneous (inclusions), sources and detectors placed alike (trilinear both ways)
        g = VoxelGrid.box((8.0, 8.0, 5.0), 0.5)
        f = make_field("inclusions", seed=1, bounds=[[-4, -4, -2.5], [4, 4, 2.5]])
        sa, ss = f(g.centers)
        s = DiffusionSolver(g, sa[1], ss[1], f.eta, method=method)
        a, b = np.array([[-2.3, 1.1, 1.7]]), np.array([[2.9, -0.4, -1.2]])
        Pa, Pb = g.trilinear(a), g.trilinear(b)
        ab = float((Pb.T @ s.solve(Pa))[0, 0])
        ba = float((Pa.T @ s.solve(Pb))[0, 0])
        assert ab > 0
        assert ab == pytest.approx(ba, rel=rel)

    def test_surface_impulses(self):
        # the response on the surface at b to a hit at a equals the response at a to a hit at b
        # when the two surface points are alike (same face, same depth): mirror-symmetric spots
        # on the top face of an inhomogeneous (layered) slab
        g = VoxelGrid.box((10.0, 10.0, 5.0), 0.5)
        f = make_field("skin-layered", seed=2, bounds=[[-5, -5, -2.5], [5, 5, 2.5]])
        sa, ss = f(g.centers)
        s = DiffusionSolver(g, sa[0], ss[0], f.eta)
        top = 2.5
        x = np.array([[-1.75, 0.25, top], [2.25, 0.25, top]])
        nrm = np.array([[0, 0, 1.0], [0, 0, 1.0]])
        sa_t, ss_t = f(x)
        depth = 1 / (sa_t[0] + ss_t[0])
        Q = g.trilinear(x - nrm * depth[:, None])
        Rd = g.surface_readout(x, nrm) @ s.exitance_operator
        resp = Rd @ s.solve(Q)
        assert resp[1, 0] == pytest.approx(resp[0, 1], rel=0.05)


class TestSolver:
    def test_solve_equals_direct(self):
        g = VoxelGrid.box((4.0, 3.0, 2.0), 0.5)
        rng = np.random.default_rng(1)
        s = DiffusionSolver(g, rng.uniform(0.01, 0.1, g.num_voxels),
                            rng.uniform(0.5, 2.0, g.num_voxels), 1.3)
        q = rng.random((g.num_voxels, 3))
        np.testing.assert_allclose(s.solve(q), spla.spsolve(s.K.tocsc(), q), rtol=1e-9)
        lu = DiffusionSolver(g, s.sigma_a, s.sigma_s_prime, 1.3, method="lu")
        np.testing.assert_allclose(lu.solve(q), spla.spsolve(s.K.tocsc(), q), rtol=1e-12)
        assert abs(s.K - s.K.T).max() < 1e-14  # symmetric

    def test_nested_dissection_is_permutation(self):
        g = VoxelGrid.box((5.0, 4.0, 3.0), 0.25)
        p = nested_dissection(g.index)
        assert np.array_equal(np.sort(p), np.arange(g.num_voxels))

    def test_box_faces_on_voxel_faces(self):
        g = VoxelGrid.box((3.0, 2.0, 1.0), 0.5)
        assert g.num_voxels == 6 * 4 * 2
        assert len(g.faces["voxel"]) == 2 * (6 * 4 + 6 * 2 + 4 * 2)
        assert g.faces["center"][:, 2].max() == pytest.approx(0.5)

    def test_from_mesh_volume(self):
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
        g = VoxelGrid.from_mesh(m, 0.5)
        assert g.num_voxels * 0.125 == pytest.approx(m.volume, rel=0.03)

    def test_readout_flat_face_is_average(self):
        g = VoxelGrid.box((4.0, 4.0, 2.0), 0.5)
        R = g.surface_readout([[0.1, -0.2, 1.0]], [[0, 0, 1.0]])
        assert R.sum() == pytest.approx(1.0)
        used = R.indices
        assert np.all(g.faces["normal"][used, 2] == 1.0)

    def test_errors(self):
        g = VoxelGrid.box((2.0, 2.0, 2.0), 0.5)
        with pytest.raises(TorchSSSValueError, match=r"DiffusionSolver\(\): sigma_a must be"):
            DiffusionSolver(g, 0.0, 1.0, 1.4)
        with pytest.raises(TorchSSSValueError, match=r"VoxelGrid\(\): pitch must be > 0"):
            VoxelGrid(np.zeros(3), 0.0, np.ones((2, 2, 2), bool))
        with pytest.raises(TorchSSSValueError, match=r"VoxelGrid\(\): inside must be"):
            VoxelGrid(np.zeros(3), 1.0, np.zeros((2, 2, 2), bool))


class TestSurfaceAgainstExact:
    def test_box_mesh_texels(self):
        # the whole path (mesh -> voxels, atlas texels -> sources one mfp deep -> texel readout)
        # on the top face of a box mesh, against the exact Robin solution
        import trimesh

        from torchsss.geometry.atlas import build_atlas
        from torchsss.simulate import HomogeneousField, Medium, SurfaceSimulator

        m = trimesh.creation.box(extents=BOX)
        g = VoxelGrid.from_mesh(m, 0.5)
        assert g.num_voxels == 24 * 24 * 12
        atlas = build_atlas(m, 2.0)
        med = Medium.rgb("test", (SA,) * 3, (SS,) * 3)
        f = HomogeneousField("test", eta=ETA, wavelengths_nm=(600.0,), medium=med)
        sim = SurfaceSimulator(g, f, atlas)
        pos, nrm = atlas.position, atlas.normal
        top = atlas.mask & (nrm[..., 2] > 0.99)
        d = np.linalg.norm(pos[..., :2], axis=-1) + np.where(top, 0.0, np.inf)
        hit = np.unravel_index(int(np.argmin(d)), d.shape)
        R = sim.impulse_responses(0, [hit], 1.0)[0]
        r = np.linalg.norm(pos[..., :2] - pos[hit][:2], axis=-1)
        ring = top & (r >= 2.0) & (r < 5.0)
        exact = robin_halfspace_exitance(r[ring], SA, SS, sim.solver(0).A)
        assert _rel_l2(R[ring], exact) < 0.05
        # power: under a smooth illumination (every texel lit alike, so the texel quadrature
        # resolves the exitance) what leaves through the texels is what leaves the voxel surface
        E = np.where(atlas.mask, 1e-3, 0.0)[None]
        out = sim.response(E)[0]
        q = sim.sources(0) @ E.reshape(-1)[sim.valid]
        eb = sim.solver(0).energy_balance(q, sim.solver(0).solve(q))
        assert float((out * atlas.area_mm2).sum()) == pytest.approx(float(eb["exitant"][0]),
                                                                     rel=0.03)

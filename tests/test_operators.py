"""Operators: P/Q adjointness and gradients, the seam table, gutters, vertex pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchsss.geometry import operators as op
from torchsss.geometry.atlas import build_atlas
from torchsss.geometry.mesh import builtin


@pytest.fixture(scope="module")
def torus():
    return builtin("torus", 20.0, n_faces=1500)


@pytest.fixture(scope="module")
def atlas(torus):
    return build_atlas(torus, texels_per_mm=5.0)


@pytest.fixture(scope="module")
def tiny():
    m = builtin("sphere", 10.0, n_faces=80)
    return build_atlas(m, texels_per_mm=1.5)


class TestVertexToTexel:
    def test_interpolates_linear_fields_exactly(self, atlas):
        P = op.vertex_to_texel(atlas, dtype=torch.float64)
        assert P.shape == (atlas.H * atlas.W, len(atlas.mesh_vertices)) and P.is_coalesced()
        pos = torch.as_tensor(atlas.mesh_vertices)
        got = torch.sparse.mm(P, pos).view(atlas.H, atlas.W, 3).numpy()
        np.testing.assert_allclose(got[atlas.mask], atlas.position[atlas.mask], atol=1e-5)
        assert (got[~atlas.mask] == 0).all()

    def test_rows_sum_to_one(self, atlas):
        P = op.vertex_to_texel(atlas, dtype=torch.float64)
        s = torch.sparse.sum(P, 1).to_dense().view(atlas.H, atlas.W).numpy()
        np.testing.assert_allclose(s[atlas.mask], 1.0, atol=1e-6)

    def test_unwelded_columns(self, atlas):
        P = op.vertex_to_texel(atlas, welded=False)
        assert P.shape[1] == len(atlas.vertices)

    def test_gradcheck(self, tiny):
        P = op.vertex_to_texel(tiny, dtype=torch.float64)
        x = torch.randn(P.shape[1], 1, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda v: torch.sparse.mm(P, v), (x,))

    def test_bad_atlas(self):
        with pytest.raises(ValueError, match=r"vertex_to_texel\(\): atlas must be a "
                                             r"torchsss.geometry.atlas.Atlas; got dict"):
            op.vertex_to_texel({})


class TestTexelToVertex:
    def test_is_area_weighted_adjoint(self, atlas, tiny):
        P = op.vertex_to_texel(atlas, dtype=torch.float64)
        Q = op.texel_to_vertex(atlas, dtype=torch.float64)
        assert Q.shape == (P.shape[1], P.shape[0])
        g = torch.Generator().manual_seed(0)
        f = torch.randn(P.shape[1], dtype=torch.float64, generator=g)
        E = torch.randn(P.shape[0], dtype=torch.float64, generator=g)
        area = torch.as_tensor(atlas.area_mm2.reshape(-1), dtype=torch.float64)
        lhs = torch.dot(torch.sparse.mm(Q, E[:, None])[:, 0], f)
        rhs = torch.dot(E * area, torch.sparse.mm(P, f[:, None])[:, 0])
        assert float(lhs) == pytest.approx(float(rhs), rel=1e-12)
        # and literally Q = P^T diag(area) (dense check on a small atlas)
        P = op.vertex_to_texel(tiny, dtype=torch.float64).to_dense()
        Q = op.texel_to_vertex(tiny, dtype=torch.float64).to_dense()
        area = torch.as_tensor(tiny.area_mm2.reshape(-1), dtype=torch.float64)
        np.testing.assert_allclose(Q.numpy(), (P.T * area).numpy(), rtol=1e-6, atol=0)

    def test_total_area_and_normalized(self, atlas, torus):
        Q = op.texel_to_vertex(atlas, dtype=torch.float64)
        ones = torch.ones(Q.shape[1], 1, dtype=torch.float64)
        tot = float(torch.sparse.mm(Q, ones).sum())
        assert tot == pytest.approx(float(atlas.area_mm2.sum(dtype=np.float64)), rel=1e-6)
        assert tot == pytest.approx(torus.area, rel=0.02)
        assert float(op.vertex_areas(atlas).sum()) == pytest.approx(tot, rel=1e-9)
        Qn = op.texel_to_vertex(atlas, normalize=True, dtype=torch.float64)
        s = torch.sparse.sum(Qn, 1).to_dense()
        np.testing.assert_allclose(s[s > 0].numpy(), 1.0, atol=1e-9)

    def test_gradcheck(self, tiny):
        Q = op.texel_to_vertex(tiny, dtype=torch.float64)
        x = torch.randn(Q.shape[1], 1, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda v: torch.sparse.mm(Q, v), (x,))


@pytest.fixture(scope="module")
def table(atlas):
    return op.seam_neighbour_table(atlas, 5)


class TestSeamTable:
    def test_shape_and_centre(self, atlas, table):
        assert table.shape == (atlas.n_valid, 25) and table.dtype == torch.int64
        assert torch.equal(table[:, 12], torch.arange(atlas.n_valid))
        assert table.min() >= 0 and table.max() < atlas.n_valid

    def test_interior_matches_naive_window(self, atlas, table):
        """Slow loop over a sample of texels: same-chart valid window entries are used as is."""
        H, W = atlas.H, atlas.W
        flat = atlas.valid_index
        rank = {int(t): n for n, t in enumerate(flat)}
        rng = np.random.default_rng(0)
        for n in rng.choice(len(flat), 300, replace=False):
            i, j = divmod(int(flat[n]), W)
            c = 0
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    y, x = i + dy, j + dx
                    if (0 <= y < H and 0 <= x < W and atlas.mask[y, x]
                            and atlas.chart_id[y, x] == atlas.chart_id[i, j]):
                        assert int(table[n, c]) == rank[y * W + x]
                    c += 1

    def test_crossing_entries_are_close_in_3d(self, atlas, table):
        pos = atlas.position[atlas.mask].astype(np.float64)
        d = np.linalg.norm(pos[table.numpy()] - pos[:, None], axis=-1)
        texel_mm = 1.0 / atlas.texels_per_mm
        # a 5x5 window reaches 2 sqrt(2) texels; allow xatlas stretch and curvature
        assert np.quantile(d, 0.999) < 2 * math.sqrt(2) * texel_mm * 2.0

    def test_blurred_constant_field(self, atlas, table):
        """The seam effect: a box blur of 1 over the surface. Through the table it stays 1; a
        plain image blur reads the zero gutters and darkens every chart edge."""
        mask = torch.as_tensor(atlas.mask)
        ones = mask.double()[None, None]
        through_table = op.gather_windows(ones, atlas, table).mean(-1)
        np.testing.assert_allclose(through_table.numpy(), 1.0, rtol=0, atol=1e-15)
        naive = F.avg_pool2d(ones, 5, 1, 2, count_include_pad=False)[0, 0][mask]
        assert float(naive.min()) < 0.7 and float((1 - naive).abs().mean()) > 0.01

    def test_blurred_linear_field_across_seams(self, atlas, table):
        """A smooth field (x coordinate, mm): the table's blur stays near it across seams, the
        naive and dilated blurs do not."""
        mask = torch.as_tensor(atlas.mask)
        x = torch.as_tensor(atlas.position[..., 0], dtype=torch.float64)[None, None] * mask
        ref = x[0, 0][mask]
        tab = op.gather_windows(x, atlas, table).mean(-1)[0, 0]
        dil = op.dilate_gutters(x, atlas.mask)
        dil = F.avg_pool2d(dil, 5, 1, 2, count_include_pad=False)[0, 0][mask]
        nai = F.avg_pool2d(x, 5, 1, 2, count_include_pad=False)[0, 0][mask]
        e_tab = float((tab - ref).abs().max())
        assert e_tab < 0.5 * float((nai - ref).abs().max())
        assert e_tab < float((dil - ref).abs().max())

    def test_thin_part_keeps_to_its_side(self):
        m = builtin("thin_slab", 20.0, n_faces=3000)  # 1 mm thick
        a = build_atlas(m, texels_per_mm=4.0)
        t = op.seam_neighbour_table(a, 7).numpy()
        nz = a.normal[a.mask][:, 2].astype(np.float64)
        top = nz > 0.99
        # a 3-texel (0.75 mm) step from the flat top may go round the 0.45 mm rim (n_z >= -0.1),
        # never through the plate to the bottom face (n_z = -1)
        assert top.sum() > 1000 and (nz[t[top]] > -0.5).all()
        bottom = nz < -0.99
        assert (nz[t[bottom]] < 0.5).all()

    def test_bad_k(self, atlas):
        with pytest.raises(ValueError, match=r"seam_neighbour_table\(\): k must be an odd int "
                                             r">= 1; got 4"):
            op.seam_neighbour_table(atlas, 4)


class TestGutters:
    def test_nearest_valid_vs_brute_force(self):
        rng = np.random.default_rng(1)
        mask = rng.random((12, 15)) < 0.2
        idx = op.gutter_index(mask).numpy()
        vi, vj = np.nonzero(mask)
        for i in range(12):
            for j in range(15):
                d2 = (vi - i) ** 2 + (vj - j) ** 2
                ti, tj = divmod(int(idx[i, j]), 15)
                assert mask[ti, tj] and (ti - i) ** 2 + (tj - j) ** 2 == d2.min()

    def test_dilate_values_radius_and_grad(self, atlas):
        tex = torch.randn(2, 3, atlas.H, atlas.W, dtype=torch.float64, requires_grad=True)
        out = op.dilate_gutters(tex, atlas.mask, radius=2)
        m = torch.as_tensor(atlas.mask)
        assert torch.equal(out[..., m], tex[..., m])
        from scipy.ndimage import distance_transform_edt as edt

        far = torch.as_tensor(edt(~atlas.mask) > 2)
        assert torch.equal(out[..., far], tex[..., far])
        out.sum().backward()
        assert (tex.grad[..., m] >= 1).all()  # each valid texel feeds itself and maybe gutters

    def test_errors(self):
        with pytest.raises(ValueError, match=r"gutter_index\(\): mask must have a valid texel"):
            op.gutter_index(np.zeros((3, 3), bool))
        with pytest.raises(ValueError, match=r"dilate_gutters\(\): mask must have shape"):
            op.dilate_gutters(torch.zeros(4, 4), np.ones((3, 3), bool))


class TestVertexPairs:
    def test_matches_brute_force(self, torus):
        v = torus.vertices
        r = 2.5
        vp = op.vertex_pairs(torch.as_tensor(v), r)
        d = np.linalg.norm(v[:, None] - v[None], axis=-1)
        i, j = np.nonzero(np.triu(d <= r, k=1))
        np.testing.assert_array_equal(vp.index.numpy(), np.stack([i, j]))
        np.testing.assert_allclose(vp.euclidean.numpy(), d[i, j])
        assert vp.geodesic is None

    def test_geodesic_on_sphere_vs_great_circle(self):
        m = builtin("sphere", 20.0, n_faces=5000)
        vp = op.vertex_pairs(m.vertices, 4.0, m.faces, geodesic=True)
        R = np.linalg.norm(m.vertices, axis=1).mean()
        chord = vp.euclidean.numpy()
        great = 2 * R * np.arcsin(np.clip(chord / (2 * R), 0, 1))
        far = chord > 2.0
        ratio = vp.geodesic.numpy()[far] / great[far]
        assert ratio.min() > 0.99 and np.median(ratio) < 1.03 and ratio.max() < 1.08

    def test_local_subgraphs_equal_whole_graph_dijkstra(self, torus):
        from scipy.sparse.csgraph import dijkstra

        v, f = np.asarray(torus.vertices), np.asarray(torus.faces)
        vp = op.vertex_pairs(v, 2.0, f, geodesic=True)
        i, j = vp.index.numpy()
        src = np.unique(i)[::7]
        d = dijkstra(op._mesh_graph(v, f), indices=src, limit=4.0)
        sel = np.isin(i, src)
        ref = d[np.searchsorted(src, i[sel]), j[sel]]
        np.testing.assert_allclose(vp.geodesic.numpy()[sel], ref, rtol=1e-12)

    def test_geodesic_on_cube_vs_unfolded_distance(self):
        # pairs on two adjacent faces of a 10 mm cube: the exact geodesic is the straight line
        # over the two faces unfolded flat; the 3D chord (used before) was up to 29% short
        import trimesh

        m = trimesh.creation.box(extents=(10.0, 10.0, 10.0))
        for _ in range(3):
            m = m.subdivide()
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        vp = op.vertex_pairs(v, 4.0, f, geodesic=True)
        i, j = vp.index.numpy()
        on = np.isclose(np.abs(v), 5.0)
        ax = on.argmax(1)
        sel = (on.sum(1)[i] == 1) & (on.sum(1)[j] == 1) & (ax[i] != ax[j])  # off the cube edges
        i, j, geo = i[sel], j[sel], vp.geodesic.numpy()[sel]
        a, b = ax[i], ax[j]
        r = np.arange(len(i))
        c = 3 - a - b  # the shared edge's direction
        d1 = 5.0 - np.abs(v[i][r, b])  # distance of each point to the shared edge, in its face
        d2 = 5.0 - np.abs(v[j][r, a])
        pc, qc = v[i][r, c], v[j][r, c]
        exact = np.hypot(d1 + d2, pc - qc)
        mid = (np.abs(pc) <= 2.5) & (np.abs(qc) <= 2.5)  # away from the corners
        assert mid.sum() > 500
        ratio = geo[mid] / exact[mid]
        assert ratio.min() >= 1 - 1e-9 and np.median(ratio) < 1.03 and ratio.max() < 1.1
        # straight across the edge, perpendicular to it: the path is exact
        perp = mid & np.isclose(pc, qc)
        assert perp.any()
        np.testing.assert_allclose(geo[perp], exact[perp], rtol=1e-9)

    def test_geodesic_on_plane_near_euclidean(self):
        m = builtin("plane", 10.0, n_faces=800)
        vp = op.vertex_pairs(m.vertices, 3.0, m.faces, geodesic=True)
        ratio = (vp.geodesic / vp.euclidean).numpy()
        assert ratio.min() >= 1 - 1e-12 and ratio.max() < 1.09 and np.median(ratio) < 1.03

    def test_thin_plate_sides_are_far_apart(self):
        m = builtin("thin_slab", 20.0, n_faces=3000)  # 1 mm thick, 12 mm wide
        vp = op.vertex_pairs(m.vertices, 1.2, m.faces, geodesic=True, geodesic_limit=50.0)
        z = m.vertices[:, 2]
        i, j = vp.index.numpy()
        y = m.vertices[:, 1]
        across = (z[i] * z[j] < 0) & (np.abs(z[i]) > 0.49) & (np.abs(m.vertices[i, 0]) < 5)
        across &= np.abs(y[i]) < 3
        assert across.any()
        assert (vp.geodesic.numpy()[across] > 3.0).all()  # around the rim, not through

    @pytest.mark.parametrize(("args", "kw", "msg"), [
        ((np.zeros((3, 2)), 1.0), {}, r"vertices must have shape \(V, 3\); got \(3, 2\)"),
        ((np.zeros((3, 3)), -1.0), {}, r"radius must be a finite number > 0; got -1.0"),
        ((np.zeros((3, 3)), 1.0), {"geodesic": True}, r"faces must be given when geodesic"),
        ((np.full((3, 3), np.nan), 1.0), {}, r"vertices must be finite"),
    ])
    def test_errors(self, args, kw, msg):
        with pytest.raises(ValueError, match=r"vertex_pairs\(\): " + msg):
            op.vertex_pairs(*args, **kw)

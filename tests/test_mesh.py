"""Meshes: built-ins against closed-form areas, loading formats, repairs, every error path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from torchsss.geometry.mesh import (
    MeshError,
    builtin,
    builtin_names,
    check_mesh,
    load_mesh,
    weld,
)


class TestBuiltin:
    def test_names(self):
        assert {"sphere", "rounded_box", "torus", "thin_slab", "plane"} <= set(builtin_names())

    @pytest.mark.parametrize("name", ["sphere", "rounded_box", "torus", "thin_slab"])
    def test_closed_outward_sized(self, name):
        m = builtin(name, size_mm=30.0, n_faces=2000)
        _, rep = check_mesh(m)
        assert rep.watertight and not rep.open and rep.repairs == []
        assert rep.volume_mm3 > 0  # outward normals
        assert np.ptp(m.vertices, axis=0).max() == pytest.approx(30.0, rel=1e-9)

    def test_sphere_area(self):
        m = builtin("sphere", 20.0, n_faces=20000)
        # icosphere inscribed in R = 10: area below 4 pi R^2, within 0.1% at 20k faces
        assert m.area == pytest.approx(4 * math.pi * 100, rel=1e-3)
        assert m.area < 4 * math.pi * 100

    def test_torus_area(self):
        m = builtin("torus", 20.0, n_faces=20000)
        R, r = 10 - 3, 3  # outer diameter 20, tube radius 0.15 * 20
        assert m.area == pytest.approx(4 * math.pi**2 * R * r, rel=5e-3)

    def test_thin_slab_is_thin(self):
        m = builtin("thin_slab", 40.0)
        ext = np.ptp(m.vertices, axis=0)
        assert ext[2] == pytest.approx(2.0) and ext[2] < 0.1 * ext[0]

    def test_plane_is_open(self):
        _, rep = check_mesh(builtin("plane", 10.0, n_faces=200))
        assert rep.open and rep.n_boundary_edges == 40 and rep.volume_mm3 is None
        assert rep.area_mm2 == pytest.approx(100.0)

    @pytest.mark.parametrize(("kw", "msg"), [
        ({"name": "cube"}, r"builtin\(\): name must be one of"),
        ({"name": "sphere", "size_mm": -1.0}, r"size_mm must be a finite number > 0; got -1.0"),
        ({"name": "sphere", "n_faces": 1}, r"n_faces must be an int in \[2, 4000000\]; got 1"),
        # used to run on (icosphere subdivision 12: 335M faces) until memory ran out
        ({"name": "sphere", "n_faces": 10**9}, r"n_faces must be an int in \[2, 4000000\]; "
                                               r"got 1000000000"),
    ])
    def test_errors(self, kw, msg):
        with pytest.raises(ValueError, match=msg):
            builtin(**kw)


class TestLoad:
    @pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb", "off"])
    def test_formats_round_trip(self, tmp_path, ext):
        m = builtin("torus", 20.0, n_faces=800)
        p = tmp_path / f"t.{ext}"
        m.export(p)
        got, rep = load_mesh(p)
        assert rep.n_faces == len(m.faces) and rep.watertight
        assert got.area == pytest.approx(m.area, rel=1e-6)

    def test_scale(self, tmp_path):
        m = builtin("sphere", 0.02, n_faces=500)  # "metres"
        m.export(tmp_path / "s.ply")
        got, rep = load_mesh(tmp_path / "s.ply", scale=1000.0)
        assert np.ptp(got.vertices, axis=0).max() == pytest.approx(20.0)
        assert rep.area_mm2 == pytest.approx(m.area * 1e6)

    def test_keeps_mesh_uvs(self, tmp_path):
        m = builtin("plane", 10.0, n_faces=50)
        uv = (m.vertices[:, :2] + 5.0) / 10.0
        m.visual = trimesh.visual.TextureVisuals(uv=uv)
        m.export(tmp_path / "p.obj")
        got, rep = load_mesh(tmp_path / "p.obj")
        assert rep.has_uv and rep.open
        np.testing.assert_allclose(got.visual.uv, (got.vertices[:, :2] + 5.0) / 10.0, atol=1e-6)

    def test_missing_and_garbage(self, tmp_path):
        with pytest.raises(MeshError, match=r"load_mesh\(\): path must name an existing mesh "
                                            r"file; got '.*none.obj'"):
            load_mesh(tmp_path / "none.obj")
        (tmp_path / "g.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
        with pytest.raises(MeshError, match=r"load_mesh\(\): could not read '.*g.ply'|"
                                            r"must contain at least one triangle"):
            load_mesh(tmp_path / "g.ply")

    def test_bad_scale(self, tmp_path):
        with pytest.raises(MeshError, match=r"scale must be a finite number > 0; got 0"):
            load_mesh(tmp_path / "x.obj", scale=0)


def _raw(v, f):
    return trimesh.Trimesh(np.asarray(v, float), np.asarray(f), process=False)


class TestRepairs:
    def test_stl_soup_merged(self, tmp_path):
        m = builtin("sphere", 10.0, n_faces=300)
        m.export(tmp_path / "s.stl")  # STL stores 3 vertices per face
        raw = trimesh.load(tmp_path / "s.stl", process=False)
        assert len(raw.vertices) == 3 * len(raw.faces)
        got, rep = check_mesh(raw)
        assert len(got.vertices) == len(m.vertices) and rep.watertight
        assert rep.repairs == [f"merged {3 * len(m.faces) - len(m.vertices)} duplicate vertices"]

    def test_degenerate_and_duplicate_faces(self):
        m = builtin("sphere", 10.0, n_faces=300)
        f = np.concatenate([m.faces, [[0, 0, 1]], m.faces[:2][:, [1, 2, 0]]])
        got, rep = check_mesh(_raw(m.vertices, f))
        assert len(got.faces) == len(m.faces)
        assert "removed 1 degenerate faces" in rep.repairs
        assert "removed 2 duplicate faces" in rep.repairs

    def test_flipped_faces_fixed(self):
        m = builtin("sphere", 10.0, n_faces=300)
        f = m.faces.copy()
        f[:5] = f[:5, ::-1]
        got, rep = check_mesh(_raw(m.vertices, f))
        assert rep.winding_consistent and any("flipped 5 faces" in r for r in rep.repairs)
        np.testing.assert_array_equal(got.faces, m.faces)

    def test_inside_out_inverted(self):
        m = builtin("sphere", 10.0, n_faces=300)
        got, rep = check_mesh(_raw(m.vertices, m.faces[:, ::-1]))
        assert "inverted all faces so normals point outward" in rep.repairs
        assert got.volume > 0

    def test_unreferenced_removed(self):
        m = builtin("sphere", 10.0, n_faces=300)
        v = np.concatenate([m.vertices, [[100.0, 0, 0]]])
        got, rep = check_mesh(_raw(v, m.faces))
        assert "removed 1 unreferenced vertices" in rep.repairs and len(got.vertices) == len(
            m.vertices)


class TestErrors:
    def test_empty(self):
        with pytest.raises(MeshError, match=r"must contain at least one triangle; got 0 vertices"):
            check_mesh(trimesh.Trimesh())

    def test_nonfinite(self):
        with pytest.raises(MeshError, match=r"vertices must be finite; got 1 non-finite vertices "
                                            r"\(first index 2\)"):
            check_mesh(_raw([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]]))

    def test_index_out_of_range(self):
        with pytest.raises(MeshError, match=r"face indices must lie in \[0, 2\]; got range"):
            check_mesh(_raw([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 5]]))

    def test_only_degenerate(self):
        with pytest.raises(MeshError, match="must contain a non-degenerate triangle"):
            check_mesh(_raw([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]))

    def test_nonmanifold(self):
        # three triangles on edge (0, 1)
        v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]]
        f = [[0, 1, 2], [1, 0, 3], [0, 1, 4]]
        with pytest.raises(MeshError, match=r"must be manifold \(at most two faces per edge\); "
                                            r"got 1 non-manifold edges"):
            check_mesh(_raw(v, f))
        _, rep = check_mesh(_raw(v, f), allow_nonmanifold=True)
        assert rep.n_nonmanifold_edges == 1 and rep.warnings

    def test_not_a_mesh(self):
        with pytest.raises(MeshError, match=r"mesh must be a trimesh.Trimesh; got str"):
            check_mesh("sphere")


def test_weld_keeps_order_and_inverts():
    m = builtin("sphere", 10.0, n_faces=300)
    soup_v = m.vertices[m.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    wv, wf, vmap = weld(soup_v, soup_f)
    np.testing.assert_allclose(wv[vmap], soup_v)
    assert len(wv) == len(m.vertices)
    np.testing.assert_allclose(wv[wf], m.vertices[m.faces])

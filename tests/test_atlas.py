"""Atlas: rasterization against a naive per-face loop, texel maps against the mesh, save/load."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh
from PIL import Image

from torchsss.geometry.atlas import (
    Atlas,
    AtlasError,
    build_atlas,
    chart_colors,
    rasterize,
    write_preview,
)
from torchsss.geometry.mesh import builtin


@pytest.fixture(scope="module")
def sphere():
    return builtin("sphere", 20.0, n_faces=1280)


@pytest.fixture(scope="module")
def atlas(sphere):
    return build_atlas(sphere, texels_per_mm=6.0)


def _naive_raster(uv, faces, H, W):
    """Slow, obviously correct reference: every face against every texel centre in its box, by
    the sign of the three edge cross products (no barycentric formula shared with the code)."""
    cover = [[[] for _ in range(W)] for _ in range(H)]
    px = np.stack([uv[:, 0] * W, (1 - uv[:, 1]) * H], 1)
    for fi, (a, b, c) in enumerate(px[faces]):
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if area == 0:
            continue
        for i in range(H):
            for j in range(W):
                p = np.array([j + 0.5, i + 0.5])
                s = [((q[0] - o[0]) * (p[1] - o[1]) - (q[1] - o[1]) * (p[0] - o[0])) * np.sign(area)
                     for o, q in ((a, b), (b, c), (c, a))]
                if min(s) >= -1e-9:
                    cover[i][j].append(fi)
    return cover


class TestRasterize:
    def test_matches_naive_loop(self):
        rng = np.random.default_rng(0)
        # a triangulated grid in uv with jittered interior points (triangles share edges)
        n = 4
        g = np.stack(np.meshgrid(np.linspace(0.1, 0.9, n + 1), np.linspace(0.1, 0.9, n + 1)),
                     -1).reshape(-1, 2)
        inner = (g > 0.1) & (g < 0.9)
        g = g + inner.all(1, keepdims=True) * rng.uniform(-0.05, 0.05, g.shape)
        idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:,
                                                                                          :-1].ravel()
        faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        H, W = 19, 23
        face_id, bary = rasterize(g, faces, H, W)
        ref = _naive_raster(g, faces, H, W)
        for i in range(H):
            for j in range(W):
                if ref[i][j]:
                    assert face_id[i, j] in ref[i][j]
                else:
                    assert face_id[i, j] == -1
        ok = face_id >= 0
        assert ok.sum() > 150
        # barycentrics reproduce the texel centre
        px = np.stack([g[:, 0] * W, (1 - g[:, 1]) * H], 1)
        rec = np.einsum("nk,nkd->nd", bary[ok], px[faces[face_id[ok]]])
        ii, jj = np.nonzero(ok)
        np.testing.assert_allclose(rec, np.stack([jj + 0.5, ii + 0.5], 1), atol=1e-9)

    def test_shared_edge_through_centres_claimed_once(self):
        # square split along its diagonal, which passes exactly through texel centres
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        face_id, bary = rasterize(uv, faces, 8, 8)
        assert (face_id >= 0).all()  # every centre is covered once
        np.testing.assert_allclose(bary.sum(-1), 1.0)
        assert (face_id == 0).sum() + (face_id == 1).sum() == 64


class TestBuildAtlas:
    def test_fields_and_shapes(self, atlas, sphere):
        H, W = atlas.H, atlas.W
        assert atlas.mask.shape == (H, W) and atlas.mask.dtype == bool
        assert atlas.face_id.dtype == np.int64 and atlas.chart_id.dtype == np.int64
        for name in ("barycentric", "position", "normal"):
            assert getattr(atlas, name).shape == (H, W, 3)
        assert atlas.uv.min() >= 0 and atlas.uv.max() <= 1
        assert len(atlas.vmapping) == len(atlas.vertices) > len(sphere.vertices)  # seams split
        np.testing.assert_allclose(atlas.mesh_vertices[atlas.vmapping], atlas.vertices)
        np.testing.assert_array_equal(atlas.mesh_faces, sphere.faces)  # same face order
        assert ((atlas.face_id >= 0) == atlas.mask).all()
        assert (atlas.chart_id[~atlas.mask] == -1).all()
        assert (atlas.area_mm2[~atlas.mask] == 0).all()
        assert (atlas.chart_id[atlas.mask] == atlas.face_chart[atlas.face_id[atlas.mask]]).all()
        assert atlas.n_charts > 1 and atlas.info["uv_source"] == "xatlas"

    def test_barycentrics_sum_to_one(self, atlas):
        b = atlas.barycentric[atlas.mask].astype(np.float64)
        np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-6)
        assert b.min() >= 0

    def test_positions_on_mesh(self, atlas, sphere):
        p = atlas.position[atlas.mask].astype(np.float64)
        sel = np.random.default_rng(0).choice(len(p), 3000, replace=False)
        _, dist, _ = trimesh.proximity.closest_point(sphere, p[sel])
        assert dist.max() < 1e-4

    def test_normals_unit_and_outward(self, atlas, sphere):
        n = atlas.normal[atlas.mask].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        fn = sphere.face_normals[atlas.face_id[atlas.mask]]
        assert (np.einsum("nd,nd->n", n, fn) > 0.98).all()

    @pytest.mark.parametrize(("name", "tpm"), [("sphere", 10.0), ("torus", 12.0)])
    def test_area_sums_to_surface(self, name, tpm):
        m = builtin(name, 20.0, n_faces=2000)
        a = build_atlas(m, texels_per_mm=tpm)
        assert a.area_mm2.sum() == pytest.approx(m.area, rel=0.01)

    def test_texel_density(self, sphere):
        a = build_atlas(sphere, texels_per_mm=4.0)
        # about texels_per_mm^2 valid texels per mm^2 of surface
        assert a.n_valid / sphere.area == pytest.approx(16.0, rel=0.1)
        assert np.median(a.area_mm2[a.mask]) == pytest.approx(1 / 16.0, rel=0.15)

    def test_open_mesh_with_its_own_uvs(self):
        m = builtin("plane", 10.0, n_faces=200)
        m.visual = trimesh.visual.TextureVisuals(uv=(m.vertices[:, :2] + 5.0) / 10.0)
        a = build_atlas(m, texels_per_mm=5.0)
        assert a.info["uv_source"] == "mesh" and (a.H, a.W) == (50, 50)
        assert a.mask.all() and a.n_charts == 1
        assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(100.0, rel=1e-6)
        # row 0 is the top (v = 1): y = +5 mm side of the plane
        assert a.position[0, :, 1].mean() > 4.8 and a.position[-1, :, 1].mean() < -4.8
        xa = build_atlas(m, texels_per_mm=5.0, use_mesh_uv=False)
        assert xa.info["uv_source"] == "xatlas"

    def test_fixed_resolution(self, sphere):
        a = build_atlas(sphere, texels_per_mm=2.0, resolution=128)
        assert (a.H, a.W) == (128, 128)

    @pytest.mark.parametrize(("kw", "msg"), [
        ({"texels_per_mm": 0.0}, r"build_atlas\(\): texels_per_mm must be a finite number > 0; "
                                 r"got 0.0"),
        ({"texels_per_mm": 2.0, "padding": -1}, r"padding must be an int >= 0; got -1"),
        ({"texels_per_mm": 2.0, "resolution": 4}, r"resolution must be None or an int in"),
        ({"texels_per_mm": 1.75, "resolution": 64}, r"texels_per_mm must fit the charts into one "
                                                    r"64x64 atlas; got \d+ atlases"),
        ({"texels_per_mm": 50.0, "resolution": 64}, r"texels_per_mm must fit the charts into one "
                                                    r"64x64 atlas; got charts of about "
                                                    r"3\.1\d+e\+06 texels .* more than its 4096"),
    ])
    def test_errors(self, sphere, kw, msg):
        with pytest.raises(AtlasError, match=msg):
            build_atlas(sphere, **kw)

    @pytest.mark.parametrize("method", ["xatlas", "fast"])
    @pytest.mark.parametrize(("name", "tpm"), [("thin_slab", 8.0), ("rounded_box", 8.0)])
    def test_area_sums_exactly_per_chart(self, name, tpm, method):
        # -1.35% (thin slab) / -0.84% (rounded box) with xatlas before the per-chart rescale
        m = builtin(name, 20.0, n_faces=3000)
        a = build_atlas(m, texels_per_mm=tpm, method=method)
        assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(m.area, rel=1e-5)
        per_chart = np.bincount(a.chart_id[a.mask], a.area_mm2[a.mask].astype(np.float64),
                                a.n_charts)
        f3 = a.vertices[a.faces]
        fa = 0.5 * np.linalg.norm(np.cross(f3[:, 1] - f3[:, 0], f3[:, 2] - f3[:, 0]), axis=1)
        want = np.bincount(a.face_chart, fa, a.n_charts)
        hit = per_chart > 0
        np.testing.assert_allclose(per_chart[hit], want[hit], rtol=1e-5)
        lo, hi = a.info["area_border_scale"]
        assert 0 < lo <= hi

    def test_missing_area_goes_to_chart_borders(self):
        # 12 x 12 mm box faces at 2 texels/mm hold 23 x 23 texel centres (529, not 576): the
        # strip outside the outermost centres goes to the border texels, interior texels keep
        # their 0.25 mm^2 footprint (so a peaked field integrates as before)
        m = trimesh.creation.box(extents=(12.0, 12.0, 6.0))
        a = build_atlas(m, 2.0)
        assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(576.0, rel=1e-6)
        c = np.pad(a.chart_id, 1, constant_values=-1)
        inner = a.mask & (c[:-2, 1:-1] == a.chart_id) & (c[2:, 1:-1] == a.chart_id) & (
            c[1:-1, :-2] == a.chart_id) & (c[1:-1, 2:] == a.chart_id)
        border = a.mask & ~inner
        assert inner.sum() > 1000
        np.testing.assert_allclose(a.area_mm2[inner], 0.25, rtol=1e-5)
        assert (a.area_mm2[border] > 0.25).all()
        for k in range(a.n_charts):
            sel = a.chart_id == k
            want = {529: 144.0, 276: 72.0}[int(sel.sum())]
            assert a.area_mm2[sel].sum(dtype=np.float64) == pytest.approx(want, rel=1e-6)

    @pytest.mark.parametrize("tpm", [1e6, 2000.0])
    def test_size_refused_before_parametrizing(self, sphere, tpm, monkeypatch):
        # xatlas segfaults at 1e6 and takes minutes / 3 GB at 2000: never reach it
        from torchsss.geometry import atlas as atlas_mod

        def boom(*a, **k):
            raise RuntimeError("parametrizer called")

        monkeypatch.setattr(atlas_mod, "_xatlas", boom)
        monkeypatch.setattr(atlas_mod, "_fast", boom)
        msg = (r"build_atlas\(\): the atlas must have at most 67108864 texels; got an estimated "
               r"[\d.]+e\+\d+ \(texels_per_mm=" + re.escape(f"{tpm:g}")
               + r"\^2 x 1250.\d+ mm\^2 / 0.5 fill\); lower texels_per_mm to at most 163.8")
        for method in ("xatlas", "fast"):
            with pytest.raises(AtlasError, match=msg):
                build_atlas(sphere, tpm, method=method)

    def test_size_refused_for_mesh_uvs(self):
        m = builtin("plane", 10.0, n_faces=50)
        m.visual = trimesh.visual.TextureVisuals(uv=(m.vertices[:, :2] + 5.0) / 10.0)
        with pytest.raises(AtlasError, match=r"at most 67108864 texels; got about 1e\+10"):
            build_atlas(m, 1e4)

    def test_mirrored_mesh_uvs_refused(self):
        # the two halves of the plane map onto the same UV square: texel areas summed to 25 mm^2
        m = builtin("plane", 10.0, n_faces=200)
        x, y = m.vertices[:, 0], m.vertices[:, 1]
        m.visual = trimesh.visual.TextureVisuals(uv=np.stack([np.abs(x) / 5, (y + 5) / 10], 1))
        with pytest.raises(AtlasError, match=r"mesh UVs must not overlap themselves; got [1-9]\d* "
                                             r"folded edges .* and [1-9]\d* texels claimed by two "
                                             r"faces .* use_mesh_uv=False"):
            build_atlas(m, 5.0)
        a = build_atlas(m, 5.0, use_mesh_uv=False)
        assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(100.0, rel=1e-5)

    def test_overlapping_charts_refused(self):
        # two separate sheets with the same UVs: no fold, but every texel claimed twice
        p = builtin("plane", 10.0, n_faces=200)
        v = np.concatenate([p.vertices, p.vertices + [0.0, 0.0, 3.0]])
        f = np.concatenate([p.faces, p.faces + len(p.vertices)])
        m = trimesh.Trimesh(v, f, process=False)
        m.visual = trimesh.visual.TextureVisuals(uv=(v[:, :2] + 5.0) / 10.0)
        with pytest.raises(AtlasError, match=r"got 0 folded edges .* and 2\d\d\d texels claimed by "
                                             r"two faces .* in the 50x50 atlas"):
            build_atlas(m, 5.0)

    def test_subtexel_fold_refused(self):
        # one interior UV vertex pushed across its neighbour's edge by less than a texel
        m = builtin("plane", 10.0, n_faces=200)
        uv = (m.vertices[:, :2] + 5.0) / 10.0
        k = int(np.argmin(np.linalg.norm(m.vertices[:, :2] - [1.0, 1.0], axis=1)))
        uv[k, 0] += 0.1 + 0.004  # the grid step is 0.1; a texel is 0.02 at 5 texels/mm
        m.visual = trimesh.visual.TextureVisuals(uv=uv)
        with pytest.raises(AtlasError, match=r"got [1-9]\d* folded edges"):
            build_atlas(m, 5.0)

    def test_mesh_uvs_out_of_range(self):
        m = builtin("plane", 10.0, n_faces=50)
        m.visual = trimesh.visual.TextureVisuals(uv=m.vertices[:, :2])
        with pytest.raises(AtlasError, match=r"mesh UVs must be finite and lie in \[0, 1\]"):
            build_atlas(m, 2.0)


class TestSaveLoad:
    def test_round_trip(self, atlas, tmp_path):
        atlas.save(tmp_path / "a.npz")
        z = np.load(tmp_path / "a.npz")
        for key in ("mask", "position", "normal", "area_mm2", "face_id", "barycentric",
                    "chart_id", "uv", "faces"):
            assert key in z.files
        b = Atlas.load(tmp_path / "a.npz")
        for name in ("mask", "position", "face_id", "barycentric", "vmapping", "mesh_vertices"):
            np.testing.assert_array_equal(getattr(b, name), getattr(atlas, name))
        assert b.texels_per_mm == atlas.texels_per_mm and b.info == atlas.info

    def test_missing_key_and_file(self, atlas, tmp_path):
        with pytest.raises(AtlasError, match=r"Atlas.load\(\): path must name an existing"):
            Atlas.load(tmp_path / "none.npz")
        np.savez(tmp_path / "bad.npz", mask=atlas.mask)
        with pytest.raises(AtlasError, match=r"must hold keys \[.*'position'.*\]; they are "
                                             r"missing"):
            Atlas.load(tmp_path / "bad.npz")
        (tmp_path / "junk.npz").write_bytes(b"junk")
        with pytest.raises(AtlasError, match="is not a readable .npz"):
            Atlas.load(tmp_path / "junk.npz")


def test_preview(atlas, tmp_path):
    img = chart_colors(atlas)
    assert img.shape == (3, atlas.H, atlas.W) and (img[:, ~atlas.mask] == 0).all()
    write_preview(atlas, tmp_path / "p.png")
    png = np.asarray(Image.open(tmp_path / "p.png"))
    assert png.shape == (atlas.H, atlas.W, 3)
    # distinct charts get distinct colours
    cols = {tuple(png[atlas.chart_id == c][0]) for c in range(atlas.n_charts)
            if (atlas.chart_id == c).any()}
    assert len(cols) == len({c for c in np.unique(atlas.chart_id) if c >= 0})


class TestAtlasCLI:
    def test_builtin_to_npz_and_preview(self, tmp_path, capsys):
        import json

        from torchsss.cli import main

        out, png = tmp_path / "a.npz", tmp_path / "a.png"
        rc = main(["atlas", "builtin:sphere", "--faces", "500", "--texels-per-mm", "3",
                   "--out", str(out), "--preview", str(png), "--json"])
        assert rc == 0
        summary = json.loads(capsys.readouterr().out)
        a = Atlas.load(out)
        assert (summary["H"], summary["W"], summary["valid_texels"]) == (a.H, a.W, a.n_valid)
        assert np.asarray(Image.open(png)).shape == (a.H, a.W, 3)

    def test_mesh_file_and_errors(self, tmp_path, capsys):
        from torchsss.cli import main

        builtin("torus", 0.02, n_faces=600).export(tmp_path / "t.ply")  # metres
        assert main(["atlas", str(tmp_path / "t.ply"), "--scale", "1000", "--texels-per-mm",
                     "2", "--out", str(tmp_path / "t.npz")]) == 0
        assert "wrote" in capsys.readouterr().out
        assert main(["atlas", str(tmp_path / "none.obj"), "--texels-per-mm", "2", "--out",
                     str(tmp_path / "x.npz")]) == 2
        assert "path must name an existing mesh file" in capsys.readouterr().err
        assert main(["atlas", "builtin:sphere", "--texels-per-mm", "-1", "--out",
                     str(tmp_path / "x.npz")]) == 2
        assert "texels_per_mm must be a finite number > 0" in capsys.readouterr().err
        assert not (tmp_path / "x.npz").exists()

    def test_huge_density_is_a_clean_error(self, tmp_path, capsys, monkeypatch):
        # used to segfault inside xatlas (rc 139); never let the test reach it
        from torchsss.cli import main
        from torchsss.geometry import atlas as atlas_mod

        monkeypatch.setattr(atlas_mod, "_xatlas", lambda *a, **k: pytest.fail("xatlas called"))
        assert main(["atlas", "builtin:sphere", "--texels-per-mm", "1e6", "--out",
                     str(tmp_path / "a.npz")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "at most 67108864 texels; got an estimated" in err
        assert not (tmp_path / "a.npz").exists()

"""The built-in fast parametrizer (``build_atlas(method="fast")``): overlap-free texels, areas,
positions on the mesh, charts as edge-connected components, gutters, packing and the operators
on top of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchsss.geometry import atlas as atlas_mod
from torchsss.geometry import operators as op
from torchsss.geometry.atlas import AtlasError, build_atlas
from torchsss.geometry.mesh import builtin


def _helicoid(turns: float = 2.0, pitch_mm: float = 0.3) -> trimesh.Trimesh:
    """An annular ramp winding ``turns`` times around z with a gentle pitch: every face has a
    dominant +z normal and the strip is edge-connected, so its xy projection overlaps itself."""
    nr, nphi = 6, int(60 * turns)
    r, phi = np.meshgrid(np.linspace(3.0, 6.0, nr + 1), np.linspace(0, 2 * np.pi * turns,
                                                                    nphi + 1))
    v = np.stack([r * np.cos(phi), r * np.sin(phi), pitch_mm * phi], -1).reshape(-1, 3)
    idx = np.arange(v.shape[0]).reshape(nphi + 1, nr + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:,
                                                                                      :-1].ravel()
    f = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)])
    return trimesh.Trimesh(v, f, process=False)


MESHES = {
    "sphere": lambda: (builtin("sphere", 20.0, n_faces=1280), 6.0),
    "torus": lambda: (builtin("torus", 20.0, n_faces=2000), 12.0),
    "rounded_box": lambda: (builtin("rounded_box", 20.0, n_faces=3000), 6.0),
    "thin_slab": lambda: (builtin("thin_slab", 20.0, n_faces=3000), 8.0),
    "helicoid": lambda: (_helicoid(), 8.0),
}


@pytest.fixture(scope="module", params=sorted(MESHES))
def case(request):
    mesh, tpm = MESHES[request.param]()
    return request.param, mesh, build_atlas(mesh, tpm, method="fast", use_mesh_uv=False)


def test_no_texel_claimed_twice(case):
    # every (texel centre, face) pair strictly inside the triangle: at most one face per texel
    _, _, a = case
    t, _, score, _ = atlas_mod._raster_candidates(a.uv, a.faces, a.H, a.W)
    strict = t[score > 1e-7]
    assert int(torch.bincount(strict, minlength=a.H * a.W).max()) <= 1
    assert ((a.face_id >= 0) == a.mask).all()


def test_texel_areas_sum_to_mesh_area(case):
    _, mesh, a = case
    assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(mesh.area, rel=1e-5)  # per chart


def test_positions_on_mesh(case):
    _, mesh, a = case
    p = a.position[a.mask].astype(np.float64)
    sel = np.random.default_rng(0).choice(len(p), min(3000, len(p)), replace=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, p[sel])
    assert dist.max() < 1e-4


def test_charts_are_edge_connected_components(case):
    _, mesh, a = case
    faces = a.mesh_faces
    # each chart is one edge-connected piece of the mesh ...
    fa, fb = atlas_mod._edge_face_pairs(faces)
    comp = atlas_mod._components(len(faces), fa, fb, a.face_chart)
    pairs = np.unique(np.stack([a.face_chart, comp], 1), axis=0)
    assert len(pairs) == a.n_charts == len(np.unique(comp))
    # ... and the atlas's own connectivity (seam vertices duplicated) gives exactly the charts
    conn = atlas_mod._face_charts_from_connectivity(a.faces, len(a.vertices))
    assert len(np.unique(np.stack([a.face_chart, conn], 1), axis=0)) == a.n_charts
    assert len(np.unique(conn)) == a.n_charts
    # one projection axis per chart: the faces' normals share a dominant signed axis
    n = mesh.face_normals
    lab = np.abs(n).argmax(1) * 2 + (n[np.arange(len(n)), np.abs(n).argmax(1)] < 0)
    assert len(np.unique(np.stack([a.face_chart, lab], 1), axis=0)) == a.n_charts


def test_fields_consistent(case):
    _, mesh, a = case
    assert a.info["uv_source"] == "fast" and a.info["n_charts"] == a.n_charts
    assert a.uv.min() >= 0 and a.uv.max() <= 1
    np.testing.assert_array_equal(a.mesh_faces, mesh.faces)  # same face order
    np.testing.assert_allclose(a.mesh_vertices[a.vmapping], a.vertices)
    assert (a.chart_id[a.mask] == a.face_chart[a.face_id[a.mask]]).all()
    assert (a.chart_id[~a.mask] == -1).all() and (a.area_mm2[~a.mask] == 0).all()
    b = a.barycentric[a.mask].astype(np.float64)
    np.testing.assert_allclose(b.sum(-1), 1.0, atol=1e-6)
    nrm = a.normal[a.mask].astype(np.float64)
    assert (np.einsum("nd,nd->n", nrm, mesh.face_normals[a.face_id[a.mask]]) > 0.5).all()


def test_gutters_separate_charts(case):
    # no texel of another chart within `padding` texels (Chebyshev) of any valid texel
    _, _, a = case
    pad = a.padding
    c = np.pad(a.chart_id, pad, constant_values=-1)
    H, W = a.H, a.W
    for dy in range(-pad, pad + 1):
        for dx in range(-pad, pad + 1):
            o = c[pad + dy:pad + dy + H, pad + dx:pad + dx + W]
            both = a.mask & (o >= 0)
            assert (o[both] == a.chart_id[both]).all()


def test_texel_density(case):
    name, mesh, a = case
    tpm = a.texels_per_mm
    assert a.n_valid / mesh.area == pytest.approx(tpm**2, rel=0.05)


def test_self_overlapping_chart_is_split():
    m, tpm = MESHES["helicoid"]()
    a = build_atlas(m, tpm, method="fast", use_mesh_uv=False)
    assert a.info["fast_label_charts"] == 1  # one +z chart before the overlap check
    assert a.info["fast_overlap_splits"] >= 1 and a.n_charts >= 2


def test_fixed_resolution_and_errors():
    m = builtin("sphere", 20.0, n_faces=1280)
    a = build_atlas(m, 2.0, resolution=128, method="fast")
    assert (a.H, a.W) == (128, 128)
    assert a.area_mm2.sum(dtype=np.float64) == pytest.approx(m.area, rel=1e-5)
    with pytest.raises(AtlasError, match=r"build_atlas\(\): texels_per_mm must fit the charts "
                                         r"into one 64x64 atlas; got a \d+x\d+ packing"):
        build_atlas(m, 1.75, resolution=64, method="fast")
    with pytest.raises(AtlasError, match=r"into one 64x64 atlas; got charts of about"):
        build_atlas(m, 50.0, resolution=64, method="fast")  # refused before packing
    with pytest.raises(AtlasError, match=r"method must be one of 'xatlas', 'fast', 'auto'; "
                                         r"got 'nope'"):
        build_atlas(m, 2.0, method="nope")


def test_auto_picks_by_face_count(monkeypatch):
    m = builtin("sphere", 20.0, n_faces=500)
    assert build_atlas(m, 2.0, method="auto").info["uv_source"] == "xatlas"
    monkeypatch.setattr(atlas_mod, "_AUTO_FAST_FACES", 100)
    assert build_atlas(m, 2.0, method="auto").info["uv_source"] == "fast"


def test_mesh_uvs_still_win():
    m = builtin("plane", 10.0, n_faces=200)
    m.visual = trimesh.visual.TextureVisuals(uv=(m.vertices[:, :2] + 5.0) / 10.0)
    assert build_atlas(m, 5.0, method="fast").info["uv_source"] == "mesh"


def test_operators_on_fast_atlas():
    m, tpm = MESHES["torus"]()
    a = build_atlas(m, 4.0, method="fast")
    P = op.vertex_to_texel(a, dtype=torch.float64)
    rows = torch.sparse.sum(P, dim=1).to_dense().numpy()
    np.testing.assert_allclose(rows[a.valid_index], 1.0, atol=1e-6)
    assert op.vertex_areas(a).sum().item() == pytest.approx(a.area_mm2.sum(dtype=np.float64),
                                                            rel=1e-5)
    table = op.seam_neighbour_table(a, 3)
    assert table.shape == (a.n_valid, 9)
    # a blurred constant stays constant across the seams
    f = torch.as_tensor(a.mask, dtype=torch.float64)[None, None]
    np.testing.assert_allclose(op.gather_windows(f, a, table).mean(-1).numpy(), 1.0)

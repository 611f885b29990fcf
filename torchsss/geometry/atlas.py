"""The texture atlas: a UV parametrization (xatlas, or the mesh's own UVs) rasterized to texels.

Texel convention: texel ``(i, j)`` (row, column) of an ``H x W`` map has its centre at
``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H`` (row 0 at the top, v up, as image files and
OBJ/glTF renderers expect). A texel is valid when its centre lies inside a triangle of the
atlas; it then carries that face, the barycentric coordinates of its centre, the 3D point (mm),
the interpolated normal (from the welded mesh, so smooth across seams), the chart id and the
surface area it covers (mm^2: the texel's footprint times the face's 3D-to-UV area ratio).

All :class:`Atlas` fields are numpy arrays (cheap to save, pickle and index); the operators in
:mod:`~torchsss.geometry.operators` turn
them into torch tensors. Per-texel maps are float32, vertices and
UVs float64.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.io.files import atomic_write

__all__ = ["Atlas", "AtlasError", "build_atlas", "rasterize", "chart_colors", "write_preview"]

ATLAS_FORMAT = 1
_MAX_TEXELS = 8192 * 8192
_EXPECTED_FILL = 0.5  # charts cover about half of a packed atlas (xatlas and fast)


class AtlasError(TorchSSSValueError):
    """An atlas that cannot be built or loaded; the message says why."""


@dataclass(frozen=True, eq=False)
class Atlas:
    """A mesh's texture atlas and its texel maps (numpy arrays; lengths in mm).

    Attributes:
        vertices: ``(V, 3)`` float64 atlas vertices in mm (seam vertices duplicated).
        faces: ``(F, 3)`` int64 indices into ``vertices`` (same face order as the mesh).
        uv: ``(V, 2)`` float64 in [0, 1].
        vmapping: ``(V,)`` int64, atlas vertex -> original (welded) vertex in ``mesh_vertices``.
        mask: ``(H, W)`` bool, valid texels.
        face_id: ``(H, W)`` int64 face per texel, -1 where invalid.
        barycentric: ``(H, W, 3)`` float32 of the texel centre w.r.t. ``faces[face_id]``.
        position: ``(H, W, 3)`` float32 3D point in mm.
        normal: ``(H, W, 3)`` float32 unit normal (zero where invalid).
        chart_id: ``(H, W)`` int64, -1 where invalid.
        area_mm2: ``(H, W)`` float32 surface area each texel covers (0 where invalid).
        mesh_vertices: ``(V0, 3)`` float64 welded original vertices (the global term's nodes).
        face_chart: ``(F,)`` int64 chart of each face.
        texels_per_mm: texel density asked for (texels per mm along the surface).
        padding: gutter width in texels between charts.
        info: build statistics (source of UVs, chart count, utilization, timings in s).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    vmapping: np.ndarray
    mask: np.ndarray
    face_id: np.ndarray
    barycentric: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    chart_id: np.ndarray
    area_mm2: np.ndarray
    mesh_vertices: np.ndarray
    face_chart: np.ndarray
    texels_per_mm: float = 0.0
    padding: int = 0
    info: dict = field(default_factory=dict)

    @property
    def H(self) -> int:
        return int(self.mask.shape[0])

    @property
    def W(self) -> int:
        return int(self.mask.shape[1])

    @property
    def n_valid(self) -> int:
        return int(self.mask.sum())

    @property
    def n_charts(self) -> int:
        return int(self.face_chart.max()) + 1 if len(self.face_chart) else 0

    @property
    def mesh_faces(self) -> np.ndarray:
        """``(F, 3)`` faces indexing ``mesh_vertices``."""
        return self.vmapping[self.faces]

    @property
    def valid_index(self) -> np.ndarray:
        """``(N_valid,)`` flat indices ``i * W + j`` of the valid texels, in row-major order
        (the order every per-valid-texel array uses)."""
        return np.flatnonzero(self.mask.reshape(-1))

    def __repr__(self) -> str:
        return (f"Atlas(H={self.H}, W={self.W}, valid={self.n_valid}, charts={self.n_charts}, "
                f"V={len(self.vertices)}, F={len(self.faces)}, "
                f"texels_per_mm={self.texels_per_mm:g}, padding={self.padding})")

    def save(self, path, compress: bool = False) -> None:
        """Write all fields to an ``.npz`` (atomically); ``info`` and scalars go in ``meta``."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        meta = {"format": ATLAS_FORMAT, "texels_per_mm": float(self.texels_per_mm),
                "padding": int(self.padding), "info": self.info}
        arrays["meta"] = np.array(json.dumps(meta))
        with atomic_write(path, "wb", suffix=".npz") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)

    @classmethod
    def load(cls, path) -> Atlas:
        """Read an atlas written by :meth:`save`; names the file and the missing/bad key."""
        p = Path(path)
        if not p.is_file():
            raise AtlasError(f"Atlas.load(): path must name an existing .npz; got {str(path)!r}")
        try:
            z = np.load(p, allow_pickle=False)
            data = {k: z[k] for k in z.files}
        except Exception as exc:
            raise AtlasError(f"Atlas.load(): {str(path)!r} is not a readable .npz: {exc}") from None
        names = [f.name for f in fields(cls) if f.name not in ("texels_per_mm", "padding", "info")]
        missing = [n for n in names + ["meta"] if n not in data]
        if missing:
            raise AtlasError(f"Atlas.load(): {str(path)!r} must hold keys {missing}; they are "
                             f"missing (has {sorted(data)})")
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != ATLAS_FORMAT:
            raise AtlasError(f"Atlas.load(): {str(path)!r} must be atlas format {ATLAS_FORMAT}; "
                             f"got {meta.get('format')!r}")
        H, W = data["mask"].shape
        for k in ("face_id", "chart_id", "area_mm2", "barycentric", "position", "normal"):
            if data[k].shape[:2] != (H, W):
                raise AtlasError(f"Atlas.load(): {str(path)!r} key {k!r} must have shape "
                                 f"({H}, {W}, ...); got {data[k].shape}")
        return cls(**{n: data[n] for n in names}, texels_per_mm=meta["texels_per_mm"],
                   padding=meta["padding"], info=meta.get("info", {}))


def _face_charts_from_connectivity(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Charts of a mesh's own UVs: faces connected through shared (UV-split) vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = len(faces)
    rows = np.repeat(np.arange(F), 3)
    inc = coo_matrix((np.ones(3 * F), (rows, faces.reshape(-1))), shape=(F, n_vertices)).tocsr()
    adj = inc @ inc.T
    _, labels = connected_components(adj, directed=False)
    return labels.astype(np.int64)


def _raster_candidates(uv: np.ndarray, faces: np.ndarray, H: int, W: int):
    """Every (texel, face) pair whose texel centre lies in the face's UV triangle (vectorized:
    per-face bounding boxes expanded with ``repeat_interleave``).

    Returns ``(t, fidx, score, lam)`` torch tensors: flat texel index, face, the minimum
    barycentric (> 0 strictly inside, ~0 on an edge) and the barycentrics ``(N, 3)``.
    """
    uvt = torch.as_tensor(np.asarray(uv, dtype=np.float64))
    f = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    # Texel-space coordinates: x = u W (columns), y = (1 - v) H (rows).
    px = torch.stack([uvt[:, 0] * W, (1.0 - uvt[:, 1]) * H], dim=1)
    tri = px[f]  # (F, 3, 2)
    lo = tri.min(dim=1).values
    hi = tri.max(dim=1).values
    # Texel centres c + 0.5 inside [lo, hi].
    j0 = torch.ceil(lo[:, 0] - 0.5).clamp(0, W - 1).long()
    j1 = torch.floor(hi[:, 0] - 0.5).clamp(-1, W - 1).long()
    i0 = torch.ceil(lo[:, 1] - 0.5).clamp(0, H - 1).long()
    i1 = torch.floor(hi[:, 1] - 0.5).clamp(-1, H - 1).long()
    nx = (j1 - j0 + 1).clamp(min=0)
    ny = (i1 - i0 + 1).clamp(min=0)
    count = nx * ny
    total = int(count.sum())
    if total == 0:
        e = torch.zeros(0, dtype=torch.int64)
        return e, e, torch.zeros(0, dtype=torch.float64), torch.zeros((0, 3), dtype=torch.float64)
    fidx = torch.repeat_interleave(torch.arange(len(f)), count)
    start = torch.cumsum(count, 0) - count
    k = torch.arange(total) - start[fidx]
    jj = j0[fidx] + k % nx[fidx]
    ii = i0[fidx] + torch.div(k, nx[fidx], rounding_mode="floor")
    x = jj.double() + 0.5
    y = ii.double() + 0.5
    a, b, c = tri[fidx, 0], tri[fidx, 1], tri[fidx, 2]
    # Barycentrics of (x, y) in triangle (a, b, c) (Cramer's rule on the 2x2 edge system).
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok_d = d.abs() > 1e-14
    d = torch.where(ok_d, d, torch.ones_like(d))
    l0 = ((b[:, 1] - c[:, 1]) * (x - c[:, 0]) + (c[:, 0] - b[:, 0]) * (y - c[:, 1])) / d
    l1 = ((c[:, 1] - a[:, 1]) * (x - c[:, 0]) + (a[:, 0] - c[:, 0]) * (y - c[:, 1])) / d
    l2 = 1.0 - l0 - l1
    score = torch.minimum(torch.minimum(l0, l1), l2)
    inside = ok_d & (score >= -1e-9)
    t = (ii * W + jj)[inside]
    lam = torch.stack([l0, l1, l2], dim=1)[inside]
    return t, fidx[inside], score[inside], lam


def _resolve_candidates(cand, H: int, W: int):
    """One face per texel from :func:`_raster_candidates`: deepest first, then lowest face id."""
    t, fin, score, lam = cand
    face_id = torch.full((H * W,), -1, dtype=torch.int64)
    bary = torch.zeros((H * W, 3), dtype=torch.float64)
    if len(t) == 0:
        return face_id.view(H, W).numpy(), bary.view(H, W, 3).numpy()
    best = torch.full((H * W,), -math.inf, dtype=torch.float64).scatter_reduce(
        0, t, score, reduce="amax")
    cand = score >= best[t]
    big = torch.iinfo(torch.int64).max
    first = torch.full((H * W,), big, dtype=torch.int64).scatter_reduce(
        0, t[cand], fin[cand], reduce="amin")
    win = cand & (fin == first[t])
    face_id[t[win]] = fin[win]
    lam = lam[win].clamp(min=0.0)
    bary[t[win]] = lam / lam.sum(dim=1, keepdim=True)
    return face_id.view(H, W).numpy(), bary.view(H, W, 3).numpy()


def rasterize(uv: np.ndarray, faces: np.ndarray, H: int, W: int):
    """Rasterize UV triangles at texel centres (vectorized in torch, no per-texel loop).

    Args:
        uv: ``(V, 2)`` in [0, 1]; faces: ``(F, 3)``; H, W: the grid.

    Returns:
        ``(face_id (H, W) int64 (-1 empty), barycentric (H, W, 3) float64)``. A centre on an edge
        shared by two faces goes to the face where it lies deepest (largest minimum barycentric),
        ties to the lower face id, so every texel has exactly one face.
    """
    return _resolve_candidates(_raster_candidates(uv, faces, H, W), H, W)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a (welded) mesh."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 * area * n
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-300)


def _xatlas(verts, faces, texels_per_mm, padding, resolution, max_iterations):
    import xatlas

    a = xatlas.Atlas()
    a.add_mesh(np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(faces, np.uint32))
    co = xatlas.ChartOptions()
    if max_iterations is not None:
        co.max_iterations = int(max_iterations)
    po = xatlas.PackOptions()
    po.padding = int(padding)
    po.texels_per_unit = float(texels_per_mm)
    po.resolution = int(resolution or 0)
    a.generate(co, po)
    if a.atlas_count != 1:
        raise AtlasError(
            f"build_atlas(): texels_per_mm must fit the charts into one {resolution}x{resolution}"
            f" atlas; got {a.atlas_count} atlases at texels_per_mm={texels_per_mm:g} (lower it, "
            f"or raise resolution)"
        )
    vmapping, indices, uvs = a[0]
    _, chart = a.get_mesh_vertex_assignment(0)
    face_chart = np.asarray(chart, np.int64)[np.asarray(indices, np.int64)[:, 0]]
    info = {"uv_source": "xatlas", "xatlas_charts": int(a.chart_count),
            "xatlas_utilization": float(a.utilization)}
    return (np.asarray(vmapping, np.int64), np.asarray(indices, np.int64),
            np.asarray(uvs, np.float64), face_chart, int(a.height), int(a.width), info)


# In-plane axes (u, v) for a face whose dominant normal axis is x, y or z, right-handed so a face
# with a positive normal component projects counter-clockwise (v up); swapped for a negative one.
_PLANE_AXES = np.array([[1, 2], [2, 0], [0, 1]])
_FAST_MIN_FILL = 0.5      # split a chart whose area fills less of its bounding box than this
_FAST_MIN_SPLIT_TEXELS = 16.0  # ... unless its box is at most this many texels on a side
_FAST_MAX_ROUNDS = 64
_AUTO_FAST_FACES = 50_000  # method="auto": "fast" at or above this many faces, else "xatlas"


def _edge_face_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge (consecutive faces around a non-manifold edge)."""
    F = len(faces)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = e[:, 0] * (int(faces.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    fof = np.repeat(np.arange(F), 3)[order]
    return fof[same], fof[same + 1]


def _components(n: int, fa: np.ndarray, fb: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Connected components of faces through shared edges whose two faces share ``group``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    keep = group[fa] == group[fb]
    g = coo_matrix((np.ones(int(keep.sum())), (fa[keep], fb[keep])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return lab.astype(np.int64)


def _group_min_max(keys: np.ndarray, vals: np.ndarray, n: int):
    """Per-group min and max of ``vals`` ``(N, D)`` (every group in ``range(n)`` non-empty)."""
    order = np.argsort(keys, kind="stable")
    starts = np.searchsorted(keys[order], np.arange(n))
    v = vals[order]
    return np.minimum.reduceat(v, starts, axis=0), np.maximum.reduceat(v, starts, axis=0)


def _chart_frames(chart: np.ndarray, proj: np.ndarray, a3: np.ndarray, texels_per_mm: float):
    """Each chart's projected corners in texels: isotropically scaled so the chart's texel area
    is ``texels_per_mm^2`` times its 3D area, rotated to its principal axes (lying flat), and
    shifted to start at 0. Returns ``(loc (F, 3, 2), w, h, fill, n_faces)`` per chart."""
    n = int(chart.max()) + 1
    e1, e2 = proj[:, 1] - proj[:, 0], proj[:, 2] - proj[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    A3 = np.bincount(chart, a3, n)
    A2 = np.bincount(chart, a2, n)
    ratio = np.where(A2 > 0, A3 / np.where(A2 > 0, A2, 1.0), 1.0).clip(1.0, 3.0)
    scale = texels_per_mm * np.sqrt(ratio)
    # principal axes of the area-weighted face centroids
    c = proj.mean(axis=1)
    wgt = a2 + 1e-300
    sw = np.bincount(chart, wgt, n)
    mx = np.bincount(chart, wgt * c[:, 0], n) / sw
    my = np.bincount(chart, wgt * c[:, 1], n) / sw
    dx, dy = c[:, 0] - mx[chart], c[:, 1] - my[chart]
    cxx = np.bincount(chart, wgt * dx * dx, n)
    cyy = np.bincount(chart, wgt * dy * dy, n)
    cxy = np.bincount(chart, wgt * dx * dy, n)
    theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    keys = np.repeat(chart, 3)

    def frame(th):
        co, si, sc = np.cos(th)[chart, None], np.sin(th)[chart, None], scale[chart, None]
        x = (co * proj[..., 0] + si * proj[..., 1]) * sc  # rotation by -th: orientation kept
        y = (-si * proj[..., 0] + co * proj[..., 1]) * sc
        xy = np.stack([x, y], -1)
        lo, hi = _group_min_max(keys, xy.reshape(-1, 2), n)
        return xy, lo, hi

    # the principal axes or the projection's own axes, whichever gives the smaller box
    _, lo0, hi0 = frame(np.zeros(n))
    _, lo1, hi1 = frame(theta)
    theta = np.where(np.prod(hi1 - lo1, axis=1) < np.prod(hi0 - lo0, axis=1), theta, 0.0)
    lo, hi = np.where((theta == 0)[:, None], lo0, lo1), np.where((theta == 0)[:, None], hi0, hi1)
    tall = (hi[:, 1] - lo[:, 1]) > (hi[:, 0] - lo[:, 0])
    xy, lo, hi = frame(theta + tall * (0.5 * np.pi))
    loc = xy - lo[chart][:, None, :]
    w, h = hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1]
    fill = A2 * scale**2 / np.maximum(w * h, 1e-300)
    return loc, w, h, fill, np.bincount(chart, minlength=n)


def _split_charts(chart, split, loc, fa, fb):
    """Bisect the charts flagged in ``split`` across the longer side of their face-centroid
    range, then re-split everything into edge-connected components."""
    n = int(chart.max()) + 1
    c = loc.mean(axis=1)
    lo, hi = _group_min_max(chart, c, n)
    ax = ((hi - lo)[:, 1] > (hi - lo)[:, 0]).astype(np.int64)
    mid = 0.5 * (lo + hi)[np.arange(n), ax]
    side = c[np.arange(len(chart)), ax[chart]] > mid[chart]
    group = chart * 2 + (side & split[chart])
    return _components(len(chart), fa, fb, group)


def _shelf_pack(bw: np.ndarray, bh: np.ndarray, width: int):
    """First-fit decreasing-height shelf packing of integer boxes into a strip ``width`` wide.
    Returns ``(ox, oy, used_w, used_h)``; a Python loop over charts (not faces)."""
    order = np.argsort(-bh, kind="stable")
    ox = np.zeros(len(bw), np.int64)
    oy = np.zeros(len(bw), np.int64)
    shelf_y, shelf_h, shelf_x = [], [], []
    top = 0
    for c in order.tolist():
        w, h = int(bw[c]), int(bh[c])
        for s in range(len(shelf_x)):
            if shelf_x[s] + w <= width and h <= shelf_h[s]:
                break
        else:
            shelf_y.append(top)
            shelf_h.append(h)
            shelf_x.append(0)
            top += h
            s = len(shelf_x) - 1
        ox[c], oy[c] = shelf_x[s], shelf_y[s]
        shelf_x[s] += w
    used_w = int((ox + bw).max()) if len(bw) else 0
    return ox, oy, used_w, top


def _fast_pack(w, h, padding, resolution, texels_per_mm):
    """Pack chart boxes (``ceil`` of their size + 1 + the gutter, so at least ``padding`` empty
    texels separate two charts) into one atlas. Returns ``(ox, oy, H, W)``: a chart's
    texel-space origin is ``(ox + padding, oy + padding)``."""
    bw = np.ceil(w).astype(np.int64) + 1 + padding
    bh = np.ceil(h).astype(np.int64) + 1 + padding
    if resolution is not None:
        ox, oy, used_w, used_h = _shelf_pack(bw, bh, resolution - padding)
        if used_h + padding > resolution or used_w + padding > resolution:
            raise AtlasError(
                f"build_atlas(): texels_per_mm must fit the charts into one {resolution}x"
                f"{resolution} atlas; got a {used_w + padding}x{used_h + padding} packing at "
                f"texels_per_mm={texels_per_mm:g} (lower it, or raise resolution)")
        return ox, oy, resolution, resolution
    side = max(int(bw.max()), int(math.ceil(math.sqrt(float((bw * bh).sum())))))
    while True:
        ox, oy, used_w, used_h = _shelf_pack(bw, bh, side)
        if used_h <= side:
            return ox, oy, used_h + padding, used_w + padding
        side = int(math.ceil(side * 1.03))


def _conflict_charts(cand, chart: np.ndarray, H: int, W: int) -> np.ndarray:
    """Charts with a texel centre strictly inside two of their faces (a self-overlapping
    projection), from :func:`_raster_candidates`."""
    t, fin, score, _ = cand
    strict = score > 1e-7
    ts = t[strict]
    cnt = torch.bincount(ts, minlength=H * W)
    bad = fin[strict][cnt[ts] > 1].numpy()
    return np.unique(chart[bad])


def _fast(verts, faces, texels_per_mm, padding, resolution):
    """The built-in parametrizer (``method="fast"``): see :func:`build_atlas`."""
    F = len(faces)
    tri = verts[faces]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a3 = 0.5 * np.linalg.norm(cr, axis=1)
    axis = np.abs(cr).argmax(axis=1)
    neg = cr[np.arange(F), axis] < 0
    ia = _PLANE_AXES[axis]
    ia = np.where(neg[:, None], ia[:, ::-1], ia)
    proj = np.take_along_axis(tri, np.repeat(ia[:, None, :], 3, axis=1), axis=2)  # (F, 3, 2)
    fa, fb = _edge_face_pairs(faces)
    chart = _components(F, fa, fb, axis * 2 + neg)
    n_label_charts = int(chart.max()) + 1
    n_fill_splits = n_overlap_splits = 0
    V = len(verts)
    for _ in range(_FAST_MAX_ROUNDS):
        loc, w, h, fill, nf = _chart_frames(chart, proj, a3, texels_per_mm)
        split = (fill < _FAST_MIN_FILL) & (np.maximum(w, h) > _FAST_MIN_SPLIT_TEXELS) & (nf > 1)
        if split.any():
            n_fill_splits += int(split.sum())
            chart = _split_charts(chart, split, loc, fa, fb)
            continue
        ox, oy, H, W = _fast_pack(w, h, padding, resolution, texels_per_mm)
        if H * W > _MAX_TEXELS:
            raise AtlasError(f"build_atlas(): the atlas must have at most {_MAX_TEXELS} texels; "
                             f"got {H}x{W} at texels_per_mm={texels_per_mm:g}")
        # texel space: x = column, y = row (down); the chart's v axis points up
        x = loc[..., 0] + (ox + padding)[chart, None]
        y = (h[chart, None] - loc[..., 1]) + (oy + padding)[chart, None]
        key = (np.repeat(chart, 3) * V + faces.reshape(-1))
        ukey, first, inv = np.unique(key, return_index=True, return_inverse=True)
        uv = np.stack([x.reshape(-1)[first] / W, 1.0 - y.reshape(-1)[first] / H], axis=1)
        afaces = inv.reshape(F, 3).astype(np.int64)
        t_r = time.perf_counter()
        cand = _raster_candidates(uv, afaces, H, W)
        bad = _conflict_charts(cand, chart, H, W)
        if len(bad) == 0:
            face_id, bary = _resolve_candidates(cand, H, W)
            raster_s = time.perf_counter() - t_r
            break
        n_overlap_splits += len(bad)
        split = np.zeros(int(chart.max()) + 1, bool)
        split[bad] = True
        chart = _split_charts(chart, split, loc, fa, fb)
    else:
        raise AtlasError(f"build_atlas(): the fast parametrization must separate every "
                         f"self-overlapping chart within {_FAST_MAX_ROUNDS} rounds; it did not "
                         f"(use method='xatlas')")
    info = {"uv_source": "fast", "fast_label_charts": n_label_charts,
            "fast_fill_splits": n_fill_splits, "fast_overlap_splits": n_overlap_splits}
    return ((ukey % V).astype(np.int64), afaces, uv.clip(0.0, 1.0), chart, H, W, info,
            (face_id, bary), raster_s)


def _check_size(fn: str, texels_per_mm: float, area_mm2: float, resolution: int | None) -> None:
    """Refuse a density whose atlas could not be built, before the parametrizer runs (xatlas
    segfaults or runs for minutes at gigabytes on such input).

    The charts alone need ``texels_per_mm^2 * area`` texels; packed they fill about
    ``_EXPECTED_FILL`` of the atlas. With ``resolution`` the charts must fit its square."""
    need = texels_per_mm**2 * area_mm2
    if resolution is not None:
        if need > resolution * resolution:
            raise AtlasError(
                f"{fn}(): texels_per_mm must fit the charts into one {resolution}x{resolution} "
                f"atlas; got charts of about {need:.4g} texels ({area_mm2:.6g} mm^2 at "
                f"texels_per_mm={texels_per_mm:g}), more than its {resolution * resolution} "
                f"(at most texels_per_mm={resolution / math.sqrt(area_mm2):.4g})")
        return
    est = need / _EXPECTED_FILL
    if est > _MAX_TEXELS:
        raise AtlasError(
            f"{fn}(): the atlas must have at most {_MAX_TEXELS} texels; got an estimated "
            f"{est:.4g} (texels_per_mm={texels_per_mm:g}^2 x {area_mm2:.6g} mm^2 / "
            f"{_EXPECTED_FILL:g} fill); lower texels_per_mm to at most "
            f"{math.sqrt(_MAX_TEXELS * _EXPECTED_FILL / area_mm2):.4g}")


def _uv_conflicts(uv: np.ndarray, faces: np.ndarray, cand, H: int, W: int) -> tuple[int, int]:
    """Problems of a mesh's own UVs: ``(n_folds, n_texels)``.

    ``n_folds``: edges shared by two faces (same two UV vertices) whose opposite vertices lie
    strictly on the same side of the edge in UV, i.e. one triangle flipped over the other
    (mirrored UVs within a chart; exact, whatever the texel size). ``n_texels``: texel centres
    strictly inside two faces (overlapping or mirrored charts; overlaps finer than a texel
    claim none)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    opp = faces[:, [2, 0, 1]].reshape(-1)
    key = e[:, 0] * (int(faces.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    ia, ib = order[same], order[same + 1]
    p0, p1 = uv[e[ia, 0]], uv[e[ia, 1]]
    d = p1 - p0

    def side(q):
        r = q - p0
        return d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0]

    sa, sb = side(uv[opp[ia]]), side(uv[opp[ib]])
    tol = 1e-12 * max(1.0, float(np.abs(d).max()) if len(d) else 1.0) ** 2
    n_folds = int(((sa * sb > 0) & (np.abs(sa) > tol) & (np.abs(sb) > tol)).sum())
    t, _, score, _ = cand
    ts = t[score > 1e-7]
    n_texels = int((torch.bincount(ts, minlength=H * W) > 1).sum()) if len(ts) else 0
    return n_folds, n_texels


def _chart_area_fix(face_id, mask, face_chart, ratio, a3):
    """Per valid texel (row-major) its area in mm^2 such that each chart's texels sum to the
    chart's 3D area: the raw area (footprint x the face's 3D/texel ratio), plus the chart's
    deficit spread over its border texels in proportion to their raw area (uniformly over the
    whole chart when the border alone would go negative).

    Returns ``(texel_area (N,), scales (n_charts, 2))``: per chart the raw sum (0: no texel) and
    the factor applied to its border texels."""
    H, W = mask.shape
    n_ch = int(face_chart.max()) + 1
    chart = np.full((H + 2, W + 2), -1, np.int64)
    chart[1:-1, 1:-1][mask] = face_chart[face_id[mask]]
    c = chart[1:-1, 1:-1]
    border = np.zeros((H, W), bool)
    for di, dj in ((0, 1), (2, 1), (1, 0), (1, 2)):
        border |= chart[di:di + H, dj:dj + W] != c
    fid = face_id[mask]
    tc = face_chart[fid]
    raw = ratio[fid]
    bd = border[mask]
    got = np.bincount(tc, raw, n_ch)
    got_b = np.bincount(tc[bd], raw[bd], n_ch)
    want = np.bincount(face_chart, a3, n_ch)
    deficit = want - got
    with np.errstate(divide="ignore", invalid="ignore"):
        f_border = np.where(got_b > 0, 1.0 + deficit / got_b, np.nan)
        f_all = np.where(got > 0, want / got, 1.0)
    uniform = ~(f_border >= 0)  # no border texel, or a surplus larger than the border holds
    area = np.where(bd, raw * np.where(uniform, f_all, f_border)[tc],
                    raw * np.where(uniform, f_all, 1.0)[tc])
    return area, np.stack([got, np.where(uniform, f_all, f_border)], 1)


def build_atlas(mesh, texels_per_mm: float, padding: int = 2, *, resolution: int | None = None,
                use_mesh_uv: bool = True, max_iterations: int | None = None,
                method: str = "xatlas") -> Atlas:
    """Parametrize a mesh and rasterize its atlas into texel maps.

    Args:
        mesh: a ``trimesh.Trimesh`` in mm (see :func:`torchsss.geometry.mesh.load_mesh`).
        texels_per_mm: texel density along the surface (texels per mm).
        padding: gutter between charts, in texels (xatlas and fast).
        resolution: force a square ``resolution x resolution`` grid (the charts are packed into
            it; raises if ``texels_per_mm`` does not fit); default: the size the packer needs, or
            for the mesh's own UVs ``ceil(texels_per_mm * sqrt(area_3d / area_uv))``.
        use_mesh_uv: keep the mesh's own UVs (``mesh.visual.uv``) when it has them.
        max_iterations: xatlas chart-growing iterations (``ChartOptions.max_iterations``).
        method: parametrizer for a mesh without UVs: ``"xatlas"`` (default), ``"fast"`` (the
            built-in one: faces grouped by the dominant axis of their normal, charts = edge-
            connected groups, each projected on its axis plane, scaled so its texel area is
            ``texels_per_mm^2`` times its 3D area, split where it fills less than half its box or
            overlaps itself, shelf-packed; seconds on 100k faces where xatlas takes tens), or
            ``"auto"`` (``"fast"`` from 50,000 faces up, else ``"xatlas"``).

    Returns:
        :class:`Atlas`.
    """
    from torchsss.geometry.mesh import weld

    fn = "build_atlas"
    if not (isinstance(texels_per_mm, (int, float)) and math.isfinite(texels_per_mm)
            and texels_per_mm > 0):
        raise AtlasError(f"{fn}(): texels_per_mm must be a finite number > 0; got "
                         f"{texels_per_mm!r}")
    if not (isinstance(padding, int) and padding >= 0):
        raise AtlasError(f"{fn}(): padding must be an int >= 0; got {padding!r}")
    if resolution is not None and not (isinstance(resolution, int) and 8 <= resolution <= 8192):
        raise AtlasError(f"{fn}(): resolution must be None or an int in [8, 8192]; got "
                         f"{resolution!r}")
    verts = np.asarray(getattr(mesh, "vertices", None), dtype=np.float64)
    mfaces = np.asarray(getattr(mesh, "faces", None), dtype=np.int64)
    if verts.ndim != 2 or verts.shape[-1] != 3 or mfaces.ndim != 2 or len(mfaces) == 0:
        raise AtlasError(f"{fn}(): mesh must be a triangle mesh with vertices (V, 3) and faces "
                         f"(F, 3); got {type(mesh).__name__}")
    if not np.isfinite(verts).all():
        raise AtlasError(f"{fn}(): mesh vertices must be finite; got non-finite values")
    if method not in ("xatlas", "fast", "auto"):
        raise AtlasError(f"{fn}(): method must be one of 'xatlas', 'fast', 'auto'; got "
                         f"{method!r}")
    if method == "auto":
        method = "fast" if len(mfaces) >= _AUTO_FAST_FACES else "xatlas"
    if not ((mfaces >= 0).all() and (mfaces < len(verts)).all()):
        raise AtlasError(f"{fn}(): mesh faces must index its {len(verts)} vertices; got indices "
                         f"in [{mfaces.min()}, {mfaces.max()}]")
    face_a3 = 0.5 * np.linalg.norm(np.cross(verts[mfaces[:, 1]] - verts[mfaces[:, 0]],
                                            verts[mfaces[:, 2]] - verts[mfaces[:, 0]]), axis=1)
    raster = None
    raster_s = 0.0
    t0 = time.perf_counter()
    mesh_uv = getattr(getattr(mesh, "visual", None), "uv", None)
    if use_mesh_uv and mesh_uv is not None and len(mesh_uv) == len(verts):
        uv = np.asarray(mesh_uv, dtype=np.float64)
        if not np.isfinite(uv).all() or uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
            raise AtlasError(f"{fn}(): mesh UVs must be finite and lie in [0, 1]; got range "
                             f"[{np.nanmin(uv):g}, {np.nanmax(uv):g}] (pass use_mesh_uv=False "
                             f"to parametrize with xatlas)")
        uv = uv.clip(0.0, 1.0)
        faces = mfaces
        atlas_verts = verts
        face_chart = _face_charts_from_connectivity(faces, len(verts))
        e1, e2 = uv[faces[:, 1]] - uv[faces[:, 0]], uv[faces[:, 2]] - uv[faces[:, 0]]
        a_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        a_3d = float(face_a3.sum())
        if a_uv <= 0:
            raise AtlasError(f"{fn}(): mesh UVs must cover a non-zero area; got 0")
        side = texels_per_mm * math.sqrt(a_3d / a_uv)
        if resolution is None and side * side > _MAX_TEXELS:
            raise AtlasError(f"{fn}(): the atlas must have at most {_MAX_TEXELS} texels; got "
                             f"about {side * side:.4g} (a {math.ceil(side)}-texel square for the "
                             f"mesh UVs at texels_per_mm={texels_per_mm:g}); lower "
                             f"texels_per_mm to at most {texels_per_mm * 8192 / side:.4g}")
        H = W = resolution or int(math.ceil(side))
        t_r = time.perf_counter()
        cand = _raster_candidates(uv, faces, H, W)
        n_folds, n_twice = _uv_conflicts(uv, faces, cand, H, W)
        if n_folds or n_twice:
            raise AtlasError(
                f"{fn}(): mesh UVs must not overlap themselves; got {n_folds} folded edges (a UV "
                f"triangle flipped over its neighbour, e.g. mirrored UVs) and {n_twice} texels "
                f"claimed by two faces (overlapping or mirrored charts) in the {W}x{H} atlas "
                f"(pass use_mesh_uv=False to parametrize the mesh anew)")
        raster = _resolve_candidates(cand, H, W)
        raster_s = time.perf_counter() - t_r
        mesh_vertices, _, vmapping = weld(verts, faces)
        info = {"uv_source": "mesh", "n_charts": int(face_chart.max()) + 1}
    elif method == "fast":
        _check_size(fn, float(texels_per_mm), float(face_a3.sum()), resolution)
        wv, wf, _ = weld(verts, mfaces)
        vmap0, faces, uv, face_chart, H, W, info, raster, raster_s = _fast(
            wv, wf, texels_per_mm, padding, resolution)
        info["n_charts"] = int(face_chart.max()) + 1
        vmapping = vmap0
        mesh_vertices = wv
        atlas_verts = wv[vmapping]
    else:
        _check_size(fn, float(texels_per_mm), float(face_a3.sum()), resolution)
        wv, wf, _ = weld(verts, mfaces)
        vmap0, faces, uv, face_chart, H, W, info = _xatlas(
            wv, wf, texels_per_mm, padding, resolution, max_iterations)
        vmapping = vmap0
        mesh_vertices = wv
        atlas_verts = wv[vmapping]
    if H * W > _MAX_TEXELS:
        raise AtlasError(f"{fn}(): the atlas must have at most {_MAX_TEXELS} texels; got "
                         f"{H}x{W} at texels_per_mm={texels_per_mm:g}")
    t1 = time.perf_counter() - raster_s  # fast and mesh UVs rasterize while checking overlaps
    mesh_faces = vmapping[faces]

    face_id, bary = raster if raster is not None else rasterize(uv, faces, H, W)
    mask = face_id >= 0
    fid = face_id[mask]
    lam = bary[mask]
    tri = atlas_verts[faces[fid]]  # (N, 3, 3)
    pos = np.einsum("nk,nkd->nd", lam, tri)
    vn = _vertex_normals(mesh_vertices, mesh_faces)
    nrm = np.einsum("nk,nkd->nd", lam, vn[mesh_faces[fid]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    # Area per texel: texel footprint (1 texel^2) times the face's 3D-to-texel area ratio.
    v3 = atlas_verts[faces]
    a3 = 0.5 * np.linalg.norm(np.cross(v3[:, 1] - v3[:, 0], v3[:, 2] - v3[:, 0]), axis=1)
    p2 = uv[faces] * np.array([W, H], dtype=np.float64)
    e1, e2 = p2[:, 1] - p2[:, 0], p2[:, 2] - p2[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    ratio = np.where(a2 > 0, a3 / np.where(a2 > 0, a2, 1.0), 0.0)
    # Texel centres sample each chart's interior: the strip between a chart's outermost texel
    # centres and its edge (up to half a texel wide) belongs to no texel, so the sum came out
    # low (-1.35% on a thin slab at 8 texels/mm with xatlas). Give each chart's missing area to
    # its border texels (valid texels with a 4-neighbour outside the chart), in proportion to
    # their area, so each chart sums to its 3D area exactly while interior texels keep their
    # footprint (a peaked field integrates as before). Uniform over the chart if the border
    # cannot absorb a surplus.
    texel_area, scales = _chart_area_fix(face_id, mask, face_chart, ratio, a3)
    hit = scales[:, 0] > 0
    info["area_border_scale"] = ([round(float(scales[hit, 1].min()), 6),
                                  round(float(scales[hit, 1].max()), 6)] if hit.any()
                                 else [1.0, 1.0])
    want = np.bincount(face_chart, a3, int(face_chart.max()) + 1)
    info["area_unrasterized_mm2"] = float(want[~hit].sum())  # charts that got no texel

    def full(vals, width, dtype, fill=0):
        out = np.full((H, W, width) if width else (H, W), fill, dtype=dtype)
        out[mask] = vals
        return out

    t2 = time.perf_counter()
    info.update({"H": H, "W": W, "n_valid": int(mask.sum()), "coverage": float(mask.mean()),
                 "parametrize_s": round(t1 - t0, 4), "rasterize_s": round(t2 - t1, 4)})
    return Atlas(
        vertices=atlas_verts,
        faces=faces,
        uv=uv,
        vmapping=vmapping,
        mask=mask,
        face_id=face_id,
        barycentric=full(lam, 3, np.float32),
        position=full(pos, 3, np.float32),
        normal=full(nrm, 3, np.float32),
        chart_id=full(face_chart[fid], 0, np.int64, -1),
        area_mm2=full(texel_area, 0, np.float32),
        mesh_vertices=mesh_vertices,
        face_chart=face_chart,
        texels_per_mm=float(texels_per_mm),
        padding=int(padding),
        info=info,
    )


def chart_colors(atlas: Atlas) -> np.ndarray:
    """A ``(3, H, W)`` float image in [0, 1]: one colour per chart (golden-ratio hues), shaded
    by the normal so the shape reads; gutters black."""
    import matplotlib.colors as mcolors

    c = atlas.chart_id
    hue = np.mod(np.maximum(c, 0) * 0.6180339887, 1.0)
    sat = 0.45 + 0.4 * np.mod(np.maximum(c, 0) * 0.3819660113, 1.0)
    shade = 0.65 + 0.35 * np.abs(atlas.normal[..., 2])
    rgb = mcolors.hsv_to_rgb(np.stack([hue, sat, shade], -1))
    rgb[~atlas.mask] = 0.0
    return rgb.transpose(2, 0, 1).astype(np.float32)


def write_preview(atlas: Atlas, path) -> None:
    """Write :func:`chart_colors` as a PNG (atomically)."""
    from torchsss.io.exr import write_png_preview

    write_png_preview(path, chart_colors(atlas), method="clamp", auto=False, srgb=False)

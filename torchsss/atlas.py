"""The texture atlas: a UV parametrization (xatlas, or the mesh's own UVs) rasterized to texels.

Texel convention: texel ``(i, j)`` (row, column) of an ``H x W`` map has its centre at
``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H`` (row 0 at the top, v up, as image files and
OBJ/glTF renderers expect). A texel is valid when its centre lies inside a triangle of the
atlas; it then carries that face, the barycentric coordinates of its centre, the 3D point (mm),
the interpolated normal (from the welded mesh, so smooth across seams), the chart id and the
surface area it covers (mm^2: the texel's footprint times the face's 3D-to-UV area ratio).

All :class:`Atlas` fields are numpy arrays (cheap to save, pickle and index); the operators in
:mod:`torchsss.operators` turn them into torch tensors. Per-texel maps are float32, vertices and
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
from torchsss.fileio import atomic_write

__all__ = ["Atlas", "AtlasError", "build_atlas", "rasterize", "chart_colors", "write_preview"]

ATLAS_FORMAT = 1
_MAX_TEXELS = 8192 * 8192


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


def rasterize(uv: np.ndarray, faces: np.ndarray, H: int, W: int):
    """Rasterize UV triangles at texel centres (vectorized in torch, no per-texel loop).

    Args:
        uv: ``(V, 2)`` in [0, 1]; faces: ``(F, 3)``; H, W: the grid.

    Returns:
        ``(face_id (H, W) int64 (-1 empty), barycentric (H, W, 3) float64)``. A centre on an edge
        shared by two faces goes to the face where it lies deepest (largest minimum barycentric),
        ties to the lower face id, so every texel has exactly one face.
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
    face_id = torch.full((H * W,), -1, dtype=torch.int64)
    bary = torch.zeros((H * W, 3), dtype=torch.float64)
    if total == 0:
        return face_id.view(H, W).numpy(), bary.view(H, W, 3).numpy()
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
    score = score[inside]
    fin = fidx[inside]
    lam = torch.stack([l0, l1, l2], dim=1)[inside]
    # One face per texel: deepest first, then the lowest face id.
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


def build_atlas(mesh, texels_per_mm: float, padding: int = 2, *, resolution: int | None = None,
                use_mesh_uv: bool = True, max_iterations: int | None = None) -> Atlas:
    """Parametrize a mesh and rasterize its atlas into texel maps.

    Args:
        mesh: a ``trimesh.Trimesh`` in mm (see :func:`torchsss.mesh.load_mesh`).
        texels_per_mm: texel density along the surface (texels per mm).
        padding: gutter between charts, in texels (xatlas only).
        resolution: force a square ``resolution x resolution`` grid (xatlas packs into it and
            raises if ``texels_per_mm`` does not fit); default: the size xatlas needs, or for
            the mesh's own UVs ``ceil(texels_per_mm * sqrt(area_3d / area_uv))``.
        use_mesh_uv: keep the mesh's own UVs (``mesh.visual.uv``) when it has them.
        max_iterations: xatlas chart-growing iterations (``ChartOptions.max_iterations``).

    Returns:
        :class:`Atlas`.
    """
    from torchsss.mesh import weld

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
        a_3d = 0.5 * np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                             verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1).sum()
        if a_uv <= 0:
            raise AtlasError(f"{fn}(): mesh UVs must cover a non-zero area; got 0")
        H = W = resolution or int(math.ceil(texels_per_mm * math.sqrt(a_3d / a_uv)))
        mesh_vertices, _, vmapping = weld(verts, faces)
        info = {"uv_source": "mesh", "n_charts": int(face_chart.max()) + 1}
    else:
        wv, wf, _ = weld(verts, mfaces)
        vmap0, faces, uv, face_chart, H, W, info = _xatlas(
            wv, wf, texels_per_mm, padding, resolution, max_iterations)
        vmapping = vmap0
        mesh_vertices = wv
        atlas_verts = wv[vmapping]
    if H * W > _MAX_TEXELS:
        raise AtlasError(f"{fn}(): the atlas must have at most {_MAX_TEXELS} texels; got "
                         f"{H}x{W} at texels_per_mm={texels_per_mm:g}")
    t1 = time.perf_counter()
    mesh_faces = vmapping[faces]

    face_id, bary = rasterize(uv, faces, H, W)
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
        area_mm2=full(ratio[fid], 0, np.float32),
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
    from torchsss.io import write_png_preview

    write_png_preview(path, chart_colors(atlas), method="clamp", auto=False, srgb=False)

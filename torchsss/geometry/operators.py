"""Surface operators between mesh vertices and atlas texels, and surface neighbourhoods.

- ``P = vertex_to_texel(atlas)``: ``(H*W, V)`` sparse, barycentric interpolation of a vertex
  field to texel centres (rows of invalid texels are empty).
- ``Q = texel_to_vertex(atlas)``: ``(V, H*W)`` sparse, the area-weighted gather
  ``Q = P^T diag(area_mm2)``: for a flux density ``E`` per texel (per mm^2), ``Q E`` is the flux
  each vertex collects, and ``<Q E, g> = <E, P g>_area`` (the adjoint of ``P`` in the
  area-weighted texel inner product).
- ``seam_neighbour_table(atlas, k)``: per valid texel, its ``k x k`` window as indices of valid
  texels, crossing chart seams through the nearest valid texel in 3D.
- ``vertex_pairs(vertices, radius)``: vertex pairs within a radius (cKDTree), with Euclidean and
  approximate geodesic (mesh-graph shortest path) distances.
- ``gutter_index`` / ``dilate_gutters``: fill gutter texels from the nearest valid texel so
  bilinear lookups and kernels near chart edges read valid data.

``V`` is the number of welded mesh vertices (``atlas.mesh_vertices``) by default, so a vertex
field is continuous across UV seams; ``welded=False`` gives the seam-split atlas vertices.
Sparse tensors are COO, coalesced; ``torch.sparse.mm(P, x)`` is differentiable in ``x``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError

__all__ = [
    "vertex_to_texel",
    "texel_to_vertex",
    "vertex_areas",
    "seam_neighbour_table",
    "gather_windows",
    "texture_to_valid",
    "valid_to_texture",
    "VertexPairs",
    "vertex_pairs",
    "gutter_index",
    "dilate_gutters",
    "face_jacobians",
]


def _check_atlas(fn: str, atlas) -> None:
    for name in ("mask", "face_id", "barycentric", "faces", "vmapping", "area_mm2"):
        if not hasattr(atlas, name):
            raise TorchSSSValueError(f"{fn}(): atlas must be a torchsss.geometry.atlas.Atlas; got "
                                     f"{type(atlas).__name__} without {name!r}")


def _corner_entries(atlas, welded: bool):
    """(texel flat index (N*3,), vertex index (N*3,), barycentric weight (N*3,)) of valid texels."""
    mask = np.asarray(atlas.mask)
    flat = np.flatnonzero(mask.reshape(-1))
    fid = np.asarray(atlas.face_id).reshape(-1)[flat]
    faces = np.asarray(atlas.faces, dtype=np.int64)
    if welded:
        faces = np.asarray(atlas.vmapping, dtype=np.int64)[faces]
        n_v = int(np.asarray(atlas.vmapping).max()) + 1
        n_v = max(n_v, len(getattr(atlas, "mesh_vertices", ())))
    else:
        n_v = len(atlas.vertices)
    lam = np.asarray(atlas.barycentric, dtype=np.float64).reshape(-1, 3)[flat]
    rows = np.repeat(flat, 3)
    cols = faces[fid].reshape(-1)
    return rows, cols, lam.reshape(-1), n_v


def vertex_to_texel(atlas, *, welded: bool = True, dtype: torch.dtype = torch.float32,
                    device=None) -> torch.Tensor:
    """Barycentric interpolation ``P``: vertex values to texel centres.

    Args:
        atlas: :class:`torchsss.geometry.atlas.Atlas`.
        welded: columns are welded mesh vertices (default) or seam-split atlas vertices.

    Returns:
        sparse COO ``(H*W, V)``; ``(P @ f).view(H, W)`` interpolates a vertex field ``f (V,)``.
        Each valid texel's row sums to 1; invalid rows are empty.
    """
    _check_atlas("vertex_to_texel", atlas)
    rows, cols, w, n_v = _corner_entries(atlas, welded)
    n_t = int(np.asarray(atlas.mask).size)
    idx = torch.as_tensor(np.stack([rows, cols]), dtype=torch.int64)
    P = torch.sparse_coo_tensor(idx, torch.as_tensor(w, dtype=dtype), (n_t, n_v), device=device,
                                check_invariants=False)
    return P.coalesce()


def texel_to_vertex(atlas, *, welded: bool = True, normalize: bool = False,
                    dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Area-weighted gather ``Q = P^T diag(area_mm2)``: texel values to vertices.

    Args:
        atlas: :class:`torchsss.geometry.atlas.Atlas`.
        welded: rows are welded mesh vertices (default) or atlas vertices.
        normalize: divide each row by its sum (the vertex's area), giving an area-weighted
            average instead of an integral (then no longer the adjoint of ``P``).

    Returns:
        sparse COO ``(V, H*W)``. For texel values in units per mm^2, ``Q @ E`` is in units
        (mm^2 times the texel unit).
    """
    _check_atlas("texel_to_vertex", atlas)
    rows, cols, w, n_v = _corner_entries(atlas, welded)
    n_t = int(np.asarray(atlas.mask).size)
    area = np.asarray(atlas.area_mm2, dtype=np.float64).reshape(-1)[rows]
    vals = w * area
    if normalize:
        tot = np.bincount(cols, weights=vals, minlength=n_v)
        vals = vals / np.where(tot > 0, tot, 1.0)[cols]
    idx = torch.as_tensor(np.stack([cols, rows]), dtype=torch.int64)
    Q = torch.sparse_coo_tensor(idx, torch.as_tensor(vals, dtype=dtype), (n_v, n_t),
                                device=device, check_invariants=False)
    return Q.coalesce()


def vertex_areas(atlas, *, welded: bool = True) -> torch.Tensor:
    """``(V,)`` float64 surface area (mm^2) each vertex collects in ``Q`` (``Q @ 1``)."""
    rows, cols, w, n_v = _corner_entries(atlas, welded)
    area = np.asarray(atlas.area_mm2, dtype=np.float64).reshape(-1)[rows]
    return torch.as_tensor(np.bincount(cols, weights=w * area, minlength=n_v))


# ---------------------------------------------------------------------------------------------
# Texel neighbourhoods across seams


def face_jacobians(atlas) -> np.ndarray:
    """``(F, 3, 2)`` d(position)/d(texel column, texel row) per face, mm per texel."""
    H, W = atlas.mask.shape
    v = np.asarray(atlas.vertices, dtype=np.float64)[atlas.faces]  # (F, 3, 3)
    uv = np.asarray(atlas.uv, dtype=np.float64)[atlas.faces]
    px = np.stack([uv[..., 0] * W, (1.0 - uv[..., 1]) * H], axis=-1)  # (F, 3, 2)
    E3 = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]], axis=-1)  # (F, 3, 2)
    E2 = np.stack([px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]], axis=-1)  # (F, 2, 2)
    det = E2[:, 0, 0] * E2[:, 1, 1] - E2[:, 0, 1] * E2[:, 1, 0]
    ok = np.abs(det) > 1e-14
    inv = np.zeros_like(E2)
    d = np.where(ok, det, 1.0)
    inv[:, 0, 0] = E2[:, 1, 1] / d
    inv[:, 0, 1] = -E2[:, 0, 1] / d
    inv[:, 1, 0] = -E2[:, 1, 0] / d
    inv[:, 1, 1] = E2[:, 0, 0] / d
    inv[~ok] = 0.0
    return E3 @ inv


def seam_neighbour_table(atlas, k: int, *, min_normal_dot: float = 0.0,
                         candidates: int = 8) -> torch.Tensor:
    """Each valid texel's ``k x k`` window as indices into the valid texels, across seams.

    A window entry that is a valid texel of the same chart is used as is. Any other entry (a
    gutter, outside the grid, or another chart) is replaced by the valid texel nearest in 3D to
    where that offset lands on the surface: the centre's position plus ``dx`` texel columns and
    ``dy`` rows along its face's texel-to-mm Jacobian. Among the ``candidates`` nearest, the
    first whose normal agrees with the centre's (``n . n0 >= min_normal_dot``) wins, so a thin
    part's far side is not taken; failing that the nearest.

    Args:
        atlas: :class:`torchsss.geometry.atlas.Atlas`.
        k: odd window size (e.g. 7).

    Returns:
        ``(N_valid, k*k)`` int64; row ``n`` lists window offsets ``(dy, dx)`` in row-major order
        (``dy, dx`` in ``-(k//2) .. k//2``); the centre column ``k*k//2`` is ``n`` itself.
        Valid texels are numbered in row-major order (``atlas.valid_index``).
    """
    from scipy.spatial import cKDTree

    fn = "seam_neighbour_table"
    _check_atlas(fn, atlas)
    if not (isinstance(k, int) and k >= 1 and k % 2 == 1):
        raise TorchSSSValueError(f"{fn}(): k must be an odd int >= 1; got {k!r}")
    H, W = atlas.mask.shape
    mask = np.asarray(atlas.mask)
    flat = np.flatnonzero(mask.reshape(-1))
    N = len(flat)
    if N == 0:
        raise TorchSSSValueError(f"{fn}(): atlas must have valid texels; got 0")
    rank = np.full(H * W, -1, dtype=np.int64)
    rank[flat] = np.arange(N)
    ii, jj = np.divmod(flat, W)
    chart = np.asarray(atlas.chart_id).reshape(-1)
    r = k // 2
    dy, dx = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    table = np.empty((N, k * k), dtype=np.int64)
    pos = np.asarray(atlas.position, dtype=np.float64).reshape(-1, 3)[flat]
    nrm = np.asarray(atlas.normal, dtype=np.float64).reshape(-1, 3)[flat]
    jac = face_jacobians(atlas)[np.asarray(atlas.face_id).reshape(-1)[flat]]  # (N, 3, 2)
    miss_rows, miss_cols = [], []
    for c in range(k * k):
        ti, tj = ii + dy[c], jj + dx[c]
        inb = (ti >= 0) & (ti < H) & (tj >= 0) & (tj < W)
        t = np.where(inb, ti * W + tj, 0)
        cand = np.where(inb, rank[t], -1)
        ok = (cand >= 0) & (chart[np.where(cand >= 0, flat[np.maximum(cand, 0)], 0)] ==
                            chart[flat])
        table[:, c] = np.where(ok, cand, -1)
        bad = np.flatnonzero(~ok)
        miss_rows.append(bad)
        miss_cols.append(np.full(len(bad), c))
    rows = np.concatenate(miss_rows)
    cols = np.concatenate(miss_cols)
    if len(rows):
        tree = cKDTree(pos)
        target = pos[rows] + jac[rows, :, 0] * dx[cols, None] + jac[rows, :, 1] * dy[cols, None]
        nn = min(candidates, N)
        _, idx = tree.query(target, k=nn)
        idx = idx.reshape(len(rows), nn)
        agree = np.einsum("nkd,nd->nk", nrm[idx], nrm[rows]) >= min_normal_dot
        pick = np.where(agree.any(axis=1), agree.argmax(axis=1), 0)
        table[rows, cols] = idx[np.arange(len(rows)), pick]
    return torch.from_numpy(table)


def texture_to_valid(texture: torch.Tensor, atlas) -> torch.Tensor:
    """``(..., H, W)`` -> ``(..., N_valid)`` values at the valid texels (row-major order)."""
    idx = torch.as_tensor(np.asarray(atlas.valid_index), device=texture.device)
    return texture.flatten(-2).index_select(-1, idx)


def valid_to_texture(values: torch.Tensor, atlas, fill: float = 0.0) -> torch.Tensor:
    """``(..., N_valid)`` -> ``(..., H, W)`` with ``fill`` in invalid texels (differentiable)."""
    H, W = atlas.mask.shape
    idx = torch.as_tensor(np.asarray(atlas.valid_index), device=values.device)
    out = values.new_full((*values.shape[:-1], H * W), fill)
    out = out.index_copy(-1, idx, values)
    return out.view(*values.shape[:-1], H, W)


def gather_windows(texture: torch.Tensor, atlas, table: torch.Tensor) -> torch.Tensor:
    """Gather each valid texel's window through a neighbour table.

    Args:
        texture: ``(B, C, H, W)``.
        table: ``(N_valid, k*k)`` from :func:`seam_neighbour_table`.

    Returns:
        ``(B, C, N_valid, k*k)``; e.g. ``(gather_windows(E, atlas, T) * w).sum(-1)`` applies
        per-texel ``k x k`` kernels ``w (N_valid, k*k)`` across seams.
    """
    if texture.dim() != 4:
        raise TorchSSSValueError(f"gather_windows(): texture must have shape (B, C, H, W); got "
                                 f"{tuple(texture.shape)}")
    v = texture_to_valid(texture, atlas)  # (B, C, N)
    t = table.to(v.device)
    return v[..., t.reshape(-1)].view(*v.shape[:2], *t.shape)


# ---------------------------------------------------------------------------------------------
# Gutters


def gutter_index(mask, radius: int | None = None) -> torch.Tensor:
    """``(H, W)`` int64: flat index of the nearest valid texel (itself when valid); -1 for
    texels farther than ``radius`` texels from any valid one (Euclidean distance transform)."""
    from scipy.ndimage import distance_transform_edt

    m = np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
    if m.ndim != 2:
        raise TorchSSSValueError(f"gutter_index(): mask must have shape (H, W); got {m.shape}")
    if not m.any():
        raise TorchSSSValueError("gutter_index(): mask must have a valid texel; got none")
    dist, (ii, jj) = distance_transform_edt(~m, return_indices=True)
    idx = (ii * m.shape[1] + jj).astype(np.int64)
    if radius is not None:
        idx[dist > radius] = -1
    return torch.from_numpy(idx)


def dilate_gutters(texture: torch.Tensor, mask, radius: int | None = None,
                   index: torch.Tensor | None = None) -> torch.Tensor:
    """Fill invalid texels of ``texture (..., H, W)`` with their nearest valid texel's value.

    Valid texels are unchanged; texels beyond ``radius`` (texels) keep their value. The copy is a
    gather, so gradients flow to the valid texels. Pass a precomputed ``index`` from
    :func:`gutter_index` to skip the distance transform.
    """
    H, W = texture.shape[-2:]
    idx = gutter_index(mask, radius) if index is None else index
    if tuple(idx.shape) != (H, W):
        raise TorchSSSValueError(f"dilate_gutters(): mask must have shape {(H, W)}; got "
                                 f"{tuple(idx.shape)}")
    idx = idx.to(texture.device).reshape(-1)
    keep = idx < 0
    src = torch.where(keep, torch.arange(H * W, device=texture.device), idx)
    return texture.flatten(-2).index_select(-1, src).view(texture.shape)


# ---------------------------------------------------------------------------------------------
# Vertex neighbourhoods


class VertexPairs(NamedTuple):
    """Vertex pairs ``i < j`` within a radius.

    Attributes:
        index: ``(2, M)`` int64, rows ``i`` and ``j``.
        euclidean: ``(M,)`` float64 straight-line distance, mm.
        geodesic: ``(M,)`` float64 approximate surface distance, mm (``inf`` beyond the search
            limit), or ``None`` when not asked for.
    """

    index: torch.Tensor
    euclidean: torch.Tensor
    geodesic: torch.Tensor | None


def _angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Angle between the rows of ``x`` and ``y`` (atan2 of |cross| and dot: accurate near 0, pi)."""
    return np.arctan2(np.linalg.norm(np.cross(x, y), axis=1), np.einsum("nd,nd->n", x, y))


def _mesh_graph(v: np.ndarray, f: np.ndarray):
    """Edges plus, across each interior edge ``pq``, a shortcut between the two opposite
    vertices ``a`` and ``b``, which removes most of the zig-zag bias of edge paths.

    The shortcut's length is the straight line over the two triangles unfolded into one plane
    (law of cosines on ``|pa|``, ``|pb|`` and the angle ``apq + qpb``), not the 3D chord, which
    cuts through the solid across a crease. It is added only where the unfolded quad
    ``a p b q`` is convex (both angles at ``p`` and at ``q`` below pi), so the line stays on the
    two triangles: every graph edge is then the length of a path on the surface, and a graph
    path is never shorter than the true geodesic."""
    from scipy.sparse import coo_matrix

    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    opp = f[:, [2, 0, 1]].reshape(-1)  # vertex opposite each of the 3 edges
    key = e[:, 0] * len(v) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    s0, s1 = order[same], order[same + 1]
    a, b, p, q = opp[s0], opp[s1], e[s0, 0], e[s0, 1]
    pa, pb, pq = v[a] - v[p], v[b] - v[p], v[q] - v[p]
    qa, qb = v[a] - v[q], v[b] - v[q]
    at_p = _angle(pa, pq) + _angle(pb, pq)
    at_q = _angle(qa, -pq) + _angle(qb, -pq)
    convex = (at_p < np.pi - 1e-9) & (at_q < np.pi - 1e-9) & (a != b)
    la, lb = np.linalg.norm(pa, axis=1), np.linalg.norm(pb, axis=1)
    unfolded = np.sqrt(np.maximum(la**2 + lb**2 - 2.0 * la * lb * np.cos(at_p), 0.0))
    pairs = np.sort(np.concatenate([e, np.stack([a, b], 1)[convex]]), axis=1)
    w = np.concatenate([np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1), unfolded[convex]])
    keep = pairs[:, 0] != pairs[:, 1]
    pairs, w = pairs[keep], w[keep]
    n = len(v)
    # one weight per vertex pair: the shortest (a shortcut may coincide with a mesh edge)
    pk = pairs[:, 0] * n + pairs[:, 1]
    o = np.lexsort((w, pk))
    first = o[np.concatenate([[True], pk[o][1:] != pk[o][:-1]])] if len(o) else o
    pairs, w = pairs[first], w[first]
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return coo_matrix((np.concatenate([w, w]), (rows, cols)), shape=(n, n)).tocsr()


def _morton_order(p: np.ndarray, cell: float) -> np.ndarray:
    """Indices sorting points along a Z-order curve of ``cell``-sized boxes (spatial locality)."""
    q = np.floor((p - p.min(0)) / cell).astype(np.int64)
    q = np.clip(q, 0, (1 << 20) - 1)
    code = np.zeros(len(p), dtype=np.int64)
    for bit in range(20):
        for ax in range(3):
            code |= ((q[:, ax] >> bit) & 1) << (3 * bit + ax)
    return np.argsort(code, kind="stable")


def _pair_geodesics(v, f, pairs, limit: float, chunk: int = 256) -> np.ndarray:
    """Shortest mesh-graph path length for each pair, ``inf`` beyond ``limit``.

    Sources are processed in spatially compact chunks; each chunk runs Dijkstra on the subgraph
    of vertices within ``limit`` (Euclidean) of its sources, which holds every path no longer
    than ``limit``, so the result equals Dijkstra on the whole graph."""
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    g = _mesh_graph(v, f)
    tree = cKDTree(v)
    geo = np.full(len(pairs), np.inf)
    src = np.unique(pairs[:, 0])
    src = src[_morton_order(v[src], max(limit, 1e-12))]
    starts = np.searchsorted(pairs[:, 0], src)
    ends = np.searchsorted(pairs[:, 0], src, side="right")
    for s in range(0, len(src), chunk):
        sl = src[s:s + chunk]
        near = tree.query_ball_point(v[sl], limit * (1 + 1e-9))
        sub = np.unique(np.concatenate([np.asarray(x, dtype=np.int64) for x in near] + [sl]))
        d = dijkstra(g[sub][:, sub], directed=False, indices=np.searchsorted(sub, sl),
                     limit=limit)
        sel = np.concatenate([np.arange(a, b) for a, b in zip(starts[s:s + chunk],
                                                               ends[s:s + chunk], strict=True)])
        rows = np.repeat(np.arange(len(sl)), ends[s:s + chunk] - starts[s:s + chunk])
        cols = np.searchsorted(sub, pairs[sel, 1])
        ok = (cols < len(sub)) & (sub[np.minimum(cols, len(sub) - 1)] == pairs[sel, 1])
        geo[sel[ok]] = d[rows[ok], cols[ok]]
    return geo


def vertex_pairs(vertices, radius: float, faces=None, geodesic: bool = False, *,
                 geodesic_limit: float | None = None) -> VertexPairs:
    """Vertex pairs within ``radius`` (mm, Euclidean), via ``scipy.spatial.cKDTree``.

    Args:
        vertices: ``(V, 3)`` in mm (tensor or array).
        radius: search radius in mm (pairs with distance <= radius).
        faces: ``(F, 3)``, needed for ``geodesic``.
        geodesic: also compute the surface distance: shortest paths
            (``scipy.sparse.csgraph.dijkstra``) on the mesh edges plus, across each edge, the
            straight line over the two adjacent triangles unfolded flat (where that quad is
            convex). Every graph edge is a path on the surface, so the result is never shorter
            than the true geodesic; it is a few percent long on curved meshes, exact along
            straight edge chains.
        geodesic_limit: stop the path search at this length; pairs
            farther along the surface get ``inf`` (e.g. the two faces of a thin plate).
            Default ``2 * radius``.

    Returns:
        :class:`VertexPairs` ``(index (2, M), euclidean (M,), geodesic (M,) or None)``, ``i < j``,
        sorted by ``i`` then ``j``.
    """
    from scipy.spatial import cKDTree

    fn = "vertex_pairs"
    v = vertices.detach().cpu().double().numpy() if isinstance(vertices, torch.Tensor) else (
        np.asarray(vertices, dtype=np.float64))
    if v.ndim != 2 or v.shape[1] != 3:
        raise TorchSSSValueError(f"{fn}(): vertices must have shape (V, 3); got {v.shape}")
    if not np.isfinite(v).all():
        raise TorchSSSValueError(f"{fn}(): vertices must be finite; got non-finite values")
    if not (np.isfinite(radius) and radius > 0):
        raise TorchSSSValueError(f"{fn}(): radius must be a finite number > 0; got {radius!r}")
    if geodesic and faces is None:
        raise TorchSSSValueError(f"{fn}(): faces must be given when geodesic=True; got None")
    pairs = cKDTree(v).query_pairs(float(radius), output_type="ndarray").astype(np.int64)
    pairs.sort(axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    eu = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
    geo = None
    if geodesic:

        f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
        f = f.astype(np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= len(v))):
            raise TorchSSSValueError(f"{fn}(): faces must be (F, 3) indices into vertices; got "
                                     f"shape {f.shape}")
        limit = 2.0 * radius if geodesic_limit is None else float(geodesic_limit)
        geo = _pair_geodesics(v, f, pairs, limit)
        geo = torch.from_numpy(geo)
    return VertexPairs(torch.from_numpy(np.ascontiguousarray(pairs.T)), torch.from_numpy(eu), geo)

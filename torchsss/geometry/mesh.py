"""Meshes: loading (OBJ, PLY, STL, GLB/glTF via trimesh), validation and repair, built-in objects.

Lengths are mm throughout; ``scale`` converts a file in other units at the one boundary (load).
A mesh's own UVs are kept (``mesh.visual.uv``); :func:`~torchsss.geometry.atlas.build_atlas`
uses them
when present and parametrizes with xatlas otherwise.

Validation says what is wrong. Repaired (and reported in :class:`MeshReport`): duplicate
vertices (merged, UV seams kept), degenerate and duplicate faces (removed), unreferenced vertices,
inconsistent winding (made consistent), inward-facing closed meshes (inverted). Errors
(:class:`MeshError`): no triangles, non-finite vertices, face indices out of range, non-manifold
edges (more than two faces on an edge), non-orientable surfaces. Open meshes are allowed (a flat
sample) and flagged (``report.open``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from torchsss._checks import TorchSSSValueError

__all__ = ["MeshError", "MeshReport", "load_mesh", "check_mesh", "builtin", "builtin_names",
           "weld"]


class MeshError(TorchSSSValueError):
    """A mesh that cannot be used or repaired; the message names the source and the problem."""


@dataclass
class MeshReport:
    """What :func:`check_mesh` found and repaired. Lengths in mm."""

    source: str
    n_vertices: int
    n_faces: int
    area_mm2: float
    volume_mm3: float | None
    bounds_mm: list
    watertight: bool
    open: bool
    n_boundary_edges: int
    n_nonmanifold_edges: int
    winding_consistent: bool
    has_uv: bool
    repairs: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _trimesh():
    import trimesh

    return trimesh


def weld(vertices: np.ndarray, faces: np.ndarray, digits: int = 8):
    """Merge vertices at the same position (ignoring UVs and normals), keeping first-occurrence
    order, so a mesh without coincident vertices comes back unchanged.

    Returns:
        ``(welded_vertices (V', 3), welded_faces (F, 3), vmap (V,))`` with
        ``welded_vertices[vmap] == vertices`` to ``digits`` decimals of the largest extent.
    """
    v = np.asarray(vertices, dtype=np.float64)
    ext = float(np.ptp(v, axis=0).max()) if len(v) else 1.0
    q = np.round(v / (ext if ext > 0 else 1.0), digits)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vmap = rank[inv.reshape(-1)].astype(np.int64)
    return v[first[order]], vmap[np.asarray(faces)], vmap


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())


def check_mesh(mesh, source: str = "mesh", *, allow_nonmanifold: bool = False, fn: str =
               "check_mesh"):
    """Validate and repair a copy of ``mesh`` (a ``trimesh.Trimesh`` in mm).

    Returns:
        ``(repaired_mesh, MeshReport)``.

    Raises:
        MeshError: empty, non-finite, out-of-range indices, non-manifold (unless
            ``allow_nonmanifold``) or non-orientable.
    """
    trimesh = _trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshError(f"{fn}(): mesh must be a trimesh.Trimesh; got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces)
    if len(f) == 0 or len(v) == 0:
        raise MeshError(
            f"{fn}(): {source} must contain at least one triangle; got {len(v)} vertices, "
            f"{len(f)} faces"
        )
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{fn}(): {source} vertices must be finite; got {int(bad.sum())} non-finite vertices "
            f"(first index {int(np.flatnonzero(bad)[0])})"
        )
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(
            f"{fn}(): {source} face indices must lie in [0, {len(v) - 1}]; got range "
            f"[{int(f.min())}, {int(f.max())}]"
        )
    m = mesh.copy()
    repairs: list[str] = []
    warnings: list[str] = []
    has_uv = getattr(m.visual, "uv", None) is not None and len(m.visual.uv) == len(v)

    n_ref = len(m.vertices)
    m.remove_unreferenced_vertices()
    n_unref = n_ref - len(m.vertices)
    n0 = len(m.vertices)
    m.merge_vertices(merge_tex=False, merge_norm=True)
    if len(m.vertices) < n0:
        repairs.append(f"merged {n0 - len(m.vertices)} duplicate vertices")

    ext = float(np.ptp(m.vertices, axis=0).max())
    # Degenerate: a repeated index or (near) zero area relative to the mesh size.
    fa = m.faces
    rep = (fa[:, 0] == fa[:, 1]) | (fa[:, 1] == fa[:, 2]) | (fa[:, 0] == fa[:, 2])
    tiny = m.area_faces <= (1e-12 * ext * ext)
    keep = ~(rep | tiny)
    if not keep.all():
        repairs.append(f"removed {int((~keep).sum())} degenerate faces")
        m.update_faces(keep)
    if len(m.faces) == 0:
        raise MeshError(f"{fn}(): {source} must contain a non-degenerate triangle; got none")
    # Duplicate faces: the same three vertices, in any order.
    _, first = np.unique(np.sort(m.faces, axis=1), axis=0, return_index=True)
    if len(first) < len(m.faces):
        keep = np.zeros(len(m.faces), bool)
        keep[first] = True
        repairs.append(f"removed {len(m.faces) - len(first)} duplicate faces")
        m.update_faces(keep)
    n1 = len(m.vertices)
    m.remove_unreferenced_vertices()
    n_unref += n1 - len(m.vertices)
    if n_unref:
        repairs.append(f"removed {n_unref} unreferenced vertices")

    # Topology on the welded surface (UV seams split vertices but not the surface).
    wv, wf, _ = weld(m.vertices, m.faces)
    n_boundary, n_nonmanifold = _edge_counts(wf)
    if n_nonmanifold and not allow_nonmanifold:
        raise MeshError(
            f"{fn}(): {source} must be manifold (at most two faces per edge); got "
            f"{n_nonmanifold} non-manifold edges"
        )
    if n_nonmanifold:
        warnings.append(f"{n_nonmanifold} non-manifold edges")
    welded = trimesh.Trimesh(wv, wf, process=False)
    consistent = bool(welded.is_winding_consistent)
    if not consistent and not n_nonmanifold:
        before = welded.faces.copy()
        trimesh.repair.fix_winding(welded)
        flipped = (welded.faces != before).any(axis=1)
        if bool(welded.is_winding_consistent):
            faces = m.faces.copy()
            faces[flipped] = faces[flipped][:, ::-1]
            m.faces = faces
            repairs.append(f"flipped {int(flipped.sum())} faces to make the winding consistent")
            consistent = True
        else:
            raise MeshError(
                f"{fn}(): {source} must be orientable (consistent winding); got a surface "
                f"that trimesh.repair.fix_winding cannot orient"
            )
    elif not consistent:
        warnings.append("winding inconsistent (not repaired on a non-manifold mesh)")
    watertight = n_boundary == 0 and n_nonmanifold == 0 and consistent
    volume = None
    if watertight:
        wv2, wf2, _ = weld(m.vertices, m.faces)
        vol = float(trimesh.Trimesh(wv2, wf2, process=False).volume)
        if vol < 0:
            m.invert()
            repairs.append("inverted all faces so normals point outward")
            vol = -vol
        volume = vol
    if n_boundary:
        warnings.append(f"open surface: {n_boundary} boundary edges")
    report = MeshReport(
        source=source,
        n_vertices=int(len(m.vertices)),
        n_faces=int(len(m.faces)),
        area_mm2=float(m.area),
        volume_mm3=volume,
        bounds_mm=np.asarray(m.bounds).tolist(),
        watertight=watertight,
        open=n_boundary > 0,
        n_boundary_edges=n_boundary,
        n_nonmanifold_edges=n_nonmanifold,
        winding_consistent=consistent,
        has_uv=bool(has_uv and getattr(m.visual, "uv", None) is not None),
        repairs=repairs,
        warnings=warnings,
    )
    return m, report


# text-only mesh formats: a file that is not UTF-8 is read as Latin-1 (every byte is a character;
# a stray byte sits in a comment or a name far more often than in a number)
_TEXT_FORMATS = (".obj", ".off")


def _load_file(trimesh, p: Path):
    """``trimesh.load`` of a file; a text format that is not UTF-8 is decoded as Latin-1 first
    (trimesh would ask charset_normalizer, an optional dependency, to guess the encoding)."""
    if p.suffix.lower() in _TEXT_FORMATS:
        raw = p.read_bytes()
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError:
            import io

            from trimesh.resolvers import FilePathResolver

            text = raw.decode("latin-1").encode("utf-8")
            return trimesh.load(io.BytesIO(text), file_type=p.suffix.lower().lstrip("."),
                                resolver=FilePathResolver(str(p)), force="mesh", process=False)
    return trimesh.load(str(p), force="mesh", process=False)


def load_mesh(path, scale: float = 1.0, *, allow_nonmanifold: bool = False):
    """Load a mesh file (OBJ, PLY, STL, GLB/glTF, OFF) in mm, validated and repaired.

    Args:
        path: the mesh file; a multi-object scene is concatenated into one mesh.
        scale: multiplies the coordinates (e.g. 1000 for a file in metres, 25.4 for inches).
        allow_nonmanifold: accept (and flag) edges with more than two faces.

    Returns:
        ``(trimesh.Trimesh, MeshReport)``.

    Raises:
        MeshError: missing or unreadable file, or a mesh :func:`check_mesh` rejects.
    """
    trimesh = _trimesh()
    fn = "load_mesh"
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise MeshError(f"{fn}(): scale must be a finite number > 0; got {scale!r}")
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{fn}(): path must name an existing mesh file; got {str(path)!r}")
    try:
        loaded = _load_file(trimesh, p)
    except ImportError:  # trimesh's optional text-encoding guesser (charset_normalizer)
        raise MeshError(f"{fn}(): could not read {str(path)!r} as a mesh: not a valid "
                        f"{p.suffix.lstrip('.').upper() or 'mesh'} file (its text is not "
                        f"UTF-8)") from None
    except Exception as exc:  # trimesh raises many types for bad files
        raise MeshError(f"{fn}(): could not read {str(path)!r} as a mesh: "
                        f"{type(exc).__name__}: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{fn}(): {str(path)!r} must hold a triangle mesh; got "
                        f"{type(loaded).__name__}")
    if scale != 1.0:
        loaded.apply_scale(float(scale))
    return check_mesh(loaded, repr(str(path)), allow_nonmanifold=allow_nonmanifold, fn=fn)


# ---------------------------------------------------------------------------------------------
# Built-in objects


def _grid(n: int):
    """An (n+1)^2-vertex unit-square grid in [0,1]^2 with 2 n^2 CCW triangles."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    uv = np.stack([i.ravel(), j.ravel()], 1) / n
    idx = (i * (n + 1) + j)[:-1, :-1].ravel()
    a, b, c, d = idx, idx + (n + 1), idx + (n + 2), idx + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return uv, faces


def _rounded_box(extents, radius: float, n: int):
    """A box of ``extents`` with edges and corners rounded at ``radius`` (n x n grid per side)."""
    trimesh = _trimesh()
    uv, f = _grid(n)
    verts, faces = [], []
    h = np.asarray(extents, float) / 2
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            p = np.zeros((len(uv), 3))
            p[:, axis] = sign * h[axis]
            p[:, u_ax] = (uv[:, 0] * 2 - 1) * h[u_ax]
            p[:, v_ax] = (uv[:, 1] * 2 - 1) * h[v_ax]
            ff = f if (sign > 0) == ((axis % 2) == 0) else f[:, ::-1]
            faces.append(ff + sum(len(x) for x in verts))
            verts.append(p)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    # Round: move each point to the inner box plus radius along the offset direction.
    inner = np.clip(v, -(h - radius), h - radius)
    d = v - inner
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    v = inner + radius * d / np.maximum(norm, 1e-300)
    m = trimesh.Trimesh(v, f, process=False)
    m.merge_vertices()
    if m.volume < 0:
        m.invert()
    return m


def _sphere(size_mm, n_faces):
    trimesh = _trimesh()
    s = max(1, round(math.log(max(n_faces, 20) / 20, 4)))
    return trimesh.creation.icosphere(subdivisions=s, radius=size_mm / 2)


def _torus(size_mm, n_faces):
    trimesh = _trimesh()
    r = 0.15 * size_mm
    m_sec = max(8, round(math.sqrt(n_faces / 5)))
    return trimesh.creation.torus(size_mm / 2 - r, r, major_sections=round(2.5 * m_sec),
                                  minor_sections=m_sec)


def _box_n(n_faces):
    return max(2, round(math.sqrt(n_faces / 12)))


def _rounded(size_mm, n_faces):
    return _rounded_box((size_mm, 0.75 * size_mm, 0.5 * size_mm), 0.1 * size_mm, _box_n(n_faces))


def _slab(size_mm, n_faces):
    t = 0.05 * size_mm
    return _rounded_box((size_mm, 0.6 * size_mm, t), 0.45 * t, _box_n(n_faces))


def _plate(size_mm, n_faces):
    return _rounded_box((size_mm, size_mm, 0.3 * size_mm), 0.0, _box_n(n_faces))


def _plane(size_mm, n_faces):
    trimesh = _trimesh()
    n = max(1, round(math.sqrt(n_faces / 2)))
    uv, f = _grid(n)
    v = np.zeros((len(uv), 3))
    v[:, :2] = (uv - 0.5) * size_mm
    return trimesh.Trimesh(v, f, process=False)


_BUILTINS = {
    "sphere": (_sphere, "icosphere of diameter size_mm"),
    "rounded_box": (_rounded, "box size x 0.75 size x 0.5 size, edges rounded at 0.1 size"),
    "torus": (_torus, "torus of outer diameter size_mm, tube diameter 0.3 size"),
    "thin_slab": (_slab, "thin plate size x 0.6 size x 0.05 size with rounded rims"),
    "plate": (_plate, "flat block size x size x 0.3 size with sharp edges (a marble tile)"),
    "plane": (_plane, "open flat square size x size at z = 0, normal +z (a flat sample)"),
}


_MAX_BUILTIN_FACES = 4_000_000  # beyond this the procedural meshes take minutes and gigabytes


def builtin_names() -> list[str]:
    """Names accepted by :func:`builtin`."""
    return list(_BUILTINS)


def builtin(name: str, size_mm: float = 20.0, *, n_faces: int = 5000):
    """A procedural mesh for demos and tests, largest extent ``size_mm`` (mm).

    Args:
        name: one of :func:`builtin_names` (sphere, rounded_box, torus, thin_slab, plate, plane).
        size_mm: largest extent in mm.
        n_faces: approximate number of triangles (the shape's own grid rounds it).

    Returns:
        a validated ``trimesh.Trimesh`` (outward normals; watertight except ``plane``).
    """
    from torchsss._checks import check_choice

    check_choice("builtin", "name", name, list(_BUILTINS))
    if not (isinstance(size_mm, (int, float)) and math.isfinite(size_mm) and size_mm > 0):
        raise MeshError(f"builtin(): size_mm must be a finite number > 0; got {size_mm!r}")
    if not (isinstance(n_faces, int) and 2 <= n_faces <= _MAX_BUILTIN_FACES):
        raise MeshError(f"builtin(): n_faces must be an int in [2, {_MAX_BUILTIN_FACES}]; got "
                        f"{n_faces!r}")
    m = _BUILTINS[name][0](float(size_mm), n_faces)
    m, _ = check_mesh(m, f"builtin {name!r}", fn="builtin")
    return m

"""The fitted material as plain maps: loading it from an export or a checkpoint, ``NAME.maps.exr``.

A :class:`FittedMaterial` holds what the other renderers can use of a fitted model: the
physical prior's per-texel ``sigma_a`` and ``sigma_s'`` maps [mm^-1] ``(C, H, W)`` (0 off the
atlas mask), the fitted ``eta``, the atlas (texel grid and mesh, mm) and the wavelengths. It does
**not** hold the learned corrections of the transfer model (local/global residuals, the radial
log-correction, the modulation texture): no renderer's subsurface model has a place for them, so
a renderer given these maps renders the prior, not the fitted transfer (docs/interop.md).

Where the maps come from:

- a ``torchsss fit`` checkpoint (``model.pt``): the prior's ``log_sigma_a`` / ``log_sigma_s_prime``
  (a homogeneous prior is broadcast to every valid texel);
- an export ``NAME.onnx``: the ONNX graph holds only the evaluated transfer weights (kernels,
  pair throughputs), not the maps, so they are read from ``NAME.maps.exr`` beside it;
  :func:`load_material` writes that file from the checkpoint the export came from when it is
  missing (``checkpoint=``) and refuses a checkpoint that is not the export's.

``NAME.maps.exr``: channels ``sigma_a.<band>`` and ``sigma_s_prime.<band>`` (one per model channel;
``<band>`` is ``L635nm`` or ``c0``), float32, [mm^-1], and ``mask``; attributes ``units``,
``eta``, ``onnx_sha256`` (of the model they belong to; a maps file of another model is refused),
``wavelengths_nm``, ``source``.

Imports ``torchsss.io``, ``torchsss.geometry``, ``torchsss.deploy`` (the sidecar) and
``torchsss.fit`` (checkpoints, on use); never ``torchsss.render``'s relight, demo or cli.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchsss._checks import TorchSSSValueError

__all__ = [
    "InteropError",
    "FittedMaterial",
    "load_material",
    "material_from_checkpoint",
    "homogeneous_material",
    "maps_path",
    "write_maps_exr",
    "read_maps_exr",
    "band_names",
    "write_ply",
    "read_ply",
]

MAPS_SUFFIX = ".maps.exr"


class InteropError(TorchSSSValueError):
    """A model, file or option that interop cannot use (one line, names the value)."""


@dataclass(frozen=True)
class FittedMaterial:
    """The fitted maps of one object.

    Attributes:
        sigma_a, sigma_s_prime: ``(C, H, W)`` float64 [mm^-1], 0 off ``atlas.mask``.
        eta: relative index of refraction.
        atlas: the object's :class:`~torchsss.geometry.atlas.Atlas` (mm).
        wavelengths_nm: one per channel, or None.
        name: a file stem for the outputs.
        source: where the maps came from (for the written files' provenance).
    """

    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    eta: float
    atlas: object
    wavelengths_nm: list | None
    name: str
    source: str

    @property
    def channels(self) -> int:
        return int(self.sigma_a.shape[0])

    @property
    def mask(self) -> np.ndarray:
        return np.asarray(self.atlas.mask, bool)


def band_names(wavelengths_nm, C: int) -> list[str]:
    """``L635nm``-style names per channel (``c0`` ... without wavelengths)."""
    if wavelengths_nm and len(wavelengths_nm) == C:
        return [f"L{int(round(float(w)))}nm" for w in wavelengths_nm]
    return [f"c{i}" for i in range(C)]


def maps_path(onnx_path) -> Path:
    """``NAME.maps.exr`` beside ``NAME.onnx``."""
    p = Path(onnx_path)
    return p.with_name(p.stem + MAPS_SUFFIX)


def _grid(values: np.ndarray, valid_index: np.ndarray, H: int, W: int) -> np.ndarray:
    C = values.shape[0]
    out = np.zeros((C, H * W), np.float64)
    out[:, valid_index] = values
    return out.reshape(C, H, W)


def homogeneous_material(atlas, sigma_a, sigma_s_prime, eta: float, *, wavelengths_nm=None,
                         name: str = "material") -> FittedMaterial:
    """A :class:`FittedMaterial` with one ``sigma_a``, ``sigma_s'`` per channel on ``atlas``."""
    fn = "homogeneous_material"
    sa = np.atleast_1d(np.asarray(sigma_a, np.float64))
    ss = np.atleast_1d(np.asarray(sigma_s_prime, np.float64))
    if sa.shape != ss.shape or sa.ndim != 1 or not (np.all(sa > 0) and np.all(ss > 0)):
        raise InteropError(f"{fn}(): sigma_a and sigma_s_prime must be positive (C,) arrays; got "
                           f"{sa.tolist()} and {ss.tolist()}")
    if not float(eta) > 1.0:
        raise InteropError(f"{fn}(): eta must be > 1; got {eta}")
    m = np.asarray(atlas.mask, bool)
    return FittedMaterial(sa[:, None, None] * m, ss[:, None, None] * m, float(eta), atlas,
                          wavelengths_nm, name, "homogeneous")


def material_from_checkpoint(ckpt_path, *, atlas=None, name: str | None = None):
    """The prior's maps of a ``torchsss fit`` checkpoint; returns ``(material, ckpt dict)``."""
    import math

    from torchsss.fit import read_checkpoint
    from torchsss.geometry.atlas import Atlas

    fn = "material_from_checkpoint"
    ckpt = read_checkpoint(ckpt_path)
    b, s = ckpt["build"], ckpt["model"]
    H, W = (int(v) for v in b["texture_size"])
    vi = s["global_.valid_index"].numpy().astype(np.int64)
    N = vi.size
    sa = s["prior.log_sigma_a"].double().exp().numpy()
    ss = s["prior.log_sigma_s_prime"].double().exp().numpy()
    sa, ss = np.broadcast_to(sa, (sa.shape[0], N)), np.broadcast_to(ss, (ss.shape[0], N))
    eta = 1.0 + math.exp(float(s["prior.log_eta_minus_1"]))
    data = ckpt.get("data") or {}
    if atlas is None:
        root = Path(data["root"]) if data.get("root") else None
        ap = root / data["atlas"] if root is not None and data.get("atlas") else None
        if ap is None or not ap.is_file():
            raise InteropError(f"{fn}(): the atlas the checkpoint {str(ckpt_path)!r} names "
                               f"({str(ap) if ap else None!r}) must exist; it does not")
        atlas = Atlas.load(ap)
    if tuple(atlas.mask.shape) != (H, W) or int(np.asarray(atlas.mask).sum()) != N:
        raise InteropError(f"{fn}(): the checkpoint {str(ckpt_path)!r} has {H}x{W} texels "
                           f"({N} valid) but its atlas has {atlas.mask.shape[0]}x"
                           f"{atlas.mask.shape[1]} ({int(np.asarray(atlas.mask).sum())} valid)")
    mat = FittedMaterial(_grid(sa, vi, H, W), _grid(ss, vi, H, W), eta, atlas,
                         data.get("wavelengths_nm"), name or Path(ckpt_path).stem,
                         f"checkpoint {Path(ckpt_path).name} step {int(ckpt.get('step', 0))}")
    return mat, ckpt


def write_maps_exr(path, material: FittedMaterial, *, onnx_sha256: str | None = None) -> Path:
    """Write ``NAME.maps.exr`` (atomically); returns the path."""
    from torchsss.io.exr import write_exr

    C = material.channels
    names = band_names(material.wavelengths_nm, C)
    data = np.concatenate([material.sigma_a, material.sigma_s_prime,
                           material.mask[None].astype(np.float64)]).astype(np.float32)
    chans = [f"sigma_a.{n}" for n in names] + [f"sigma_s_prime.{n}" for n in names] + ["mask"]
    attrs = {"units": "mm^-1", "eta": float(material.eta), "source": material.source,
             "wavelengths_nm": list(material.wavelengths_nm or []),
             "onnx_sha256": onnx_sha256 or "",
             "quantity": "prior sigma_a and reduced scattering sigma_s' per texel"}
    import torch

    write_exr(path, torch.from_numpy(data), chans, attrs=attrs)
    return Path(path)


def read_maps_exr(path, atlas, *, onnx_sha256: str | None = None,
                  name: str | None = None) -> FittedMaterial:
    """Read ``NAME.maps.exr`` back onto ``atlas``; checks its size and, with ``onnx_sha256``,
    that it belongs to that model."""
    from torchsss.io.exr import read_exr

    fn = "read_maps_exr"
    img = read_exr(path)
    a = img.attrs
    if onnx_sha256 and a.get("onnx_sha256") != onnx_sha256:
        raise InteropError(f"{fn}(): {str(path)!r} belongs to another model (its onnx_sha256 "
                           f"{str(a.get('onnx_sha256'))[:12]!r} is not {onnx_sha256[:12]!r}); "
                           f"delete it and pass the model's checkpoint with --checkpoint")
    sa_ch = [c for c in img.channels if c.startswith("sigma_a.")]
    ss_ch = [c for c in img.channels if c.startswith("sigma_s_prime.")]
    if not sa_ch or len(sa_ch) != len(ss_ch):
        raise InteropError(f"{fn}(): {str(path)!r} must hold sigma_a.* and sigma_s_prime.* "
                           f"channels; got {img.channels}")
    d = img.data.numpy().astype(np.float64)
    H, W = d.shape[1:]
    if (H, W) != tuple(atlas.mask.shape):
        raise InteropError(f"{fn}(): {str(path)!r} has {H}x{W} texels but the atlas has "
                           f"{atlas.mask.shape[0]}x{atlas.mask.shape[1]}")
    idx = {c: i for i, c in enumerate(img.channels)}
    m = np.asarray(atlas.mask, bool)
    sa = np.stack([d[idx[c]] for c in sa_ch]) * m
    ss = np.stack([d[idx[c]] for c in ss_ch]) * m
    wl = a.get("wavelengths_nm") or None
    return FittedMaterial(sa, ss, float(a.get("eta")), atlas, wl, name or Path(path).stem,
                          f"maps {Path(path).name}")


def _check_hash(fn: str, what: str, path: Path, want: str | None, js: Path) -> None:
    from torchsss.io.files import sha256_file

    if want and sha256_file(path) != want:
        raise InteropError(f"{fn}(): the {what} {str(path)!r} does not match its sidecar "
                           f"{str(js)!r} (SHA-256 differs); the export folder is inconsistent")


def load_material(model_path, *, checkpoint=None, write_maps: bool = True, log=None):
    """The fitted material of an export ``NAME.onnx`` (or ``NAME.json``) or a checkpoint.

    For an export the mesh and atlas are the sidecar's (their SHA-256 must match it) and the
    maps come from ``NAME.maps.exr``; when that is missing, ``checkpoint`` (the ``model.pt``
    the export was made from) gives them and, with ``write_maps``, ``NAME.maps.exr`` is written
    beside the model. Returns ``(material, info dict)`` with ``mesh_path``, ``onnx_path``,
    ``maps_path`` and ``maps_written``.
    """
    from torchsss.geometry.atlas import Atlas

    fn = "load_material"
    say = log or (lambda s: None)
    p = Path(model_path)
    if not p.exists():
        raise InteropError(f"{fn}(): model must name an existing NAME.onnx, NAME.json or "
                           f"model.pt; got {str(p)!r}")
    info = {"mesh_path": None, "onnx_path": None, "maps_path": None, "maps_written": False}
    if p.suffix not in (".onnx", ".json"):
        mat, ckpt = material_from_checkpoint(p)
        data = ckpt.get("data") or {}
        if data.get("root") and data.get("mesh"):
            info["mesh_path"] = str(Path(data["root"]) / data["mesh"])
        return mat, info
    from torchsss.deploy.sidecar import read_sidecar

    meta, onnx = read_sidecar(p)
    js = onnx.with_suffix(".json")
    folder = js.parent
    if not meta.get("mesh_file") or not (folder / meta["mesh_file"]).is_file():
        raise InteropError(f"{fn}(): the sidecar {str(js)!r} must name a mesh file beside it; "
                           f"got {meta.get('mesh_file')!r}")
    if not meta.get("atlas_file") or not (folder / meta["atlas_file"]).is_file():
        raise InteropError(f"{fn}(): the sidecar {str(js)!r} must name an atlas.npz beside it "
                           f"(export with --copy-assets); got {meta.get('atlas_file')!r}")
    mesh_path, atlas_path = folder / meta["mesh_file"], folder / meta["atlas_file"]
    _check_hash(fn, "mesh", mesh_path, meta.get("mesh_sha256"), js)
    _check_hash(fn, "atlas", atlas_path, meta.get("atlas_sha256"), js)
    atlas = Atlas.load(atlas_path)
    H, W = meta["texture_size"]
    if tuple(atlas.mask.shape) != (H, W):
        raise InteropError(f"{fn}(): the atlas {str(atlas_path)!r} has {atlas.mask.shape[0]}x"
                           f"{atlas.mask.shape[1]} texels but the sidecar says {H}x{W}")
    _check_mesh_matches_atlas(fn, mesh_path, atlas)
    info.update(mesh_path=str(mesh_path), onnx_path=str(onnx))
    mp = maps_path(onnx)
    info["maps_path"] = str(mp)
    name = onnx.stem
    if mp.is_file():
        mat = read_maps_exr(mp, atlas, onnx_sha256=meta["onnx_sha256"], name=name)
        return mat, info
    if checkpoint is None:
        raise InteropError(
            f"{fn}(): {str(onnx)!r} holds no sigma_a/sigma_s' maps (the ONNX stores only the "
            f"evaluated transfer weights) and {mp.name} is missing beside it; pass the fit "
            f"checkpoint it was exported from with --checkpoint model.pt (once: it writes "
            f"{mp.name})")
    mat, ckpt = material_from_checkpoint(checkpoint, atlas=atlas, name=name)
    md = meta.get("metadata") or {}
    ck_data = ckpt.get("data") or {}
    if (md.get("checkpoint_step") is not None and int(md["checkpoint_step"])
            != int(ckpt.get("step", -1))) or (
            md.get("fit_data_manifest_sha256") and ck_data.get("manifest_sha256")
            and md["fit_data_manifest_sha256"] != ck_data["manifest_sha256"]) or (
            abs(mat.eta - float(meta["eta"])) > 1e-5 * float(meta["eta"])):
        raise InteropError(f"{fn}(): the checkpoint {str(checkpoint)!r} is not the one "
                           f"{str(onnx)!r} was exported from (step {ckpt.get('step')} vs "
                           f"{md.get('checkpoint_step')}, eta {mat.eta:.6g} vs "
                           f"{float(meta['eta']):.6g})")
    mat = FittedMaterial(mat.sigma_a, mat.sigma_s_prime, mat.eta, atlas,
                         meta.get("wavelengths_nm") or mat.wavelengths_nm, name, mat.source)
    if write_maps:
        write_maps_exr(mp, mat, onnx_sha256=meta["onnx_sha256"])
        info["maps_written"] = True
        say(f"wrote {mp} from {checkpoint}")
    return mat, info


def _check_mesh_matches_atlas(fn: str, mesh_path: Path, atlas) -> None:
    """The mesh file must be the atlas's mesh (same vertex positions, mm)."""
    import trimesh

    try:
        m = trimesh.load(mesh_path, force="mesh", process=False)
    except Exception as exc:  # a file trimesh cannot read
        raise InteropError(f"{fn}(): the mesh {str(mesh_path)!r} is not readable: "
                           f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                           ) from None
    v = np.asarray(m.vertices, np.float64)
    av = np.asarray(atlas.vertices, np.float64)
    if v.shape != av.shape or not np.allclose(v, av, atol=1e-4 * max(np.ptp(av), 1e-9)):
        raise InteropError(f"{fn}(): the mesh {str(mesh_path)!r} ({len(v)} vertices) is not the "
                           f"atlas's mesh ({len(av)} vertices); the export folder is "
                           f"inconsistent")


# ---------------------------------------------------------------------------------------------
# mesh files for the renderers (mm)


def _vertex_normals(atlas) -> np.ndarray:
    """Area-weighted smooth normals of the welded mesh, per atlas vertex."""
    mv = np.asarray(atlas.mesh_vertices, np.float64)
    mf = np.asarray(atlas.mesh_faces, np.int64)
    fn_ = np.cross(mv[mf[:, 1]] - mv[mf[:, 0]], mv[mf[:, 2]] - mv[mf[:, 0]])
    vn = np.zeros_like(mv)
    for k in range(3):
        np.add.at(vn, mf[:, k], fn_)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    return vn[np.asarray(atlas.vmapping, np.int64)]


def write_ply(path, atlas, *, normals: bool = True) -> Path:
    """Binary little-endian PLY of the atlas mesh: x y z [nx ny nz] u v (float32, mm), faces.
    Seams keep their duplicated vertices (same positions), so the surface stays closed."""
    from torchsss.io.files import atomic_write

    v = np.asarray(atlas.vertices, np.float64)
    uv = np.asarray(atlas.uv, np.float64)
    f = np.asarray(atlas.faces, np.int64)
    cols = [v]
    props = ["x", "y", "z"]
    if normals:
        cols.append(_vertex_normals(atlas))
        props += ["nx", "ny", "nz"]
    cols.append(uv)
    props += ["u", "v"]
    vert = np.ascontiguousarray(np.concatenate(cols, 1), "<f4")
    head = ["ply", "format binary_little_endian 1.0", "comment torchsss interop, units mm",
            f"element vertex {len(v)}"] + [f"property float {p}" for p in props] + [
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    faces = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    with atomic_write(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(faces.tobytes())
    return Path(path)


def read_ply(path) -> dict:
    """Read a PLY written by :func:`write_ply`: ``{"props": [...], "vertex": (V, P), "faces":
    (F, 3)}``."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    head = raw[:end].decode("ascii").splitlines()
    props = [ln.split()[2] for ln in head if ln.startswith("property float")]
    nv = int(next(ln for ln in head if ln.startswith("element vertex")).split()[2])
    nf = int(next(ln for ln in head if ln.startswith("element face")).split()[2])
    vert = np.frombuffer(raw, "<f4", nv * len(props), end).reshape(nv, len(props))
    off = end + vert.nbytes
    faces = np.frombuffer(raw, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=nf, offset=off)
    return {"props": props, "vertex": vert, "faces": faces["i"].copy()}


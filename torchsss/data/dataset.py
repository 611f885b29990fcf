"""Impulse dataset v1: the validating reader and a lazy torch ``Dataset``.

A dataset is a folder (written by :func:`torchsss.simulate.simulate_dataset`, or by the rig's
resampling)::

    manifest.json            format, version, mesh, atlas, texture size, wavelengths, units,
                             impulses
    mesh.ply | mesh.obj      the mesh with its UVs
    atlas.npz                the atlas maps (torchsss.geometry.atlas.Atlas.save)
    impulses/<id>.exr        channels response, mask, sigma   (H, W) float32, one wavelength each
    truth/                   simulated data only: material.exr, impulses/<id>.exr (response),
                             voxels.npz (the simulation grid), visibility.exr

``response`` is the exitant radiant exitance [W mm^-2] per texel for ``flux`` [W] entering at the
hit texel; ``sigma`` the per-texel noise std [W mm^-2]; ``mask`` 1 where observed. An impulse
whose manifest entry says ``"censored": true`` holds, at unobserved texels with a response > 0, a
lower bound of the exitance there (a saturated texel: its clip level); the reader zeroes the
unobserved texels of every other impulse. See docs/simulate.md for the full field list.

:func:`read_manifest` validates the folder and names what is wrong; :class:`ImpulseDataset`
reads one impulse per item, lazily (a dataset larger than memory streams).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path, PurePosixPath

import numpy as np

from torchsss._checks import TorchSSSValueError

FORMAT = "torchsss-impulse-dataset"
VERSION = 1
UNITS = {"length": "mm", "flux": "W", "response": "W mm^-2"}
IMPULSE_CHANNELS = ("response", "mask", "sigma")
_IMPULSE_KEYS = ("id", "file", "hit_texel", "hit_position_mm", "hit_normal", "channel", "flux")
_TOP_KEYS = ("format", "version", "mesh", "atlas", "texture_size", "wavelengths_nm", "units",
             "impulses")


class DatasetError(TorchSSSValueError):
    """An impulse dataset folder that does not follow the v1 format; the message says what."""


def _err(msg: str) -> DatasetError:
    return DatasetError(f"read_manifest(): {msg}")


def _safe_relpath(root: Path, rel, what: str) -> Path:
    """``root / rel`` if ``rel`` is a relative POSIX path that stays inside ``root``."""
    if not isinstance(rel, str) or not rel:
        raise _err(f"{what} must be a non-empty relative path string; got {rel!r}")
    pp = PurePosixPath(rel)
    if pp.is_absolute() or "\\" in rel or ".." in pp.parts or (len(rel) > 1 and rel[1] == ":"):
        raise _err(f"{what} must be a relative path inside the dataset folder; got {rel!r}")
    full = root / Path(*pp.parts)
    try:
        inside = os.path.realpath(full).startswith(os.path.realpath(root) + os.sep)
    except OSError:
        inside = False
    if not inside:
        raise _err(f"{what} must point inside the dataset folder; got {rel!r} (resolves outside)")
    return full


def _finite_vec(v, n: int) -> bool:
    return (isinstance(v, (list, tuple)) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                    for x in v))


def read_manifest(root, *, check_files: bool = True) -> dict:
    """Read and validate ``root/manifest.json``.

    Checks the format name and version, the required keys and their types, units, the mesh and
    atlas files, the atlas's texture size, every impulse entry (unique id, a file inside the
    folder that exists, channel in range, finite positive flux, hit texel inside the texture and
    on the atlas mask, finite hit position and unit normal), and that ``impulses/`` and
    ``truth/impulses/`` hold no file the manifest does not list.

    Returns:
        the manifest dict. Raises :class:`DatasetError` naming the first problem found.
    """
    root = Path(root)
    mpath = root / "manifest.json"
    if not root.is_dir():
        raise _err(f"root must be an existing dataset folder; got {str(root)!r}")
    if not mpath.is_file():
        hint = (" (a simulation that has not finished: rerun it to resume)"
                if (root / "simulation.json").is_file() else "")
        raise _err(f"{str(root)!r} must contain manifest.json; it is missing{hint}")
    try:
        man = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise _err(f"manifest.json must be valid JSON; got {exc}") from None
    if not isinstance(man, dict):
        raise _err(f"manifest.json must hold a JSON object; got {type(man).__name__}")
    missing = [k for k in _TOP_KEYS if k not in man]
    if missing:
        raise _err(f"manifest.json must have keys {missing}; they are missing")
    if man["format"] != FORMAT:
        raise _err(f"format must be {FORMAT!r}; got {man['format']!r}")
    if man["version"] != VERSION:
        raise _err(f"version must be {VERSION}; got {man['version']!r}")
    ts = man["texture_size"]
    if not (isinstance(ts, list) and len(ts) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in ts)):
        raise _err(f"texture_size must be [H, W] with positive ints; got {ts!r}")
    wl = man["wavelengths_nm"]
    if not (isinstance(wl, list) and wl and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
            for x in wl)):
        raise _err(f"wavelengths_nm must be a non-empty list of positive numbers; got {wl!r}")
    if man["units"] != UNITS:
        raise _err(f"units must be {UNITS}; got {man['units']!r}")
    imps = man["impulses"]
    if not isinstance(imps, list) or not imps:
        n = len(imps) if hasattr(imps, "__len__") else 0
        raise _err(f"impulses must be a non-empty list; got {type(imps).__name__} of length {n}")
    mesh_path = _safe_relpath(root, man["mesh"], "mesh")
    atlas_path = _safe_relpath(root, man["atlas"], "atlas")
    if check_files:
        for p, what in ((mesh_path, "mesh"), (atlas_path, "atlas")):
            if not p.is_file():
                raise _err(f"{what} file {man[what]!r} must exist; it is missing")
    H, W = ts
    mask = None
    if check_files:
        try:
            with np.load(atlas_path, allow_pickle=False) as z:
                mask = np.asarray(z["mask"], bool)
        except Exception as exc:
            raise _err(f"atlas {man['atlas']!r} must be a readable atlas .npz; got {exc}") from None
        if mask.shape != (H, W):
            raise _err(f"texture_size {ts} must match the atlas mask's shape; got atlas "
                       f"{list(mask.shape)}")
    ids, files = set(), set()
    for i, e in enumerate(imps):
        where = f"impulses[{i}]"
        if not isinstance(e, dict):
            raise _err(f"{where} must be an object; got {type(e).__name__}")
        miss = [k for k in _IMPULSE_KEYS if k not in e]
        if miss:
            raise _err(f"{where} must have keys {miss}; they are missing")
        if not isinstance(e["id"], str) or not e["id"]:
            raise _err(f"{where}.id must be a non-empty string; got {e['id']!r}")
        if e["id"] in ids:
            raise _err(f"{where}.id must be unique; got {e['id']!r} twice")
        ids.add(e["id"])
        c = e["channel"]
        if not (isinstance(c, int) and not isinstance(c, bool) and 0 <= c < len(wl)):
            raise _err(f"{where}.channel must be an int in [0, {len(wl) - 1}]; got {c!r}")
        f = e["flux"]
        if not (isinstance(f, (int, float)) and not isinstance(f, bool) and math.isfinite(f)
                and f > 0):
            raise _err(f"{where}.flux must be a finite number > 0 [W]; got {f!r}")
        ht = e["hit_texel"]
        if not (isinstance(ht, list) and len(ht) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in ht)
                and 0 <= ht[0] < H and 0 <= ht[1] < W):
            raise _err(f"{where}.hit_texel must be [row, col] inside the {H}x{W} texture; got "
                       f"{ht!r}")
        if mask is not None and not mask[ht[0], ht[1]]:
            raise _err(f"{where}.hit_texel must be a valid atlas texel; got {ht} (off the mask)")
        if not _finite_vec(e["hit_position_mm"], 3):
            raise _err(f"{where}.hit_position_mm must be 3 finite numbers; got "
                       f"{e['hit_position_mm']!r}")
        n = e["hit_normal"]
        if not _finite_vec(n, 3) or abs(math.sqrt(sum(x * x for x in n)) - 1.0) > 1e-3:
            raise _err(f"{where}.hit_normal must be a unit 3-vector; got {n!r}")
        fpath = _safe_relpath(root, e["file"], f"{where}.file")
        if e["file"] in files:
            raise _err(f"{where}.file must be unique; got {e['file']!r} twice")
        files.add(e["file"])
        if check_files and not fpath.is_file():
            raise _err(f"{where}.file {e['file']!r} must exist; it is missing")
        if "censored" in e and not isinstance(e["censored"], bool):
            raise _err(f"{where}.censored must be true or false; got {e['censored']!r}")
        if "truth" in e:
            tpath = _safe_relpath(root, e["truth"], f"{where}.truth")
            if check_files and not tpath.is_file():
                raise _err(f"{where}.truth {e['truth']!r} must exist; it is missing")
    if check_files:
        listed = {str(PurePosixPath(f)) for f in files}
        listed |= {str(PurePosixPath(e["truth"])) for e in imps if "truth" in e}
        for sub in ("impulses", "truth/impulses"):
            d = root / sub
            if not d.is_dir():
                continue
            extra = sorted(f"{sub}/{p.name}" for p in d.iterdir()
                           if f"{sub}/{p.name}" not in listed)
            if extra:
                more = f" (+{len(extra) - 3} more)" if len(extra) > 3 else ""
                raise _err(f"{sub}/ must hold only the files the manifest lists; got extra "
                           f"{extra[:3]}{more}")
    return man


def read_impulse(root, entry: dict, texture_size, *, truth: bool = True) -> dict:
    """Read and check one impulse's EXR file(s): returns numpy ``response``, ``mask``, ``sigma``
    (and ``truth`` when listed and asked for)."""
    from torchsss.io.exr import ExrError, read_exr

    root = Path(root)
    H, W = texture_size
    path = _safe_relpath(root, entry["file"], "file")
    try:
        img = read_exr(path, channels=list(IMPULSE_CHANNELS))
    except (ExrError, ValueError, RuntimeError, OSError) as exc:
        raise DatasetError(f"read_impulse(): {entry['file']!r} must be an EXR with channels "
                           f"{list(IMPULSE_CHANNELS)}; got {exc}") from None
    data = img.data.numpy()
    if data.shape[1:] != (H, W):
        raise DatasetError(f"read_impulse(): {entry['file']!r} must be {H}x{W} (texture_size); "
                           f"got {data.shape[1]}x{data.shape[2]}")
    resp, mask, sigma = data[0], data[1], data[2]
    for name, a in (("response", resp), ("mask", mask), ("sigma", sigma)):
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"read_impulse(): {entry['file']!r} channel {name} must be finite; "
                               f"got {int((~np.isfinite(a)).sum())} NaN/inf texels")
    if not np.all((mask == 0) | (mask == 1)):
        raise DatasetError(f"read_impulse(): {entry['file']!r} channel mask must be 0 or 1")
    if np.any(sigma < 0):
        raise DatasetError(f"read_impulse(): {entry['file']!r} channel sigma must be >= 0")
    # a censored impulse's unobserved texels with a response > 0 hold a lower bound (the
    # saturation level of a clipped texel); elsewhere an unobserved texel's value means nothing
    if not entry.get("censored", False):
        resp = np.where(mask > 0.5, resp, np.float32(0.0))
    out = {"response": resp, "mask": mask > 0.5, "sigma": sigma}
    if truth and "truth" in entry:
        tpath = _safe_relpath(root, entry["truth"], "truth")
        try:
            t = read_exr(tpath, channels=["response"]).data.numpy()[0]
        except (ExrError, ValueError, RuntimeError, OSError) as exc:
            raise DatasetError(f"read_impulse(): {entry['truth']!r} must be an EXR with channel "
                               f"'response'; got {exc}") from None
        if t.shape != (H, W) or not np.all(np.isfinite(t)):
            raise DatasetError(f"read_impulse(): {entry['truth']!r} must be a finite {H}x{W} "
                               f"image; got shape {t.shape}")
        out["truth"] = t
    return out


def validate(root, *, deep: bool = True) -> dict:
    """:func:`read_manifest`, and with ``deep`` read every impulse file too; returns a summary."""
    man = read_manifest(root)
    n = 0
    if deep:
        for e in man["impulses"]:
            read_impulse(root, e, man["texture_size"])
            n += 1
    return {"impulses": len(man["impulses"]), "files_read": n,
            "texture_size": man["texture_size"], "wavelengths_nm": man["wavelengths_nm"]}


try:  # a torch Dataset when torch is importable (always, in torchsss)
    from torch.utils.data import Dataset as _Base
except ImportError:  # pragma: no cover
    _Base = object


class ImpulseDataset(_Base):
    """A lazy torch ``Dataset`` over an impulse dataset folder.

    Args:
        root: the folder.
        truth: also return the noiseless ``truth`` response when the dataset has it.
        channels: keep only impulses of these channel indices (default all).

    Item ``i`` is a dict: ``id`` str, ``channel`` int, ``hit_texel`` (2,) long,
    ``hit_position_mm`` (3,) float32, ``hit_normal`` (3,) float32, ``flux`` float,
    ``response`` (H, W) float32 [W mm^-2], ``mask`` (H, W) bool, ``sigma`` (H, W) float32, and
    ``truth`` (H, W) float32 when present. Attributes: ``atlas``, ``wavelengths_nm``,
    ``texture_size``, ``manifest``, ``root``, ``entries`` (the manifest's impulse entries kept).
    """

    def __init__(self, root, *, truth: bool = True, channels=None):
        from torchsss.geometry.atlas import Atlas

        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.texture_size = tuple(self.manifest["texture_size"])
        self.wavelengths_nm = [float(w) for w in self.manifest["wavelengths_nm"]]
        self.atlas = Atlas.load(self.root / self.manifest["atlas"])
        self.truth = truth
        ents = self.manifest["impulses"]
        if channels is not None:
            keep = {int(c) for c in channels}
            ents = [e for e in ents if e["channel"] in keep]
        self.entries = ents

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> dict:
        import torch

        if not -len(self) <= i < len(self):
            raise IndexError(f"ImpulseDataset: index {i} out of range for {len(self)} impulses")
        e = self.entries[i]
        d = read_impulse(self.root, e, self.texture_size, truth=self.truth)
        item = {
            "id": e["id"],
            "channel": int(e["channel"]),
            "hit_texel": torch.tensor(e["hit_texel"], dtype=torch.long),
            "hit_position_mm": torch.tensor(e["hit_position_mm"], dtype=torch.float32),
            "hit_normal": torch.tensor(e["hit_normal"], dtype=torch.float32),
            "flux": float(e["flux"]),
            "response": torch.from_numpy(np.ascontiguousarray(d["response"], np.float32)),
            "mask": torch.from_numpy(np.ascontiguousarray(d["mask"])),
            "sigma": torch.from_numpy(np.ascontiguousarray(d["sigma"], np.float32)),
        }
        if "truth" in d:
            item["truth"] = torch.from_numpy(np.ascontiguousarray(d["truth"], np.float32))
        return item

    def __repr__(self) -> str:
        H, W = self.texture_size
        return (f"ImpulseDataset({str(self.root)!r}, impulses={len(self)}, texture={H}x{W}, "
                f"wavelengths_nm={self.wavelengths_nm})")


__all__ = ["FORMAT", "VERSION", "UNITS", "DatasetError", "read_manifest", "read_impulse",
           "validate", "ImpulseDataset"]

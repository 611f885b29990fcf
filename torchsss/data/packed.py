"""The packed impulse rows: a memory-mapped copy of a dataset's rows, one file per shard and field.

``torchsss pack DATASET OUT`` (:func:`pack_dataset`) decodes every impulse EXR of an impulse
dataset v1 once and writes its rows (``torchsss.data.stream``: valid texels only, per unit flux)
into ``OUT``; ``torchsss fit --packed OUT`` reads them back with :class:`PackedRows` instead of
decoding EXRs. The EXR folder stays the interchange format (and holds the manifest, atlas and
mesh the fit still reads); a pack is a cache of it, bound to it by its manifest's SHA-256.

Layout (``.npy`` files, each opens with ``np.load(path, mmap_mode="r")``)::

    OUT/packed.json                    format, version, complete, the source manifest's sha256,
                                       valid texels, shard size, fields and their encoding
    OUT/valid_index.npy                (N,) int64 flat texel indices of the row columns
    OUT/observed_any.npy               (N,) bool: observed in at least one impulse
    OUT/shards/<k>.response.npy        (rows, N) float32 response / flux [mm^-2]
    OUT/shards/<k>.sigma.npy           (rows, N) float32 sigma / flux, or float16 sigma / scale
    OUT/shards/<k>.sigma_scale.npy     (rows,) float32 scale: the row's largest sigma / 2^15
                                       (float16 sigma only)
    OUT/shards/<k>.mask.npy            (rows, ceil(N / 8)) uint8: the mask, np.packbits by row
    OUT/shards/<k>.truth.npy           (rows, N) float32 truth / flux (simulated data)
    OUT/shards/<k>.json                written last: the shard is complete (rows, file sizes)

Shard ``k`` holds the manifest's impulses ``k * shard_rows`` to ``(k + 1) * shard_rows - 1``.
Every file is written atomically; a killed pack leaves complete shards (each with its ``.json``)
that a rerun keeps untouched, and carries on with the rest. ``packed.json`` says ``complete``
only when every shard is there. The rows' checks (finite response, sigma > 0 where observed)
run when they are packed; opening a pack checks the dataset's manifest hash, the valid-texel
index and every file's header and size (a truncated shard is an error naming it).

Imports numpy, torch, ``torchsss.io`` and ``torchsss.data``; never a later stage.
"""

from __future__ import annotations

import json
import mmap
import time
from pathlib import Path

import numpy as np
import torch

from torchsss.data.dataset import DatasetError
from torchsss.data.stream import FIELD_DTYPES, ExrRows
from torchsss.io.files import atomic_write, sha256_file, write_json

__all__ = ["PACK_FORMAT", "PACK_VERSION", "SIGMA_ENCODINGS", "PackError", "pack_dataset",
           "open_packed", "read_pack_doc", "PackedRows"]

PACK_FORMAT = "torchsss-packed-impulses"
PACK_VERSION = 1
SIGMA_ENCODINGS = ("float32", "float16")
_PLAN_KEYS = ("format", "version", "source_manifest_sha256", "impulses", "valid_texels",
              "shard_rows", "fields")


class PackError(DatasetError):
    """A packed copy that is missing, unfinished, of another dataset or damaged; the message
    names the file."""


def _shard_name(k: int) -> str:
    return f"{k:06d}"


def _field_files(fields: dict) -> list[str]:
    """The files of one shard, by field: sigma float16 adds its per-row scale."""
    out = [f for f in fields]
    if fields.get("sigma") == "float16":
        out.insert(out.index("sigma") + 1, "sigma_scale")
    return out


def _file_layout(name: str, fields: dict, rows: int, width: int) -> tuple[tuple, np.dtype]:
    """Shape and dtype of one field file of a shard of ``rows`` rows."""
    if name == "mask":
        return (rows, (width + 7) // 8), np.dtype(np.uint8)
    if name == "sigma_scale":
        return (rows,), np.dtype(np.float32)
    if name == "sigma" and fields["sigma"] == "float16":
        return (rows, width), np.dtype(np.float16)
    return (rows, width), np.dtype(np.float32)


def _npy_header(path: Path) -> tuple[tuple, np.dtype, int]:
    """``(shape, dtype, data offset)`` of an ``.npy`` file (C order only)."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        if fortran:
            raise ValueError("Fortran order")
        return tuple(shape), np.dtype(dtype), fh.tell()


def _check_file(fn: str, path: Path, shape: tuple, dtype: np.dtype) -> int:
    """Check an ``.npy`` field file's header and size; returns its size in bytes."""
    if not path.is_file():
        raise PackError(f"{fn}(): {str(path)!r} must exist; it is missing (run torchsss pack "
                        "again with --overwrite)")
    try:
        got_shape, got_dtype, off = _npy_header(path)
    except (OSError, ValueError) as exc:
        raise PackError(f"{fn}(): {str(path)!r} must be a .npy array file; it is not readable "
                        f"({exc})") from None
    if got_shape != tuple(shape) or got_dtype != dtype:
        raise PackError(f"{fn}(): {str(path)!r} must hold {dtype} {list(shape)}; got "
                        f"{got_dtype} {list(got_shape)}")
    want = off + int(np.prod(shape)) * dtype.itemsize
    size = path.stat().st_size
    if size != want:
        raise PackError(f"{fn}(): {str(path)!r} is truncated or damaged: {size} bytes, expected "
                        f"{want} (run torchsss pack again with --overwrite)")
    return size


def _write_npy(path: Path, arr: np.ndarray) -> int:
    # many files in one folder: the folder is flushed once per shard (its .json), not per file
    with atomic_write(path, "wb", fsync_dir=False) as f:
        np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return path.stat().st_size


def read_pack_doc(root, fn: str = "open_packed") -> dict:
    """``root/packed.json`` as a dict (format and version checked)."""
    root = Path(root)
    p = root / "packed.json"
    if not p.is_file():
        raise PackError(f"{fn}(): {str(root)!r} must be a packed copy made by torchsss pack; "
                        "it has no packed.json")
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise PackError(f"{fn}(): {str(p)!r} must be valid JSON; got {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != PACK_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise PackError(f"{fn}(): {str(p)!r} must be a {PACK_FORMAT}; got {got!r}")
    if doc.get("version") != PACK_VERSION:
        raise PackError(f"{fn}(): {str(p)!r} must be version {PACK_VERSION}; got "
                        f"{doc.get('version')!r}")
    return doc


# -- writing -------------------------------------------------------------------------------------

def _pack_shard(rows_src: ExrRows, out: Path, k: int, a: int, b: int, fields: dict,
                chunk: int) -> dict:
    """Decode rows ``a:b`` and write shard ``k``'s field files then its ``.json``."""
    width = rows_src.width
    n = b - a
    resp = np.empty((n, width), np.float32)
    sigma = np.empty((n, width), np.float32)
    mask = np.empty((n, width), bool)
    truth = np.empty((n, width), np.float32) if "truth" in fields else None
    truth_nonzero = True
    for c in range(a, b, chunk):
        rows = np.arange(c, min(b, c + chunk), dtype=np.int64)
        got = rows_src.read(rows)
        s = slice(c - a, c - a + len(rows))
        resp[s] = got["response"].numpy()
        sigma[s] = got["sigma"].numpy()
        mask[s] = got["mask"].numpy()
        if truth is not None:
            t = got["truth"]
            truth[s] = t.numpy()
            truth_nonzero &= bool(t.abs().sum(1).gt(0).all())
    arrays = {"response": resp, "mask": np.packbits(mask, axis=1)}
    err = 0.0
    if fields["sigma"] == "float16":
        # sigma / flux spans many decades across impulses (float16 alone underflows below
        # 6e-8): float16 of sigma / scale, scale = the row's largest sigma / 2^15, so the row
        # maps to (0, 32768] and stays in float16's normal range (relative error <= 2^-11)
        # down to 2e-9 of its largest value
        scale = sigma.max(axis=1) / np.float32(2.0**15)
        scale = np.where(scale > 0, scale, np.float32(1.0)).astype(np.float32)
        s16 = (sigma / scale[:, None]).astype(np.float16)
        back = s16.astype(np.float32) * scale[:, None]
        m = mask & (sigma > 0)
        if m.any():
            err = float((np.abs(back[m] - sigma[m]) / sigma[m]).max())
        arrays["sigma"], arrays["sigma_scale"] = s16, scale
    else:
        arrays["sigma"] = sigma
    if truth is not None:
        arrays["truth"] = truth
    shard = _shard_name(k)
    files = {}
    for name in _field_files(fields):
        rel = f"shards/{shard}.{name}.npy"
        files[name] = {"file": rel, "bytes": _write_npy(out / rel, arrays[name])}
    info = {"shard": k, "rows": [a, b], "files": files, "truth_nonzero": truth_nonzero,
            "sigma_max_rel_error": err}
    write_json(out / "shards" / f"{shard}.json", info)
    return info


def _finished_shard(out: Path, k: int, a: int, b: int, fields: dict, width: int) -> dict | None:
    """Shard ``k``'s ``.json`` when the shard is complete (its files checked), else ``None``."""
    p = out / "shards" / f"{_shard_name(k)}.json"
    if not p.is_file():
        return None
    try:
        info = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise PackError(f"pack_dataset(): {str(p)!r} must be valid JSON; got {exc} (run "
                        "torchsss pack again with --overwrite)") from None
    if info.get("rows") != [a, b]:
        raise PackError(f"pack_dataset(): {str(p)!r} must describe rows [{a}, {b}]; got "
                        f"{info.get('rows')!r}")
    for name in _field_files(fields):
        shape, dtype = _file_layout(name, fields, b - a, width)
        _check_file("pack_dataset", out / "shards" / f"{_shard_name(k)}.{name}.npy", shape,
                    dtype)
    return info


def pack_dataset(dataset_dir, out, *, shard_rows: int = 1024, sigma: str = "float32",
                 kind: str = "process", workers: int = 0, progress: bool = False,
                 on_shard=None) -> dict:
    """Pack the rows of the impulse dataset ``dataset_dir`` into the folder ``out``.

    Args:
        dataset_dir: an impulse dataset v1 folder.
        out: the pack folder: new or empty, or an unfinished pack of the same dataset and
            options (it is resumed: complete shards are kept as they are).
        shard_rows: impulses per shard file.
        sigma: ``float32`` (exact) or ``float16`` (sigma / flux scaled per row into float16's
            normal range, relative error <= 2^-11 above 2e-9 of the row's largest value;
            the largest relative error at an observed texel is measured and recorded).
        kind, workers: the EXR decode pool (``torchsss.data.stream.DecodePool``).
        progress: a progress bar on stderr.
        on_shard: ``on_shard(k)`` after shard ``k`` is written (tests stop a pack there).

    Returns:
        a summary: ``out``, ``impulses``, ``valid_texels``, ``shards``, ``written`` (shards
        written now), ``kept`` (found complete), ``bytes`` (on disk), ``seconds``,
        ``impulses_per_s`` (decoded now), ``truth``, ``sigma``, ``sigma_max_rel_error``.

    Raises ``PackError`` for an ``out`` that is a complete pack, not a pack, or a pack of
    another dataset or of other options; ``DatasetError`` for bad input rows.
    """
    from torchsss.data.dataset import ImpulseDataset

    fn = "pack_dataset"
    if sigma not in SIGMA_ENCODINGS:
        raise PackError(f"{fn}(): sigma must be one of {list(SIGMA_ENCODINGS)}; got {sigma!r}")
    if not (isinstance(shard_rows, int) and shard_rows >= 1):
        raise PackError(f"{fn}(): shard_rows must be an int >= 1; got {shard_rows!r}")
    t0 = time.perf_counter()
    ds = ImpulseDataset(dataset_dir)
    if len(ds.entries) != len(ds.manifest["impulses"]):  # pragma: no cover - channels=None
        raise PackError(f"{fn}(): the dataset must keep all its impulses")
    out = Path(out)
    src = ExrRows(ds, ds.atlas.valid_index, kind=kind, workers=workers, label=fn)
    fields = {"response": "float32", "sigma": sigma, "mask": "bits"}
    if src.has_truth:
        fields["truth"] = "float32"
    n, width = src.n, src.width
    n_shards = (n + shard_rows - 1) // shard_rows
    plan = {"format": PACK_FORMAT, "version": PACK_VERSION, "complete": False,
            "source_manifest_sha256": sha256_file(Path(ds.root) / "manifest.json"),
            "source_root": str(Path(ds.root).resolve()), "impulses": n,
            "texture_size": list(ds.texture_size), "valid_texels": width,
            "valid_index": "valid_index.npy", "shard_rows": shard_rows, "shards": n_shards,
            "fields": fields, "per_unit_flux": True}
    if (out / "packed.json").is_file():
        old = read_pack_doc(out, fn)
        if old.get("complete"):
            raise PackError(f"{fn}(): out {str(out)!r} is a complete pack already; pass "
                            "--overwrite to pack again")
        diff = [k for k in _PLAN_KEYS if old.get(k) != plan[k]]
        if diff:
            what = ("another dataset" if "source_manifest_sha256" in diff
                    else f"other options ({', '.join(diff)})")
            raise PackError(f"{fn}(): out {str(out)!r} holds an unfinished pack of {what}; "
                            "pass --overwrite to start afresh")
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PackError(f"{fn}(): out {str(out)!r} exists and is not a pack; pass --overwrite "
                        "to replace it")
    (out / "shards").mkdir(parents=True, exist_ok=True)
    for stale in (out / "shards").glob(".*.tmp*"):  # what a kill -9 left mid-file
        stale.unlink(missing_ok=True)
    write_json(out / "packed.json", plan)
    vi = np.asarray(ds.atlas.valid_index, np.int64)
    if not (out / "valid_index.npy").is_file():
        _write_npy(out / "valid_index.npy", vi)
    _check_file(fn, out / "valid_index.npy", (width,), np.dtype(np.int64))
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=n, desc="packing", unit="impulse", file=sys.stderr, dynamic_ncols=True)
    infos, written, decoded, t_dec = [], 0, 0, 0.0
    try:
        for k in range(n_shards):
            a, b = k * shard_rows, min(n, (k + 1) * shard_rows)
            info = _finished_shard(out, k, a, b, fields, width)
            if info is None:
                t1 = time.perf_counter()
                info = _pack_shard(src, out, k, a, b, fields, chunk=64)
                t_dec += time.perf_counter() - t1
                written += 1
                decoded += b - a
                if on_shard is not None:
                    on_shard(k)
            infos.append(info)
            if bar is not None:
                bar.update(b - a)
    finally:
        if bar is not None:
            bar.close()
        src.close()
    # observed anywhere: the OR of every shard's mask bits
    acc = np.zeros((width + 7) // 8, np.uint8)
    for k in range(n_shards):
        bits = np.load(out / "shards" / f"{_shard_name(k)}.mask.npy", mmap_mode="r")
        for c in range(0, bits.shape[0], 4096):
            acc |= np.bitwise_or.reduce(np.asarray(bits[c:c + 4096]), axis=0)
    _write_npy(out / "observed_any.npy", np.unpackbits(acc, count=width).astype(bool))
    truth = "truth" in fields and all(i["truth_nonzero"] for i in infos)
    err = max((float(i["sigma_max_rel_error"]) for i in infos), default=0.0)
    total = sum(f["bytes"] for i in infos for f in i["files"].values())
    total += (out / "valid_index.npy").stat().st_size + (out / "observed_any.npy").stat().st_size
    doc = {**plan, "complete": True, "truth": truth, "observed_any": "observed_any.npy",
           "sigma_max_rel_error": err, "bytes": total}
    write_json(out / "packed.json", doc)
    return {"out": str(out), "impulses": n, "valid_texels": width, "shards": n_shards,
            "written": written, "kept": n_shards - written, "bytes": total,
            "seconds": time.perf_counter() - t0,
            "impulses_per_s": decoded / t_dec if t_dec > 0 else None,
            "truth": truth, "sigma": sigma, "sigma_max_rel_error": err}


# -- reading -------------------------------------------------------------------------------------

class PackedRows:
    """A row source over a pack (``torchsss.data.stream``'s interface: ``n``, ``width``,
    ``fields``, ``read(rows, fields)``, ``observed_any``); rows are copied out of memory-mapped
    shard files, whose pages are then dropped from this process (``MADV_DONTNEED``), so what the
    process holds is what the caller keeps. Made by :func:`open_packed`."""

    def __init__(self, root: Path, doc: dict, pack_rows: np.ndarray):
        self.root = Path(root)
        self.doc = doc
        self.pack_rows = np.asarray(pack_rows, np.int64)
        self.n = int(self.pack_rows.size)
        self.width = int(doc["valid_texels"])
        self.shard_rows = int(doc["shard_rows"])
        self.encoding = dict(doc["fields"])
        self.has_truth = bool(doc.get("truth"))
        self.fields = ("response", "sigma", "mask") + (("truth",) if self.has_truth else ())
        self._maps: dict = {}
        full = self.n == int(doc["impulses"]) and bool(
            np.array_equal(self.pack_rows, np.arange(self.n)))
        self.observed_any = (torch.from_numpy(np.load(self.root / doc["observed_any"]))
                             if full else None)

    def _shard_len(self, s: int) -> int:
        return min(int(self.doc["impulses"]), (s + 1) * self.shard_rows) - s * self.shard_rows

    def _array(self, s: int, name: str):
        key = (s, name)
        if key not in self._maps:
            path = self.root / "shards" / f"{_shard_name(s)}.{name}.npy"
            shape, dtype = _file_layout(name, self.encoding, self._shard_len(s), self.width)
            _check_file("PackedRows.read", path, shape, dtype)
            _, _, off = _npy_header(path)
            with open(path, "rb") as fh:
                mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            arr = np.frombuffer(mm, dtype=dtype, count=int(np.prod(shape)), offset=off)
            self._maps[key] = (mm, arr.reshape(shape), off)
        return self._maps[key]

    def _pages(self, s: int, name: str, loc: np.ndarray):
        """``(mmap, start, length)`` page-aligned ranges covering rows ``loc`` (sorted) of a
        shard file, one per run of consecutive rows."""
        mm, arr, off = self._array(s, name)
        row_bytes = arr.strides[0] if arr.ndim == 2 else arr.itemsize
        runs = np.split(loc, np.nonzero(np.diff(loc) != 1)[0] + 1)
        out = []
        for run in runs:
            if run.size:
                start = off + int(run[0]) * row_bytes
                end = min(len(mm), off + (int(run[-1]) + 1) * row_bytes)
                lo = start - start % mmap.PAGESIZE
                out.append((mm, lo, end - lo))
        return out

    def _names(self, f: str) -> tuple:
        if f == "sigma" and self.encoding["sigma"] == "float16":
            return ("sigma", "sigma_scale")
        return (f,)

    def read(self, rows, fields=None) -> dict:
        """Rows ``rows`` (store row indices) as ``{field: (len(rows), N) tensor}``.

        The rows' pages of every file are first asked for together (``MADV_WILLNEED``: the
        reads of a batch overlap instead of faulting in one after another), copied out, then
        dropped from this process (``MADV_DONTNEED``; they stay in the page cache)."""
        want = self.fields if fields is None else tuple(fields)
        pr = self.pack_rows[np.asarray(rows, np.int64).reshape(-1)]
        out = {f: torch.empty((pr.size, self.width), dtype=FIELD_DTYPES[f]) for f in want}
        shard, local = pr // self.shard_rows, pr % self.shard_rows
        plan = []
        for s in np.unique(shard):
            sel = np.nonzero(shard == s)[0]
            order = np.argsort(local[sel], kind="stable")
            plan.append((int(s), sel[order], local[sel][order]))
        pages = [r for s, _, loc in plan for f in want for name in self._names(f)
                 for r in self._pages(s, name, loc)]
        for mm, lo, n in pages:
            mm.madvise(mmap.MADV_WILLNEED, lo, n)
        for s, sel, loc in plan:
            at = torch.from_numpy(sel)
            for f in want:
                arr = {name: self._array(s, name)[1][loc] for name in self._names(f)}
                if f == "mask":
                    v = torch.from_numpy(np.unpackbits(arr["mask"], axis=1, count=self.width)
                                         .astype(bool))
                elif "sigma_scale" in arr:
                    v = torch.from_numpy(arr["sigma"].astype(np.float32)) * torch.from_numpy(
                        arr["sigma_scale"])[:, None]
                else:
                    v = torch.from_numpy(arr[f])
                out[f][at] = v
        for mm, lo, n in pages:
            mm.madvise(mmap.MADV_DONTNEED, lo, n)
        return out

    def close(self) -> None:
        self._maps.clear()  # the arrays go with their maps (closed when collected)


def open_packed(root, dataset, valid_index, *, manifest_sha256: str | None = None) -> PackedRows:
    """Open the pack ``root`` of ``dataset`` (an ``ImpulseDataset``) as a row source for its
    kept impulses, after checking that it is complete, made from this dataset (the manifest's
    SHA-256), over the same valid texels as ``valid_index`` (the model's), and that every shard
    file has its header and size. Raises ``PackError`` naming the file."""
    fn = "open_packed"
    root = Path(root)
    doc = read_pack_doc(root, fn)
    if not doc.get("complete"):
        raise PackError(f"{fn}(): {str(root)!r} is an unfinished pack: run torchsss pack "
                        f"{str(dataset.root)!r} {str(root)!r} again to finish it")
    sha = manifest_sha256 or sha256_file(Path(dataset.root) / "manifest.json")
    if doc.get("source_manifest_sha256") != sha:
        theirs = str(doc.get("source_manifest_sha256"))[:12]
        raise PackError(f"{fn}(): {str(root)!r} must be a pack of {str(dataset.root)!r}; it is "
                        f"a pack of another dataset (manifest sha256 {theirs}..., this one "
                        f"{sha[:12]}...)")
    man = dataset.manifest["impulses"]
    if int(doc.get("impulses", -1)) != len(man):
        raise PackError(f"{fn}(): {str(root)!r} must hold {len(man)} impulses; it holds "
                        f"{doc.get('impulses')!r}")
    vi = np.asarray(torch.as_tensor(valid_index).cpu().numpy(), np.int64)
    width = int(doc["valid_texels"])
    _check_file(fn, root / doc["valid_index"], (width,), np.dtype(np.int64))
    packed_vi = np.load(root / doc["valid_index"])
    if not np.array_equal(packed_vi, vi):
        raise PackError(f"{fn}(): {str(root)!r}'s valid-texel index ({width} texels) must be "
                        f"the model's ({vi.size} texels); it differs")
    _check_file(fn, root / doc.get("observed_any", "observed_any.npy"), (width,),
                np.dtype(bool))
    for s in range(int(doc["shards"])):
        rows = min(len(man), (s + 1) * int(doc["shard_rows"])) - s * int(doc["shard_rows"])
        for name in _field_files(doc["fields"]):
            shape, dtype = _file_layout(name, doc["fields"], rows, width)
            _check_file(fn, root / "shards" / f"{_shard_name(s)}.{name}.npy", shape, dtype)
    pos = {e["id"]: i for i, e in enumerate(man)}
    return PackedRows(root, doc, np.asarray([pos[e["id"]] for e in dataset.entries], np.int64))

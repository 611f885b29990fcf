"""Impulse rows that need not fit in memory: a bounded row cache over a row source.

An impulse's *row* is what the fit reads of it: its maps at the atlas's valid texels (``N`` of
them, in ``valid_index`` order), per unit flux entering:

    response   (N,) float32   exitant radiant exitance / flux [mm^-2] (0 where unobserved)
    sigma      (N,) float32   noise std / flux [mm^-2]
    mask       (N,) bool      observed texels
    truth      (N,) float32   noiseless response / flux [mm^-2] (simulated data only)

the layout of ``torchsss.fit.loop.ImpulseData``. A *row source* reads rows by index:
:class:`ExrRows` decodes the dataset's EXR files (in a :class:`DecodePool` of worker processes or
threads), ``torchsss.data.packed.PackedRows`` copies them out of a packed, memory-mapped copy.
:class:`RowStore` keeps at most ``max_rows`` rows read (least recently used out) and
:class:`RowField` is one field of it that indexes like a tensor: ``field[idx]`` is a dense
``(len(idx), N)`` tensor, ``field[i]`` one ``(N,)`` row, ``field.shape == (n, N)``; so code
written for dense ``data.response[idx]`` runs unchanged on rows that are never all in memory.

Why processes by default: how well threads decode in parallel depends on the image. For small
EXRs the binding's per-file work under the GIL dominates (64 x 64 texels: 2 threads 669
impulses/s, below 1 thread's 793, while 2 processes reach 1,278); for large ones the
decompression runs in parallel (256 x 256: 2 threads 254/s, 2 processes 231/s, 1 worker 150/s).
Processes are never much behind and scale on small files too (``scripts/bench_stream.py``
measures both).

Imports numpy, torch, ``torchsss.io`` and ``torchsss.data.dataset``; never a later stage.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.data.dataset import read_impulse

__all__ = ["FIELDS", "FIELD_DTYPES", "DECODE_KINDS", "row_nbytes", "valid_texels",
           "per_unit_flux", "check_row", "available_cpus", "DecodeError", "DecodePool",
           "ExrRows", "RowStore", "RowField"]

FIELDS = ("response", "sigma", "mask", "truth")
FIELD_DTYPES = {"response": torch.float32, "sigma": torch.float32, "mask": torch.bool,
                "truth": torch.float32}
DECODE_KINDS = ("process", "thread")


def row_nbytes(width: int, truth: bool) -> int:
    """Bytes one row takes in memory (float32 response and sigma, bool mask, float32 truth)."""
    return int(width) * (4 + 4 + 1 + (4 if truth else 0))


def valid_texels(planes: dict, valid_index: np.ndarray) -> dict:
    """The ``(H, W)`` planes of one impulse (``read_impulse``'s dict) at the valid texels:
    ``(N,)`` arrays, in ``valid_index`` (flat ``H * W`` index) order."""
    return {k: np.ascontiguousarray(np.asarray(v).reshape(-1)[valid_index])
            for k, v in planes.items()}


def per_unit_flux(valid: dict, flux: float) -> dict:
    """One row as tensors: response, sigma and truth divided by the entering ``flux`` [W]
    (float32), the mask as bool. Every reader (dense load, stream, pack) computes it here, so
    their rows agree bit for bit."""
    out = {}
    for k, v in valid.items():
        t = torch.from_numpy(np.ascontiguousarray(v))
        out[k] = t.bool() if k == "mask" else t.float() / flux
    return out


def check_row(fn: str, iid: str, row: dict) -> None:
    """The per-row checks of a dense ``ImpulseData``, for one row read lazily or packed: the
    response finite and sigma > 0 at the observed texels (raises ``TorchSSSValueError``)."""
    m = row["mask"]
    if not bool(torch.isfinite(row["response"][m]).all()):
        raise TorchSSSValueError(f"{fn}(): response must be finite at observed texels; impulse "
                                 f"{iid!r} is not")
    bad = m & ~(row["sigma"] > 0)
    if bool(bad.any()):
        raise TorchSSSValueError(f"{fn}(): sigma must be > 0 at observed texels; impulse "
                                 f"{iid!r} has {int(bad.sum())} texels without")


def available_cpus() -> int:
    """CPUs this process may run on, shared among torchrun's local ranks (at least 1)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    local = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return max(1, n // max(1, local))


class DecodeError(OSError):
    """A decode worker process died (killed, out of memory): the rows could not be read."""


# -- decoding ------------------------------------------------------------------------------------

def _decode(root, texture_size, valid_index, truth, entry) -> dict:
    """One impulse's EXR(s) -> its raw (not yet per unit flux) planes at the valid texels."""
    planes = read_impulse(root, entry, texture_size, truth=truth)
    return valid_texels(planes, valid_index)


_WORKER_STATE: tuple | None = None  # (root, texture_size, valid_index, truth) in a worker


def _init_worker(root, texture_size, valid_index, truth) -> None:
    global _WORKER_STATE
    # one thread per worker: the pool is the parallelism (the fit's own threads are its own)
    torch.set_num_threads(1)
    _WORKER_STATE = (root, texture_size, valid_index, truth)


def _row_layout(n: int, width: int, truth: bool) -> dict:
    """Byte offsets of the ``(n, width)`` blocks of a shared row buffer: the float32 fields
    first (4-byte aligned), then the mask as uint8."""
    names = ("response", "sigma") + (("truth",) if truth else ())
    out, off = {}, 0
    for name in names:
        out[name] = (off, np.float32)
        off += n * width * 4
    out["mask"] = (off, np.uint8)
    return {"fields": out, "bytes": off + n * width}


def _row_blocks(path: str, n: int, width: int, truth: bool, mode: str) -> dict:
    """``{field: (n, width) array}`` views of a shared row buffer file."""
    lay = _row_layout(n, width, truth)
    buf = np.memmap(path, dtype=np.uint8, mode=mode, shape=(lay["bytes"],))
    return {k: np.ndarray((n, width), dtype=dt, buffer=buf, offset=off)
            for k, (off, dt) in lay["fields"].items()}


def _decode_into(job) -> list[bool]:
    """Decode ``entries`` into rows ``start...`` of the shared buffer ``path`` (a worker's task:
    the rows travel through shared memory, not through the result pipe, which costs about as
    much as the decode itself for 300 kB rows). Returns whether each entry had a truth row."""
    path, n, start, entries = job
    root, texture_size, valid_index, truth = _WORKER_STATE
    blocks = _row_blocks(path, n, valid_index.size, truth, "r+")
    had = []
    for j, e in enumerate(entries):
        row = _decode(root, texture_size, valid_index, truth, e)
        for k, v in row.items():
            blocks[k][start + j] = v
        had.append("truth" in row)
    return had


def _shared_dir() -> str | None:
    """Where the shared row buffers live: RAM-backed ``/dev/shm`` when there is one."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


class DecodePool:
    """Decodes impulse EXR files into valid-texel planes, in parallel.

    Args:
        root: the dataset folder.
        texture_size: ``(H, W)``.
        valid_index: ``(N,)`` flat indices of the valid texels.
        truth: also read each impulse's noiseless ``truth`` file (when its entry lists one).
        kind: ``"process"`` (default: a pool of spawned processes) or ``"thread"``.
        workers: pool size (0 = :func:`available_cpus`); 1 decodes in this process.

    The pool starts on the first :meth:`map` of more than one entry and lives until
    :meth:`close` (or the object is collected).
    """

    def __init__(self, root, texture_size, valid_index, truth: bool = True, *,
                 kind: str = "process", workers: int = 0):
        if kind not in DECODE_KINDS:
            raise TorchSSSValueError(f"DecodePool(): kind must be one of {list(DECODE_KINDS)}; "
                                     f"got {kind!r}")
        if workers < 0:
            raise TorchSSSValueError(f"DecodePool(): workers must be >= 0; got {workers}")
        self.root = str(Path(root))
        self.texture_size = (int(texture_size[0]), int(texture_size[1]))
        self.valid_index = np.ascontiguousarray(np.asarray(valid_index, np.int64))
        self.truth = bool(truth)
        self.kind = kind
        self.workers = int(workers) or available_cpus()
        self._ex = None

    def _executor(self):
        if self._ex is None:
            if self.kind == "thread":
                self._ex = ThreadPoolExecutor(self.workers, thread_name_prefix="torchsss-decode")
            else:
                import multiprocessing as mp

                # spawn: a fresh interpreter, never a fork of a process that runs torch threads
                self._ex = ProcessPoolExecutor(
                    self.workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                    initargs=(self.root, self.texture_size, self.valid_index, self.truth))
        return self._ex

    def map(self, entries) -> list[dict]:
        """Decode ``entries`` (manifest impulse entries); returns their valid-texel planes in
        order (numpy: ``response``, ``sigma``, ``truth`` float32, ``mask`` bool)."""
        entries = list(entries)
        if self.workers <= 1 or len(entries) <= 1:
            return [_decode(self.root, self.texture_size, self.valid_index, self.truth, e)
                    for e in entries]
        ex = self._executor()
        try:
            if self.kind == "thread":
                fn = partial(_decode, self.root, self.texture_size, self.valid_index, self.truth)
                return list(ex.map(fn, entries))
            return self._map_shared(ex, entries)
        except BrokenProcessPool as exc:
            self.close()
            raise DecodeError(
                f"DecodePool.map(): a decode worker process died ({exc}): memory may be short "
                "(fewer [impulses] workers, or decode = \"thread\"), or a script that reads "
                "impulses lacks its if __name__ == \"__main__\": guard (the workers are spawned "
                "and import the main module)") from None

    def _map_shared(self, ex, entries) -> list[dict]:
        """The process pool's map: workers write rows into a file in shared memory, this
        process copies them out and deletes it."""
        import tempfile

        n, width = len(entries), self.valid_index.size
        fd, path = tempfile.mkstemp(prefix="torchsss-rows-", dir=_shared_dir())
        try:
            os.ftruncate(fd, _row_layout(n, width, self.truth)["bytes"])
            os.close(fd)
            fd = None
            step = max(1, -(-n // (2 * self.workers)))  # two tasks per worker
            jobs = [(path, n, a, entries[a:a + step]) for a in range(0, n, step)]
            had = [h for part in ex.map(_decode_into, jobs) for h in part]
            blocks = {k: np.array(v) for k, v in
                      _row_blocks(path, n, width, self.truth, "r").items()}
        finally:
            if fd is not None:
                os.close(fd)
            os.unlink(path)
        blocks["mask"] = blocks["mask"].view(bool)
        return [{k: v[i] for k, v in blocks.items() if k != "truth" or had[i]}
                for i in range(n)]

    def close(self, wait: bool = True) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=wait, cancel_futures=True)
            self._ex = None

    def __del__(self):  # pragma: no cover - interpreter teardown order varies
        try:
            self.close(wait=False)
        except Exception:  # noqa: BLE001 - never raise from a finalizer
            pass


class ExrRows:
    """A row source over a dataset's EXR files, decoded on demand.

    Args:
        dataset: an ``ImpulseDataset``; ``entries`` (its kept impulses) are the rows, in order.
        valid_index: ``(N,)`` flat indices of the valid texels (the model's ``valid_index``).
        kind, workers: the :class:`DecodePool`.
        label: the function name the row checks' errors carry.

    ``truth`` is a field when the dataset reads truth and every entry lists a truth file.
    Every row read is checked (:func:`check_row`).
    """

    def __init__(self, dataset, valid_index, *, kind: str = "process", workers: int = 0,
                 label: str = "ExrRows.read"):
        self.label = label
        vi = np.asarray(torch.as_tensor(valid_index).cpu().numpy(), np.int64)
        self.entries = list(dataset.entries)
        self.n = len(self.entries)
        self.width = int(vi.size)
        self.has_truth = bool(getattr(dataset, "truth", True)) and bool(self.entries) and all(
            "truth" in e for e in self.entries)
        self.fields = FIELDS if self.has_truth else FIELDS[:3]
        self.pool = DecodePool(dataset.root, dataset.texture_size, vi, self.has_truth,
                               kind=kind, workers=workers)
        self.observed_any = None  # not known without reading every row

    def read(self, rows, fields=None) -> dict:
        """Rows ``rows`` (int array) as ``{field: (len(rows), N) tensor}``."""
        rows = [int(r) for r in np.asarray(rows).reshape(-1)]
        planes = self.pool.map([self.entries[r] for r in rows])
        want = self.fields if fields is None else tuple(fields)
        out = {f: torch.empty((len(rows), self.width), dtype=FIELD_DTYPES[f]) for f in want}
        for j, (r, p) in enumerate(zip(rows, planes, strict=True)):
            e = self.entries[r]
            row = per_unit_flux(p, float(e["flux"]))
            check_row(self.label, str(e["id"]), row)
            for f in want:
                out[f][j] = row[f]
        return out

    def close(self) -> None:
        self.pool.close()


class RowStore:
    """At most ``max_rows`` rows of a row source in memory, least recently used out.

    Args:
        source: a row source (``n``, ``width``, ``fields``, ``read(rows, fields)``;
            :class:`ExrRows` or ``torchsss.data.packed.PackedRows``).
        max_rows: the bound (>= 1). A request for more rows than that is still answered (the
            answer is the caller's); the store keeps only the last ``max_rows`` of them.

    ``rows_held`` is how many rows the store holds now, ``peak_rows_held`` the most it ever did;
    ``rows_read`` counts rows read from the source (the misses).
    """

    def __init__(self, source, max_rows: int):
        self.source = source
        self.max_rows = max(1, int(max_rows))
        self.n = int(source.n)
        self.width = int(source.width)
        self.fields = tuple(source.fields)
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self.peak_rows_held = 0
        self.rows_read = 0

    @property
    def rows_held(self) -> int:
        return len(self._cache)

    def held_nbytes(self) -> int:
        """Bytes of the tensor storages the cache keeps alive (each counted once): what the
        bound promises, ``rows_held * row_nbytes`` at most."""
        seen, total = set(), 0
        for row in self._cache.values():
            for t in row.values():
                st = t.untyped_storage()
                if st.data_ptr() not in seen:
                    seen.add(st.data_ptr())
                    total += st.nbytes()
        return total

    def rows(self, rows: torch.Tensor, fields=None) -> dict:
        """``{field: (len(rows), N) tensor}`` of the store rows ``rows`` (1-D long, in range);
        new tensors, never views of the cache."""
        want = self.fields if fields is None else tuple(fields)
        keys = [int(k) for k in torch.as_tensor(rows).reshape(-1).tolist()]
        missing = sorted({k for k in keys if k not in self._cache})
        fresh = {}
        if missing:
            got = self.source.read(np.asarray(missing, np.int64))
            self.rows_read += len(missing)
            fresh = {k: {f: got[f][j] for f in self.fields} for j, k in enumerate(missing)}
        out = {}
        for f in want:
            parts = []
            for k in keys:
                r = self._cache.get(k)
                parts.append((r if r is not None else fresh[k])[f])
            out[f] = (torch.stack(parts) if parts
                      else torch.empty((0, self.width), dtype=FIELD_DTYPES[f]))
        for k in keys:
            if k in self._cache:
                self._cache.move_to_end(k)
        # keep the fresh rows as copies of their own (a view would pin the whole block read)
        for k in missing[-self.max_rows:]:
            self._cache[k] = {f: v.clone() for f, v in fresh[k].items()}
            while len(self._cache) > self.max_rows:
                self._cache.popitem(last=False)
        self.peak_rows_held = max(self.peak_rows_held, len(self._cache))
        return out

    def scan(self, field: str, chunk: int = 256):
        """Yield ``(start, (k, N) tensor)`` blocks of one field over every row, read from the
        source past the cache (a pass over all rows must not evict the working set)."""
        for a in range(0, self.n, chunk):
            rows = np.arange(a, min(self.n, a + chunk), dtype=np.int64)
            yield a, self.source.read(rows, (field,))[field]

    def close(self) -> None:
        self._cache.clear()
        close = getattr(self.source, "close", None)
        if close is not None:
            close()


class RowField:
    """One field (``response``, ``sigma``, ``mask`` or ``truth``) of a :class:`RowStore`, with
    a 2-D tensor's row indexing: ``f[idx]`` -> ``(len(idx), N)``, ``f[i]`` -> ``(N,)``, ``len``,
    ``shape``, ``dtype``. ``rows`` (1-D long) maps this field's rows to the store's (a subset,
    :meth:`take`); ``None`` is all of them in order."""

    def __init__(self, store: RowStore, name: str, rows: torch.Tensor | None = None):
        if name not in store.fields:
            raise TorchSSSValueError(f"RowField(): name must be a field of the store "
                                     f"{list(store.fields)}; got {name!r}")
        self.store = store
        self.name = name
        self.rows = rows

    def __len__(self) -> int:
        return self.store.n if self.rows is None else int(self.rows.numel())

    @property
    def shape(self) -> torch.Size:
        return torch.Size((len(self), self.store.width))

    @property
    def dtype(self) -> torch.dtype:
        return FIELD_DTYPES[self.name]

    @property
    def ndim(self) -> int:
        return 2

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def store_rows(self, idx) -> tuple[torch.Tensor, bool]:
        """The store rows of ``idx`` (an int, slice, index list/array/tensor or bool mask) and
        whether ``idx`` was a single row."""
        n = len(self)
        single = isinstance(idx, (int, np.integer)) or (
            isinstance(idx, torch.Tensor) and idx.ndim == 0)
        if isinstance(idx, slice):
            sel = torch.arange(n)[idx]
        else:
            if isinstance(idx, bool) or not isinstance(
                    idx, (int, np.integer, list, tuple, range, np.ndarray, torch.Tensor)):
                raise TypeError(f"RowField[{self.name}]: rows are indexed by an int, a slice or "
                                f"a 1-D index array; got {type(idx).__name__}")
            sel = torch.as_tensor(np.asarray(idx) if isinstance(idx, (list, tuple, range))
                                  else idx)
            if sel.dtype == torch.bool:
                if tuple(sel.shape) != (n,):
                    raise IndexError(f"RowField[{self.name}]: a bool index must have shape "
                                     f"({n},); got {tuple(sel.shape)}")
                sel = sel.nonzero().reshape(-1)
            sel = sel.to(torch.long).reshape(-1)
            if sel.numel() and (int(sel.min()) < -n or int(sel.max()) >= n):
                bad = int(sel[(sel < -n) | (sel >= n)][0])
                raise IndexError(f"RowField[{self.name}]: index {bad} is out of range for "
                                 f"{n} rows")
            sel = torch.where(sel < 0, sel + n, sel)
        rows = sel if self.rows is None else self.rows[sel]
        return rows, single

    def __getitem__(self, idx) -> torch.Tensor:
        rows, single = self.store_rows(idx)
        t = self.store.rows(rows, (self.name,))[self.name]
        return t[0] if single else t

    def take(self, idx) -> RowField:
        """The rows ``idx`` of this field as a field of their own (nothing is read)."""
        rows, _ = self.store_rows(idx)
        return RowField(self.store, self.name, rows)

    def __repr__(self) -> str:
        return (f"RowField({self.name!r}, shape={tuple(self.shape)}, dtype={self.dtype}, "
                f"store holds {self.store.rows_held}/{self.store.max_rows} rows)")

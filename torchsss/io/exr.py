"""HDR image I/O: OpenEXR read/write with named channels and typed attributes, PNG previews.

Images are ``(C, H, W)`` float32 tensors with one name per channel. Files written here carry a
``torchsss_meta`` string attribute (JSON) holding the channel order, the exact user attributes
(types and float64 precision preserved; native EXR float attributes are only 32-bit) and a CRC-32
per channel, so a reader here detects silent corruption inside compressed chunks, which the
OpenEXR library itself does not. Files from other tools read fine without it.

Every failure raises :class:`ExrError` (a ``ValueError``) naming the file and the problem:
missing file, not an EXR, truncated or corrupt pixel data, a missing channel, a checksum mismatch,
NaN/inf pixels (counted per channel; never passed on silently unless ``allow_nonfinite=True``).
Writes are atomic (temporary file, then rename).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import sys
import tempfile
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.io.files import atomic_write

__all__ = ["ExrError", "ExrImage", "read_exr", "write_exr", "exr_info", "write_png_preview",
           "tone_map"]

META_KEY = "torchsss_meta"
META_FORMAT = 1
HALF_MAX = 65504.0

# Attributes every EXR header has (or may have) that are not user metadata.
_STANDARD_ATTRS = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
    "screenWindowCenter", "screenWindowWidth", "type", "tiles", "name", "version", "chunkCount",
    "view", "multiView",
})

_COMPRESSION = {
    "none": "NO_COMPRESSION", "zip": "ZIP_COMPRESSION", "zips": "ZIPS_COMPRESSION",
    "piz": "PIZ_COMPRESSION", "rle": "RLE_COMPRESSION", "pxr24": "PXR24_COMPRESSION",
}


class ExrError(TorchSSSValueError):
    """An EXR file could not be read or written; the message names the file and the problem."""


@dataclass(frozen=True)
class ExrImage:
    """An HDR image read from an EXR file.

    Attributes:
        data: ``(C, H, W)`` float32 tensor (half channels are widened to float32).
        channels: the ``C`` channel names, in ``data`` order.
        attrs: user header attributes (everything but the standard EXR ones).
        pixel_types: per channel the stored type, ``"half"``, ``"float"`` or ``"uint"``.
        path: the file it came from (``None`` if not from a file).
    """

    data: torch.Tensor
    channels: list[str]
    attrs: dict = field(default_factory=dict)
    pixel_types: dict = field(default_factory=dict)
    path: str | None = None

    @property
    def height(self) -> int:
        return int(self.data.shape[-2])

    @property
    def width(self) -> int:
        return int(self.data.shape[-1])

    def channel(self, name: str) -> torch.Tensor:
        """The ``(H, W)`` plane of channel ``name``."""
        if name not in self.channels:
            raise ExrError(
                f"ExrImage.channel(): name must be one of {self.channels}; got {name!r}"
            )
        return self.data[self.channels.index(name)]


def _c_fflush() -> None:
    """Flush C stdio buffers (C++ std::cout writes through them), so the library's messages land
    in the capture rather than after it."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no libc symbol table
        pass


_CAPTURE_LOCK = threading.Lock()


@contextlib.contextmanager
def _capture_c_output():
    """Capture what the OpenEXR library prints on file descriptors 1 and 2 (for some truncations
    it never raises, it only prints), so the message goes into the error we raise instead of
    mixing into the caller's output (``exr-info --json`` must stay parseable).

    This redirects fds 1 and 2 for the whole process (other threads' output lands in the
    capture meanwhile), so :func:`_open` uses it only for files :func:`_scan_chunks` cannot
    vouch for (not a single-part scanline EXR, or an unreadable header); a file whose chunk
    table and chunk leaders are consistent is read without it. A lock keeps two captures from
    restoring each other's descriptors."""
    captured: list[str] = []
    saved: dict[int, int] = {}
    py_out = io.StringIO()
    with _CAPTURE_LOCK, tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd in (1, 2):
                with contextlib.suppress(OSError):
                    saved[fd] = os.dup(fd)
                    os.dup2(tmp.fileno(), fd)
            # The bindings may also print through Python's sys.stdout (pybind11 py::print).
            with contextlib.redirect_stdout(py_out), contextlib.redirect_stderr(py_out):
                yield captured
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            _c_fflush()
            for fd, dup in saved.items():
                os.dup2(dup, fd)
                os.close(dup)
            tmp.seek(0)
            captured.append(tmp.read().decode("utf-8", "replace").strip())
            captured.append(py_out.getvalue().strip())


# Scanlines per chunk for each EXR compression code (OpenEXR file layout).
_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}


def _scan_chunks(path: Path) -> str | None:
    """Check a single-part scanline EXR's chunk offset table and chunk leaders against the file
    size, without the OpenEXR library (which prints, rather than raises, for a bad leader).

    Returns ``None`` when the layout is consistent (the file can be read without capturing the
    library's output), ``"unknown"`` when this check does not apply (not an EXR, tiled, deep or
    multi-part, an unknown compression, an unreadable header), else a description of the
    truncation or corruption found.
    """
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8 or head[:4] != b"\x76\x2f\x31\x01":
                return "unknown"
            flags = struct.unpack("<i", head[4:])[0]
            if flags & (0x200 | 0x800 | 0x1000):  # tiled, deep, multi-part
                return "unknown"
            attrs: dict[str, bytes] = {}
            while True:
                name = _read_cstr(fh)
                if name is None:
                    return "unknown"
                if name == b"":
                    break
                typ = _read_cstr(fh)
                n = fh.read(4)
                if typ is None or len(n) < 4:
                    return "unknown"
                (nbytes,) = struct.unpack("<i", n)
                if nbytes < 0 or nbytes > size:
                    return "unknown"
                val = fh.read(nbytes)
                if len(val) < nbytes:
                    return "unknown"
                attrs[name.decode("latin-1")] = val
            if "dataWindow" not in attrs or "compression" not in attrs:
                return "unknown"
            _, ymin, _, ymax = struct.unpack("<4i", attrs["dataWindow"][:16])
            lpc = _LINES_PER_CHUNK.get(attrs["compression"][0])
            if lpc is None or ymax < ymin:
                return "unknown"
            n_chunks = -(-(ymax - ymin + 1) // lpc)
            if "chunkCount" in attrs:
                n_chunks = struct.unpack("<i", attrs["chunkCount"][:4])[0]
            table = fh.read(8 * n_chunks)
            if len(table) < 8 * n_chunks:
                return (f"the file ends inside its chunk offset table ({size} bytes; "
                        f"{n_chunks} chunks expected)")
            start = fh.tell()
            offsets = struct.unpack(f"<{n_chunks}Q", table)
            for k, off in enumerate(offsets):
                if off < start or off + 8 > size:
                    return (f"chunk {k} of {n_chunks} starts at byte {off}, outside the file "
                            f"({size} bytes)")
                fh.seek(off)
                y, packed = struct.unpack("<2i", fh.read(8))
                if y < ymin or y > ymax or (y - ymin) % lpc or packed < 0:
                    return f"chunk {k} of {n_chunks} (byte {off}) has a corrupt leader"
                if off + 8 + packed > size:
                    return (f"chunk {k} of {n_chunks} (scanline {y}) needs bytes up to "
                            f"{off + 8 + packed}; the file has {size}")
    except (OSError, struct.error, IndexError):
        return "unknown"
    return None


def _read_cstr(fh, limit: int = 256) -> bytes | None:
    """A NUL-terminated string of at most ``limit`` bytes, or None at EOF / too long."""
    out = bytearray()
    while len(out) <= limit:
        c = fh.read(1)
        if not c:
            return None
        if c == b"\x00":
            return bytes(out)
        out += c
    return None


def _to_numpy(data, fn: str) -> np.ndarray:
    if isinstance(data, torch.Tensor):
        data = data.detach().cpu().numpy()
    arr = np.asarray(data)
    if arr.dtype.kind not in "fiub":
        raise ExrError(f"{fn}(): data must be a real array; got dtype {arr.dtype}")
    return arr


def _json_safe(v, key: str):
    if isinstance(v, torch.Tensor):
        v = v.detach().cpu().numpy()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_json_safe(x, key) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_safe(x, key) for k, x in v.items()}
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise ExrError(
        f"write_exr(): attrs[{key!r}] must be a str, number, bool, None, list or dict; "
        f"got {type(v).__name__}"
    )


def _native_attr(v):
    """The value as a native EXR attribute, or None when EXR has no type for it (JSON only)."""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, int):
        return v if -(2**31) <= v < 2**31 else None
    if isinstance(v, float):
        return float(v)
    if isinstance(v, str):
        return v
    if isinstance(v, list) and len(v) in (2, 3) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
    ):
        return np.asarray(v, dtype=np.float32) if len(v) == 3 else tuple(float(x) for x in v)
    return None


def _crc(arr: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(arr).tobytes()) & 0xFFFFFFFF


def _nonfinite_report(planes: dict[str, np.ndarray]) -> str:
    parts = []
    for name, p in planes.items():
        if p.dtype.kind != "f":
            continue
        n_nan = int(np.isnan(p).sum())
        n_inf = int(np.isinf(p).sum())
        if n_nan or n_inf:
            parts.append(f"channel {name!r}: {n_nan} NaN, {n_inf} inf")
    return "; ".join(parts)


def write_exr(path, data, channels, attrs: dict | None = None, half=False, *,
              compression: str = "zip", allow_nonfinite: bool = False) -> None:
    """Write a ``(C, H, W)`` image as an EXR file, atomically.

    Args:
        path: destination file.
        data: ``(C, H, W)`` tensor or array (``(H, W)`` is accepted when one channel is named).
        channels: ``C`` unique channel names, e.g. ``["R", "G", "B"]`` or ``["response"]``.
        attrs: header attributes, e.g. ``{"units": "mm^-2", "wavelength_nm": [650.0, 532.0],
            "exposure_ms": 12.5, "laser_position_mm": [1.0, 2.0, 3.0], "camera_id": "cam0"}``.
            str/int/float/bool and 2- or 3-vectors are also stored as native EXR attributes
            (float as 32-bit, 3-vector as v3f); every value is stored exactly in ``torchsss_meta``.
        half: ``True`` stores every channel as 16-bit half, a list of names stores those as half;
            float32 otherwise.
        compression: one of ``none, zip, zips, piz, rle, pxr24``.
        allow_nonfinite: write NaN/inf pixels of ``data`` instead of raising. Finite values that
            the cast to the stored type would turn into inf (beyond +-65504 in half, +-3.4e38
            in float32) are an error either way: that is data loss, not data.

    Raises:
        ExrError: bad arguments or non-finite pixels; the destination is left untouched.
    """
    import OpenEXR

    fn = "write_exr"
    arr = _to_numpy(data, fn)
    if isinstance(channels, str):
        channels = [channels]
    channels = list(channels)
    if arr.ndim == 2 and len(channels) == 1:
        arr = arr[None]
    if arr.ndim != 3:
        raise ExrError(f"{fn}(): data must have shape (C, H, W); got {tuple(arr.shape)}")
    if arr.shape[1] < 1 or arr.shape[2] < 1:
        raise ExrError(f"{fn}(): data must have H, W >= 1; got {tuple(arr.shape)}")
    if len(channels) != arr.shape[0]:
        raise ExrError(
            f"{fn}(): channels must name each of the {arr.shape[0]} planes of data; "
            f"got {len(channels)} names {channels}"
        )
    if any(not isinstance(c, str) or not c for c in channels) or len(set(channels)) != len(
        channels
    ):
        raise ExrError(f"{fn}(): channels must be unique non-empty strings; got {channels}")
    if compression not in _COMPRESSION:
        raise ExrError(f"{fn}(): compression must be one of {list(_COMPRESSION)}; "
                       f"got {compression!r}")
    if isinstance(half, bool):
        half_set = set(channels) if half else set()
    else:
        half_set = set(half)
        unknown = sorted(half_set - set(channels))
        if unknown:
            raise ExrError(f"{fn}(): half must be a bool or a subset of channels; got {unknown}")

    # Checks run on the planes as stored (after the cast), so nothing the cast turns into inf
    # (|x| > 65504 in half, > 3.4e38 in float32) is written unnoticed.
    planes: dict[str, np.ndarray] = {}
    overflow = []
    for i, name in enumerate(channels):
        src = arr[i]
        typ = np.float16 if name in half_set else np.float32
        with np.errstate(over="ignore", invalid="ignore"):
            p = np.ascontiguousarray(src.astype(typ))  # non-contiguous planes are garbled
        planes[name] = p
        n_over = int((np.isinf(p) & np.isfinite(src)).sum())
        if n_over:
            kind = "half" if typ is np.float16 else "float32"
            overflow.append(f"channel {name!r}: {n_over} values beyond +-"
                            f"{float(np.finfo(typ).max):g} ({kind})")
    if overflow:
        raise ExrError(
            f"{fn}(): channels must lie within the range of their stored type for "
            f"{str(path)!r} (finite values would overflow to inf); got {'; '.join(overflow)}"
        )
    if not allow_nonfinite:
        report = _nonfinite_report(planes)
        if report:
            raise ExrError(f"{fn}(): data must be finite for {str(path)!r}; got {report}")

    user = {} if attrs is None else dict(attrs)
    header = {
        "compression": getattr(OpenEXR, _COMPRESSION[compression]),
        "type": OpenEXR.scanlineimage,
    }
    safe = {}
    for k, v in user.items():
        if not isinstance(k, str) or not k or k in _STANDARD_ATTRS or k == META_KEY:
            raise ExrError(
                f"{fn}(): attrs keys must be non-empty strings other than the standard EXR "
                f"attributes and {META_KEY!r}; got {k!r}"
            )
        safe[k] = _json_safe(v, k)
        native = _native_attr(safe[k])
        if native is not None:
            header[k] = native
    meta = {
        "format": META_FORMAT,
        "channels": channels,
        "attrs": safe,
        "crc32": {c: _crc(p) for c, p in planes.items()},
    }
    try:
        header[META_KEY] = json.dumps(meta, allow_nan=True)
    except (TypeError, ValueError) as exc:  # pragma: no cover - _json_safe covers the types
        raise ExrError(f"{fn}(): attrs must be JSON-serializable; got {exc}") from None

    with atomic_write(path, mode=None, suffix=".exr") as tmp:
        try:
            OpenEXR.File(header, planes).write(str(tmp))
        except (RuntimeError, ValueError, TypeError) as exc:
            raise ExrError(f"{fn}(): could not write {str(path)!r}: {exc}") from None


def _plain(v):
    """A header attribute as a plain Python value."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, (str, int, float, bool, list)) or v is None:
        return v
    return str(v)


def _open(path, fn: str):
    import OpenEXR

    p = Path(path)
    if not p.exists():
        raise ExrError(f"{fn}(): path must name an existing file; got {str(path)!r} (not found)")
    if p.is_dir():
        raise ExrError(f"{fn}(): path must name a file; got directory {str(path)!r}")
    problem = _scan_chunks(p)
    if problem not in (None, "unknown"):
        raise ExrError(f"{fn}(): {str(path)!r} is truncated or corrupt: its pixel data could not "
                       f"be read: {problem}")
    msg: list[str] = []
    # Capture the library's printing only where the scan could not vouch for the file.
    with _capture_c_output() if problem == "unknown" else contextlib.nullcontext(msg) as msg:
        try:
            f = OpenEXR.File(str(p), separate_channels=True)
        except (RuntimeError, ValueError) as exc:
            f = exc
    c_msg = " ".join(msg).strip()
    if isinstance(f, Exception):
        raise ExrError(
            f"{fn}(): {str(path)!r} is not a readable OpenEXR file (missing magic number, "
            f"corrupt or truncated header): {f}"
        ) from None
    if len(f.parts) == 0:
        detail = f": {c_msg.splitlines()[0]}" if c_msg else ""
        raise ExrError(
            f"{fn}(): {str(path)!r} is truncated or corrupt: its pixel data could not be "
            f"read{detail}"
        )
    return f


def _meta(header: dict):
    raw = header.get(META_KEY)
    if not isinstance(raw, str):
        return None
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == META_FORMAT else None


_RGBA_RANK = {"R": 0, "G": 1, "B": 2, "A": 3}


def _default_order(names) -> list[str]:
    """Channel order for a file without ``torchsss_meta``: OpenEXR stores names sorted (so an
    RGB file lists B, G, R); put R, G, B, A first in that order, then the others
    alphabetically, layer by layer (``diffuse.R, diffuse.G, ...`` the same way)."""
    def key(name: str):
        layer, _, base = name.rpartition(".")
        return (layer, _RGBA_RANK.get(base, len(_RGBA_RANK)), name)

    return sorted(names, key=key)


def read_exr(path, channels=None, *, allow_nonfinite: bool = False,
             verify: bool = True) -> ExrImage:
    """Read an EXR file into a ``(C, H, W)`` float32 tensor.

    Args:
        path: the file.
        channels: names to read, in the order wanted; ``None`` reads all (in the order they were
            written when the file came from :func:`write_exr`, else R, G, B, A first, then the
            others alphabetically, per layer).
        allow_nonfinite: return NaN/inf pixels instead of raising.
        verify: check the per-channel CRC-32 stored by :func:`write_exr` (when present).

    Returns:
        :class:`ExrImage` with ``data`` ``(C, H, W)`` float32, ``channels``, ``attrs``.

    Raises:
        ExrError: missing file, not an EXR, truncated/corrupt data, checksum mismatch, a missing
            channel, or non-finite pixels (with their count per channel).
    """
    return _read(path, channels, allow_nonfinite, verify)[0]


def _read(path, channels, allow_nonfinite: bool, verify: bool, fn: str = "read_exr"):
    """:func:`read_exr` returning ``(ExrImage, header)`` (the file opened once)."""
    f = _open(path, fn)
    header = f.header()
    try:
        stored = f.channels()
    except (RuntimeError, ValueError) as exc:
        raise ExrError(f"{fn}(): {str(path)!r} is truncated or corrupt: {exc}") from None
    meta = _meta(header)
    available = list(stored)
    if channels is None:
        order = meta["channels"] if meta and set(meta["channels"]) == set(available) else (
            _default_order(available))
    else:
        order = [channels] if isinstance(channels, str) else list(channels)
        missing = [c for c in order if c not in stored]
        if missing:
            raise ExrError(
                f"{fn}(): channels must name channels of {str(path)!r}; missing {missing} "
                f"(file has {sorted(available)})"
            )
        if len(set(order)) != len(order):
            raise ExrError(f"{fn}(): channels must be unique; got {order}")
    planes: dict[str, np.ndarray] = {}
    types: dict[str, str] = {}
    for c in order:
        px = stored[c].pixels
        if px is None or px.ndim != 2:
            raise ExrError(
                f"{fn}(): channel {c!r} of {str(path)!r} must be a 2-D plane; got "
                f"{None if px is None else px.shape} (subsampled or deep data is not supported)"
            )
        planes[c] = px
        types[c] = {"f2": "half", "f4": "float", "u4": "uint"}.get(px.dtype.str[1:], str(px.dtype))
    shapes = {p.shape for p in planes.values()}
    if len(shapes) > 1:
        raise ExrError(f"{fn}(): channels of {str(path)!r} must share one size; got {shapes}")
    if verify and meta and isinstance(meta.get("crc32"), dict):
        for c, p in planes.items():
            want = meta["crc32"].get(c)
            if want is not None and _crc(p) != int(want):
                raise ExrError(
                    f"{fn}(): {str(path)!r} is corrupt: the checksum of channel {c!r} does not "
                    f"match the one stored when it was written"
                )
    if not allow_nonfinite:
        report = _nonfinite_report(planes)
        if report:
            raise ExrError(f"{fn}(): {str(path)!r} has non-finite pixels: {report}")
    if meta is not None:
        attrs = dict(meta.get("attrs", {}))
    else:
        attrs = {k: _plain(v) for k, v in header.items() if k not in _STANDARD_ATTRS}
    data = np.stack([p.astype(np.float32) for p in planes.values()]) if planes else np.zeros(
        (0, 0, 0), np.float32
    )
    return ExrImage(torch.from_numpy(data), order, attrs, types, str(path)), header


def exr_info(path) -> dict:
    """Channels, size, attributes and per-channel value ranges of an EXR file (never raises for
    NaN/inf; it counts them)."""
    img, header = _read(path, None, True, True, fn="exr_info")
    meta = _meta(header)
    stats = {}
    for i, c in enumerate(img.channels):
        p = img.data[i].numpy()
        fin = np.isfinite(p)
        stats[c] = {
            "type": img.pixel_types[c],
            "min": float(p[fin].min()) if fin.any() else None,
            "max": float(p[fin].max()) if fin.any() else None,
            "mean": float(p[fin].mean()) if fin.any() else None,
            "nan": int(np.isnan(p).sum()),
            "inf": int(np.isinf(p).sum()),
        }
    comp = header.get("compression")
    return {
        "path": str(path),
        "width": img.width,
        "height": img.height,
        "channels": img.channels,
        "compression": getattr(comp, "name", str(comp)),
        "attrs": img.attrs,
        "checksummed": bool(meta and meta.get("crc32")),
        "stats": stats,
    }


def tone_map(img, *, exposure: float = 0.0, method: str = "reinhard",
             auto: bool = True, percentile: float = 99.0) -> np.ndarray:
    """Map linear HDR values to display values in [0, 1] (before the sRGB curve).

    ``x = img * 2**exposure``; with ``auto`` it is first divided by the ``percentile`` of its
    positive finite values. ``method``: ``"reinhard"`` (x / (1 + x), scaled so 1 maps to 1 after
    auto exposure: ``2x / (1 + x)`` clipped), ``"clamp"`` (clip to [0, 1]), ``"log"``
    (``log1p(x) / log1p(max)``). NaN/inf are returned as NaN for the caller to flag.
    """
    from torchsss._checks import check_choice

    check_choice("tone_map", "method", method, ("reinhard", "clamp", "log"))
    x = _to_numpy(img, "tone_map").astype(np.float64)
    bad = ~np.isfinite(x)
    x = np.where(bad, 0.0, x)
    if auto:
        pos = x[(x > 0) & ~bad]
        if pos.size:
            x = x / np.percentile(pos, percentile)
    x = np.maximum(x * 2.0**exposure, 0.0)
    if method == "reinhard":
        y = np.clip(2.0 * x / (1.0 + x), 0.0, 1.0)
    elif method == "clamp":
        y = np.clip(x, 0.0, 1.0)
    else:
        m = x.max()
        y = np.log1p(x) / np.log1p(m) if m > 0 else x
    y[bad] = np.nan
    return y


def _srgb(y: np.ndarray) -> np.ndarray:
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(np.maximum(y, 0), 1 / 2.4) - 0.055)


def write_png_preview(path, img, *, exposure: float = 0.0, method: str = "reinhard",
                      auto: bool = True, srgb: bool = True, cmap: str | None = None) -> None:
    """Write a tone-mapped 8-bit PNG of an HDR image for people to look at (atomically).

    Args:
        path: destination ``.png``.
        img: ``(C, H, W)`` with C = 1 or 3, or ``(H, W)``; tensor or array, linear values.
        exposure, method, auto: see :func:`tone_map`.
        srgb: apply the sRGB transfer curve (set False for data already display-referred).
        cmap: a matplotlib colormap name for single-channel images (grey when None).

    NaN/inf pixels are drawn magenta so they are seen, not hidden.
    """
    from PIL import Image

    arr = _to_numpy(img, "write_png_preview")
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[0] not in (1, 3):
        raise TorchSSSValueError(
            f"write_png_preview(): img must have shape (H, W), (1, H, W) or (3, H, W); "
            f"got {tuple(arr.shape)}"
        )
    y = tone_map(arr, exposure=exposure, method=method, auto=auto)
    bad = np.isnan(y).any(axis=0)
    y = np.nan_to_num(y, nan=0.0)
    if srgb:
        y = _srgb(y)
    if y.shape[0] == 1 and cmap is not None:
        import matplotlib

        rgb = matplotlib.colormaps[cmap](y[0])[..., :3]
    else:
        rgb = np.repeat(y, 3, axis=0).transpose(1, 2, 0) if y.shape[0] == 1 else y.transpose(
            1, 2, 0
        )
    out = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    out[bad] = (255, 0, 255)
    with atomic_write(path, "wb") as fh:
        Image.fromarray(np.ascontiguousarray(out)).save(fh, format="PNG")

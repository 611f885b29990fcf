"""One EXR per frame: pixels in channel ``Y`` (float32 counts) and the frame's record as header
attributes. EXR header floats are 32-bit, so times are stored as decimal strings."""

from __future__ import annotations

import os
import zlib

import numpy as np
import OpenEXR

from torchsss.io.files import atomic_path

from .errors import RigError

FRAME_FORMAT = "rig-frame/1"
_COMPRESSION = {
    "none": OpenEXR.NO_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION, "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
}


_threads_set = False


class FrameFileError(RigError):
    """A frame file that cannot be read or fails its checks."""


def pixels_crc32(data: np.ndarray) -> str:
    return f"{zlib.crc32(np.ascontiguousarray(data, dtype=np.float32).tobytes()) & 0xFFFFFFFF:08x}"


def _attr(v):
    # OpenEXR accepts only Python str/int/float (not numpy scalars, None or bool).
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    if v is None:
        return ""
    return v


def write_frame(path: str | os.PathLike, data: np.ndarray, attrs: dict, *,
                compression: str = "zip", tmp_dir: str | os.PathLike | None = None,
                fsync: bool = True, fsync_dir: bool = True) -> None:
    """Write ``data`` (``(H, W)``) atomically with ``attrs`` as header attributes.

    Adds ``rig_format`` and ``pixels_crc32`` (EXR can fail silently on damaged chunks). OpenEXR's
    own thread pool compresses the lines (one thread per core, set on the first call).
    """
    global _threads_set
    if not _threads_set:
        if OpenEXR.global_thread_count() == 0:
            OpenEXR.set_global_thread_count(min(8, os.cpu_count() or 1))
        _threads_set = True
    y = np.ascontiguousarray(data, dtype=np.float32)  # non-contiguous arrays write garbage
    if y.ndim != 2:
        raise ValueError(f"write_frame(): data must be (H, W); got shape {y.shape}")
    header = {"compression": _COMPRESSION[compression], "type": OpenEXR.scanlineimage,
              "rig_format": FRAME_FORMAT, "pixels_crc32": pixels_crc32(y)}
    header.update({k: _attr(v) for k, v in attrs.items()})
    with atomic_path(path, tmp_dir=tmp_dir, fsync=fsync, fsync_dir=fsync_dir) as tmp:
        OpenEXR.File(header, {"Y": y}).write(tmp)


def read_frame(path: str | os.PathLike, *, verify: bool = True) -> tuple[np.ndarray, dict]:
    """``(data (H, W) float32, attributes)``; raises :class:`FrameFileError` on a bad file."""
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        if not f.parts:
            raise FrameFileError(f"read_frame(): {path}: no readable part (truncated?)")
        header = dict(f.header())
        data = np.array(f.channels()["Y"].pixels, dtype=np.float32)
    except (RuntimeError, ValueError, KeyError) as exc:
        raise FrameFileError(f"read_frame(): {path}: {exc}") from None
    if header.get("rig_format") != FRAME_FORMAT:
        raise FrameFileError(f"read_frame(): {path}: not a {FRAME_FORMAT} file")
    if verify and header.get("pixels_crc32") != pixels_crc32(data):
        raise FrameFileError(f"read_frame(): {path}: pixel checksum mismatch")
    return data, header

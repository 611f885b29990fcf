"""A tiny atomic write helper (rig must not import torchsss): temp file, fsync, rename."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def fsync_path(path: str | os.PathLike, directory: bool = False) -> None:
    fd = os.open(str(path), os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, tmp_dir: str | os.PathLike | None = None,
                fsync: bool = True, fsync_dir: bool = True):
    """Yield a temporary path (``str``) to write; on success it is renamed over ``path``.

    The temporary file lives in ``tmp_dir`` (same file system) or next to ``path``; on any error
    it is removed and ``path`` is untouched. With ``fsync`` the data are flushed to disk before
    the rename, and with ``fsync_dir`` too the folder entry after it.
    """
    path = Path(path)
    folder = Path(tmp_dir) if tmp_dir is not None else path.parent
    tmp = folder / f".{path.name}.{os.getpid()}.tmp"
    try:
        yield str(tmp)
        if fsync:
            fsync_path(tmp)
        os.replace(tmp, path)
        if fsync and fsync_dir:
            fsync_path(path.parent, directory=True)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)

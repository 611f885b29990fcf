"""Atomic file writes and file digests: nothing is ever left half-written under its final name.

The one implementation of atomic writes for torchsss and ``rig``: :func:`atomic_path` (yields a
temporary path, for writers that write by name) and :func:`atomic_write` (yields an open file,
built on it), plus :func:`write_json`, :func:`write_text`, :func:`fsync_path`, the process umask
(:func:`current_umask`) and :func:`sha256_file`.

Must not import torch, numpy or anything of torchsss: ``rig`` (which never needs torch) imports it.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import secrets
import threading
from pathlib import Path

__all__ = [
    "atomic_path", "atomic_write", "current_umask", "fsync_path", "sha256_file", "write_json",
    "write_text", "DISK_FULL_ERRNOS", "disk_full_cause",
]

# errno values that mean the file system has no room left (a quota counts as a full disk)
DISK_FULL_ERRNOS = frozenset(e for e in (getattr(errno, "ENOSPC", None),
                                         getattr(errno, "EDQUOT", None)) if e is not None)


def disk_full_cause(exc: BaseException | None) -> OSError | None:
    """The ``OSError`` with a disk-full errno in ``exc``'s cause/context chain, else ``None``.

    Writers wrap it (``torch.save`` raises a ``RuntimeError`` whose context is the
    ``OSError(ENOSPC)``; the ONNX exporter raises its own error type), so the chain is walked.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    Linux reports it in ``/proc/self/status`` (``Umask:`` line, kernel >= 4.7); elsewhere it is
    read by setting and restoring it (``os.umask`` has no read-only form) under a lock, so two
    writers in this process never see each other's temporary value.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o077)
        os.umask(old)
    return old


def fsync_path(path: str | os.PathLike, directory: bool = False) -> None:
    """Flush a file's data (or, with ``directory``, a folder's entries) to disk by its path."""
    fd = os.open(str(path), os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create_temp(folder: Path, name: str, suffix: str) -> Path:
    # O_EXCL with mode 0o666: the kernel applies the umask (and a folder's default ACL) exactly
    # as for an ordinary open(path, "w"), so the final file needs no chmod (mkstemp gives 0o600).
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = folder / f".{name}.{secrets.token_hex(4)}.tmp{suffix}"
        try:
            os.close(os.open(tmp, flags, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"atomic_path(): no free temporary name for {name} in {folder}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None,
                tmp_dir: str | os.PathLike | None = None, fsync: bool = True,
                fsync_dir: bool = True):
    """Yield a temporary path (``str``) to write; on success it is renamed over ``path``.

    The temporary file is created empty, named ``.<name>.<random>.tmp<suffix>`` (a reader can
    recognise what a killed writer left by the ``.<name>.`` prefix) in ``tmp_dir`` (which must be
    on the same file system) or next to ``path``, whose folder is created if missing. It has the
    permissions an ordinary ``open(path, "w")`` would give (``0o666 & ~umask``). On any exception
    it is removed and ``path`` is untouched.

    Args:
        path: the final file.
        suffix: the temporary file's extension (default: ``path``'s; some writers choose their
            format from it).
        tmp_dir: folder for the temporary file (default: ``path``'s folder).
        fsync: flush the data to disk before the rename.
        fsync_dir: with ``fsync``, flush ``path``'s folder entry after the rename too (a caller
            that writes many files into one folder may pass False and :func:`fsync_path` the
            folder once).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = Path(tmp_dir) if tmp_dir is not None else path.parent
    tmp = _create_temp(folder, path.name, suffix if suffix is not None else path.suffix)
    try:
        yield str(tmp)
        if fsync:
            fsync_path(tmp)
        os.replace(tmp, path)
        tmp = None
        if fsync and fsync_dir:
            fsync_path(path.parent, directory=True)
    finally:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str | None = "wb", suffix: str | None = None, *,
                 encoding: str | None = None, tmp_dir: str | os.PathLike | None = None,
                 fsync: bool = True, fsync_dir: bool = True):
    """:func:`atomic_path` with the temporary file opened in ``mode`` (``"wb"`` or ``"w"``).

    Yields:
        an open file object (text files in ``encoding``, default the locale's, as ``open``), or
        the temporary path (``str``) when ``mode`` is ``None`` (for libraries that write by
        name). The other options as for :func:`atomic_path`.
    """
    with atomic_path(path, suffix=suffix, tmp_dir=tmp_dir, fsync=fsync,
                     fsync_dir=fsync_dir) as tmp:
        if mode is None:
            yield tmp
        else:
            with open(tmp, mode, encoding=encoding) as f:
                yield f


def write_json(path: str | os.PathLike, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON atomically (one trailing newline)."""
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=indent)
        f.write("\n")


def write_text(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    """Write ``text`` (UTF-8) atomically."""
    with atomic_write(path, "w", encoding="utf-8", fsync=fsync) as f:
        f.write(text)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()

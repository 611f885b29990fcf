"""What the ``torchsss`` commands write: one overwrite policy and whole-or-nothing outputs.

- :func:`add_overwrite` / :func:`refuse_existing`: every command refuses an existing output
  (a file, or a folder that is not empty) unless ``--overwrite`` is given; the check runs before
  any work, and the message names the path and the flag (docs/cli.md).
- :func:`writing`: a full disk while writing ``path`` becomes one ``DiskFullError`` line naming
  ``path`` (exit 1) whatever the writer wrapped the ``OSError(ENOSPC)`` in.
- :func:`replacing`: ``--overwrite`` of outputs written in place: the old ones are moved aside
  and deleted only when the command succeeds (restored when it fails).
- :func:`staged_dir`: a folder output is written into a hidden sibling and renamed into place at
  the end, so a failed or killed run never leaves a half-written folder under the final name.

A module of the CLI (its name starts with ``_``, so it is not a subcommand).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from pathlib import Path

from torchsss.cli import CLIError, DiskFullError, disk_full_cause

__all__ = ["add_overwrite", "refuse_existing", "replacing", "staged_dir", "writing"]


def add_overwrite(p) -> None:
    """Add ``--overwrite`` to a subcommand's parser."""
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (default: refuse them)")


def _occupied(path: Path) -> bool:
    if path.is_dir() and not path.is_symlink():
        return any(path.iterdir())
    return path.exists() or path.is_symlink()


def refuse_existing(args, *outputs) -> None:
    """Raise ``CLIError`` for the first existing output unless ``args.overwrite``.

    Args:
        args: the parsed arguments (``overwrite`` read; absent counts as False).
        outputs: ``(flag, path)`` pairs; a ``None`` path is skipped. An empty folder is not an
            existing output.
    """
    if getattr(args, "overwrite", False):
        return
    for flag, path in outputs:
        if path is not None and _occupied(Path(path)):
            raise CLIError(f"{flag} {str(path)!r} exists; pass --overwrite to replace it")


@contextlib.contextmanager
def writing(path):
    """Turn a full disk inside the block into ``DiskFullError`` naming ``path`` (exit 1)."""
    try:
        yield
    except DiskFullError:
        raise
    except Exception as exc:
        if disk_full_cause(exc) is not None:
            raise DiskFullError(f"no space left on device writing {str(path)!r}") from exc
        raise


def _sibling(path: Path, tag: str) -> Path:
    return path.with_name(f".{path.name}.{tag}-{secrets.token_hex(4)}")


@contextlib.contextmanager
def staged_dir(out):
    """Yield a new hidden folder next to ``out``; on success it becomes ``out``.

    An existing ``out`` (which the caller has allowed with ``--overwrite``) is replaced only
    after the new folder is complete: it is renamed aside, the new one renamed in, and the old
    one removed. On any exception (Ctrl-C included) the staging folder is removed and ``out``
    is untouched. A ``kill -9`` leaves only the hidden ``.<name>.partial-<hex>`` folder.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(out, "partial")
    tmp.mkdir()
    old = None
    try:
        yield tmp
        if out.is_dir() and not out.is_symlink():
            old = _sibling(out, "old")
            os.replace(out, old)
        elif out.exists() or out.is_symlink():
            out.unlink()
        os.replace(tmp, out)
    except BaseException:
        if old is not None and not out.exists():
            os.replace(old, out)  # the swap failed half way: put the old folder back
            old = None
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def replacing(overwrite: bool, *paths):
    """With ``overwrite``: move the existing ``paths`` aside (hidden siblings) for the block;
    on success delete them, on any failure (Ctrl-C included) delete what the block wrote there
    and put them back. For outputs a command writes in place (``fit``'s checkpoint, ``demo``'s
    and ``simulate``'s folders); a ``kill -9`` leaves the new, partly written outputs (resumable
    where the command resumes) and the old ones as hidden ``.<name>.old-<hex>`` siblings."""
    moved = []
    if overwrite:
        for p in (Path(p) for p in paths if p is not None):
            if p.exists() or p.is_symlink():
                aside = _sibling(p, "old")
                os.replace(p, aside)
                moved.append((p, aside))
    try:
        yield
    except BaseException:
        for p, aside in moved:
            _remove(p)
            os.replace(aside, p)
        raise
    for _, aside in moved:
        _remove(aside)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)

"""The ``torchsss`` command line.

Each subcommand lives in its own module in this package and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` (a callable taking the parsed ``argparse.Namespace`` and
returning an exit status). Modules are discovered automatically, so adding a subcommand touches
no shared file.

Errors the user can fix (bad arguments, bad files) are raised as ``CLIError`` or ``ValueError`` and
printed as one line ``torchsss <cmd>: error: ...`` with exit status 2, never as a traceback; so are
argument-parsing errors. A full disk (``DiskFullError``, or any error caused by ``ENOSPC``) is one
line with exit status 1. Outputs follow one policy (``torchsss.cli._outputs``, docs/cli.md): an
existing output is refused unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys

from torchsss._cli_errors import report_error
from torchsss.io.files import DISK_FULL_ERRNOS, disk_full_cause  # noqa: F401 (re-exported)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status ``exit_code`` (2)."""

    exit_code = 2


class DiskFullError(CLIError):
    """The disk filled while writing an output: one line naming the path, exit status 1."""

    exit_code = 1


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (``prog: error: ...``), exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def print_json(obj) -> None:
    """Machine-readable output for ``--json``: one JSON document on stdout."""
    json.dump(obj, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(o):
    try:
        import numpy as np
        import torch

        if isinstance(o, torch.Tensor):
            return o.detach().cpu().tolist()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def build_parser() -> argparse.ArgumentParser:
    from torchsss import __version__

    parser = _Parser(
        prog="torchsss",
        description="Learned-plus-physical subsurface light transport for translucent objects.",
    )
    parser.add_argument("--version", action="version", version=f"torchsss {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(mod, "register"):
            mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return _leave_rank(_main(argv))


def _leave_rank(rc: int) -> int:
    """Under torchrun, a rank whose command has finished (its files written and closed, the
    fit's final barrier passed) leaves by ``os._exit``: tearing gloo down while the other rank
    tears down too aborts a rank now and then (``terminate called without an active exception``,
    SIGABRT after a complete fit: seen in CI with the process group destroyed at exit, and
    before that with it left to interpreter finalization). Without torchrun, a plain return."""
    dist = sys.modules.get("torch.distributed")
    if dist is None or not dist.is_available() or not dist.is_initialized():
        return rc
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:
        # the reader went away (`torchsss materials | head`): stop quietly, and point stdout at
        # /dev/null so the interpreter's final flush does not complain either
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 0
    except (CLIError, ValueError, OSError, KeyError, RuntimeError) as exc:
        if isinstance(exc, CLIError):
            return report_error("torchsss", args.command, exc, code=exc.exit_code)
        full = disk_full_cause(exc)
        if full is not None:
            where = f" writing {str(full.filename)!r}" if full.filename else ""
            return report_error("torchsss", args.command,
                                DiskFullError(f"no space left on device{where}"), code=1)
        from torchsss.fit.distributed import RankFailure

        if isinstance(exc, RankFailure):  # another torchrun rank died: exit 1, one line
            return report_error("torchsss", args.command, exc, code=1)
        if isinstance(exc, RuntimeError):
            raise  # a bug, not a user error: keep the traceback
        return report_error("torchsss", args.command, exc)
    except KeyboardInterrupt:
        print(f"torchsss {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``torchsss`` command line.

Each subcommand lives in its own module in this package and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` (a callable taking the parsed ``argparse.Namespace`` and
returning an exit status). Modules are discovered automatically, so adding a subcommand touches
no shared file.

Errors the user can fix (bad arguments, bad files) are raised as ``CLIError`` or ``ValueError`` and
printed as one line ``torchsss <cmd>: error: ...`` with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

from torchsss._cli_errors import report_error


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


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

    parser = argparse.ArgumentParser(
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
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = args.func(args)
    except (CLIError, ValueError, OSError, KeyError) as exc:
        return report_error("torchsss", args.command, exc)
    except KeyboardInterrupt:
        print(f"torchsss {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

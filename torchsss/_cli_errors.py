"""The one-line error report of the command lines: ``<prog> <command>: error: <message>``.

Both command lines use it: ``torchsss`` (:mod:`torchsss.cli`) and ``rig`` (:mod:`rig.cli`), so a
user error reads the same in both, as one line on stderr and never as a traceback; each CLI picks
which exceptions are user errors and their exit status.

Why this room: ``rig`` must not import torch, and no code but the CLI itself may import
:mod:`torchsss.cli` (the top stage). The top level of torchsss, beside :mod:`torchsss._checks`,
is the lowest stage; :mod:`torchsss.io` is the room for files, not for messages. Must not import
torch, numpy or any other module of torchsss (the standard library only): ``rig`` imports it.
"""

from __future__ import annotations

import sys
from typing import TextIO

__all__ = ["error_message", "report_error"]


def error_message(exc: BaseException) -> str:
    """The text of a user-facing error.

    A ``KeyError`` gives its key (``str(KeyError)`` would quote it), an ``OSError`` whose text
    does not show its file name gives ``"<strerror>: <filename>"``, anything else ``str(exc)``.
    """
    msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in str(msg):
        msg = f"{exc.strerror or exc}: {exc.filename}"
    return str(msg)


def report_error(prog: str, command: str, exc: BaseException, *, label: str = "error",
                 code: int = 2, stream: TextIO | None = None) -> int:
    """Print ``"<prog> <command>: <label>: <message>"`` as one line; return ``code``.

    Args:
        prog: the program's name (``"torchsss"``, ``"rig"``).
        command: the subcommand that failed.
        exc: the exception; its text is :func:`error_message`'s.
        label: ``"error"`` for a user error; ``rig`` says ``"device error"`` for a device's.
        code: the exit status to return (2 for a user error).
        stream: where to print (default ``sys.stderr``).
    """
    print(f"{prog} {command}: {label}: {error_message(exc)}",
          file=sys.stderr if stream is None else stream)
    return code

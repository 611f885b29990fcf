"""Strict range checks, run before anything is sent to a device.

Messages read ``"<function>(): <arg> must <rule>; got <value>"`` like the rest of the project.
"""

from __future__ import annotations

import math
import numbers

from .errors import RigValueError


def check_int(fn: str, name: str, value, lo: int, hi: int) -> int:
    """An integer in ``[lo, hi]`` (bools and floats with a fraction are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise RigValueError(f"{fn}(): {name} must be an integer in [{lo}, {hi}]; got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise RigValueError(f"{fn}(): {name} must be an integer in [{lo}, {hi}]; got {value!r}")
    return value


def check_float(fn: str, name: str, value, lo: float, hi: float, *, lo_open: bool = False,
                hi_open: bool = False) -> float:
    """A finite real number in the interval; ``lo_open``/``hi_open`` exclude the ends."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise RigValueError(f"{fn}(): {name} must be a real number; got {value!r}")
    v = float(value)
    lb = "(" if lo_open else "["
    rb = ")" if hi_open else "]"
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        raise RigValueError(f"{fn}(): {name} must be in {lb}{lo}, {hi}{rb}; got {value!r}")
    return v


def check_choice(fn: str, name: str, value, choices) -> object:
    """One of ``choices`` (compared with ``==``)."""
    if value not in tuple(choices):
        raise RigValueError(f"{fn}(): {name} must be one of {list(choices)}; got {value!r}")
    return value

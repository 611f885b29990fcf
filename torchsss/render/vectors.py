"""Checked inputs of the render stage, shared by its lights and its camera: 3-vectors [mm], unit
directions, per-channel values, the look-at frame of a camera or projector, and the error type.

Each checker takes the calling function's name ``fn`` so the message reads
``"<fn>(): <arg> must <rule>; got <value>"``.

Imports numpy and ``torchsss._checks`` only; never another render module, nor ``torchsss.demo``
or ``torchsss.cli``.
"""

from __future__ import annotations

import numpy as np

from torchsss._checks import TorchSSSValueError

__all__ = ["RelightError", "vec3", "unit_vector", "per_channel", "look_at_frame"]


class RelightError(TorchSSSValueError):
    """A relighting input that cannot be used; the message says which and why."""


def vec3(fn: str, name: str, v) -> np.ndarray:
    """``v`` as a ``(3,)`` float64 array of finite numbers (a position [mm] or a direction)."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise RelightError(f"{fn}(): {name} must be 3 finite numbers (mm); got {v!r}")
    return a


def unit_vector(fn: str, name: str, v) -> np.ndarray:
    """``v`` (3 finite numbers, not all zero) scaled to unit length, ``(3,)`` float64."""
    a = vec3(fn, name, v)
    n = np.linalg.norm(a)
    if not n > 0:
        raise RelightError(f"{fn}(): {name} must be a non-zero vector; got {v!r}")
    return a / n


def per_channel(fn: str, name: str, v, channels: int) -> np.ndarray:
    """One number >= 0 (repeated) or one per channel, as a ``(channels,)`` float64 array."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, channels)
    if a.shape != (channels,) or not np.isfinite(a).all() or (a < 0).any():
        raise RelightError(f"{fn}(): {name} must be one number >= 0 or {channels} of them (one "
                           f"per channel); got {v!r}")
    return a


def look_at_frame(fn: str, eye: np.ndarray, target: np.ndarray, up
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The orthonormal frame ``(forward, right, up)`` of a pinhole at ``eye`` looking at
    ``target`` (``(3,)`` each) with ``up`` as the image's up hint (another one is picked when
    the view is along ``up``)."""
    f = target - eye
    if not np.linalg.norm(f) > 0:
        raise RelightError(f"{fn}(): the target must differ from the position; got {eye}")
    f = f / np.linalg.norm(f)
    up = unit_vector(fn, "up", up)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:  # looking along up: pick another up
        r = np.cross(f, np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0, 0]))
    r = r / np.linalg.norm(r)
    return f, r, np.cross(r, f)

"""Input validation shared by every public function.

Messages read ``"<function>(): <arg> must <rule>; got <value>"`` (STYLE.md). Data-dependent checks
(finiteness, sign) step aside while tracing, exporting or compiling; shape checks always run.
:func:`check_edges` is the one validator of bin edges (``r_edges``, ``xy_edges``).

The lowest stage: imports torch and numpy, never another module of torchsss.
"""

from __future__ import annotations

import functools

import numpy as np
import torch


class TorchSSSValueError(ValueError):
    """Bad input to a torchsss function; the message names the function, argument and value."""


def _tracing() -> bool:
    if torch.jit.is_tracing() or torch.jit.is_scripting():
        return True
    try:
        if torch.compiler.is_compiling():
            return True
    except AttributeError:  # pragma: no cover - older torch
        pass
    try:
        from torch.onnx import is_in_onnx_export

        return bool(is_in_onnx_export())
    except Exception:  # pragma: no cover
        return False


def _describe(x: torch.Tensor, bad: torch.Tensor) -> str:
    vals = x.detach()[bad].flatten()[:3].tolist()
    n = int(bad.sum())
    more = f" ({n} entries)" if n > 1 else ""
    return f"{vals if len(vals) > 1 else vals[0]}{more}"


def as_tensor(x, ref: torch.Tensor | None = None) -> torch.Tensor:
    """Turn a Python number or array into a tensor on ``ref``'s device and dtype (if floating)."""
    if isinstance(x, torch.Tensor):
        return x
    if ref is not None:
        return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    t = torch.as_tensor(x)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    return t


def common_float(fn: str, **tensors) -> dict[str, torch.Tensor]:
    """Convert arguments to tensors sharing one floating dtype and device.

    The dtype is the widest floating dtype among tensor arguments (Python numbers adopt it);
    tensors on different devices are an error, never moved silently.
    """
    ts = {k: v for k, v in tensors.items() if isinstance(v, torch.Tensor)}
    devices = {t.device for t in ts.values()}
    if len(devices) > 1:
        desc = ", ".join(f"{k} on {t.device}" for k, t in ts.items())
        raise TorchSSSValueError(f"{fn}(): tensors must share one device; got {desc}")
    device = next(iter(devices)) if devices else None
    fdt = [t.dtype for t in ts.values() if t.is_floating_point()]
    dtype = functools.reduce(torch.promote_types, fdt) if fdt else torch.get_default_dtype()
    out = {}
    for k, v in tensors.items():
        out[k] = torch.as_tensor(v, dtype=dtype, device=device)
    return out


def broadcast(fn: str, **tensors: torch.Tensor) -> None:
    """Raise if the tensors do not broadcast together (always runs, also while tracing)."""
    try:
        torch.broadcast_shapes(*(t.shape for t in tensors.values()))
    except RuntimeError:
        desc = ", ".join(f"{k} {tuple(t.shape)}" for k, t in tensors.items())
        raise TorchSSSValueError(f"{fn}(): arguments must broadcast together; got {desc}") from None


def check_finite(fn: str, name: str, x: torch.Tensor) -> None:
    if _tracing():
        return
    bad = ~torch.isfinite(x.detach())
    if bool(bad.any()):
        raise TorchSSSValueError(f"{fn}(): {name} must be finite; got {_describe(x, bad)}")


def check_nonneg(fn: str, name: str, x: torch.Tensor) -> None:
    check_finite(fn, name, x)
    if _tracing():
        return
    bad = x.detach() < 0
    if bool(bad.any()):
        raise TorchSSSValueError(f"{fn}(): {name} must be >= 0; got {_describe(x, bad)}")


def check_positive(fn: str, name: str, x: torch.Tensor) -> None:
    check_finite(fn, name, x)
    if _tracing():
        return
    bad = x.detach() <= 0
    if bool(bad.any()):
        raise TorchSSSValueError(f"{fn}(): {name} must be > 0; got {_describe(x, bad)}")


def check_range(fn: str, name: str, x: torch.Tensor, lo: float, hi: float) -> None:
    """lo <= x <= hi."""
    check_finite(fn, name, x)
    if _tracing():
        return
    bad = (x.detach() < lo) | (x.detach() > hi)
    if bool(bad.any()):
        raise TorchSSSValueError(
            f"{fn}(): {name} must lie in [{lo}, {hi}]; got {_describe(x, bad)}"
        )


def check_choice(fn: str, name: str, value, choices) -> None:
    if value not in choices:
        raise TorchSSSValueError(f"{fn}(): {name} must be one of {list(choices)}; got {value!r}")


def check_edges(fn: str, name: str, edges, *, nonneg: bool = False,
                error: type[Exception] = TorchSSSValueError,
                prefix: str | None = None) -> np.ndarray:
    """Bin edges (e.g. ``r_edges`` [mm]): 1-D, at least 2, finite, strictly increasing.

    Args:
        fn, name: the function and argument named in the message.
        edges: a sequence, array or tensor (detached and copied to the CPU).
        nonneg: also require ``edges[0] >= 0`` (radii).
        error: the exception type raised (a ValueError subclass, e.g. a file-format error).
        prefix: replaces ``"<fn>(): "`` at the start of the message (``"<path>: "`` for a file).

    Returns:
        the edges as a float64 numpy array ``(B+1,)``.
    """
    pre = f"{fn}(): " if prefix is None else prefix
    a = np.asarray(edges.detach().cpu() if isinstance(edges, torch.Tensor) else edges,
                   dtype=np.float64)
    if a.ndim != 1 or a.size < 2:
        raise error(f"{pre}{name} must be 1-D with at least 2 edges; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise error(f"{pre}{name} must be finite; got {a[~np.isfinite(a)][:3].tolist()}")
    if not np.all(np.diff(a) > 0):
        i = int(np.argmin(np.diff(a) > 0))
        raise error(f"{pre}{name} must be strictly increasing; got {a[i]} at index {i} "
                    f"followed by {a[i + 1]}")
    if nonneg and a[0] < 0:
        raise error(f"{pre}{name} must be >= 0; got {a[0]}")
    return a

"""Memory figures for the benchmark scripts (Linux ``/proc``): resident set size now and at its
peak, resetting the peak between phases, and the bytes a list of tensors holds."""

from __future__ import annotations


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size [MiB] of this process (VmRSS, VmHWM)."""
    cur = peak = float("nan")
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                cur = int(line.split()[1]) / 1024
            elif line.startswith("VmHWM:"):
                peak = int(line.split()[1]) / 1024
    return cur, peak


def reset_peak() -> None:
    """Reset VmHWM to the current RSS (``clear_refs`` 5), so the next peak is a phase's own."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def tensor_mb(ts) -> float:
    """MiB held by the tensors ``ts``."""
    return sum(t.numel() * t.element_size() for t in ts) / 2**20

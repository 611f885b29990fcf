"""The error of the capture stage: one line naming the problem and the value."""

from __future__ import annotations

__all__ = ["CalibrationError"]


class CalibrationError(ValueError):
    """Bad calibration input or file: the message names the field (or frames) and the value.

    A ``ValueError``, so the CLI prints it as one line with exit status 2.
    """

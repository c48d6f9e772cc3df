"""Checked number arguments for the command lines (``rtalloc`` and ``firmware-bridge``).

``argparse`` turns an :class:`argparse.ArgumentTypeError` raised here into its usual one-line
``error: argument --x: ...`` and exit status 2, so NaN, infinities and out-of-range values never
reach the code behind an option.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    integer: bool = False,
) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""

    def parse(text: str) -> float:
        try:
            value: float = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"{text} must be <= {hi:g}")
        return value

    parse.__name__ = "integer" if integer else "number"
    return parse


#: Rates [Hz], durations [s] and sample times [s] the tools accept.
RATE = number(0.0, 1e5, lo_open=True)
DURATION = number(0.0, 1e6, lo_open=True)
SAMPLE_TIME = number(0.0, 10.0, lo_open=True)
ANGLE_DEG = number(-360.0, 360.0)
ACCELERATION = number(-1e6, 1e6)
TIME_CONSTANT = number(0.0, 10.0)

"""What the two command lines (``rtalloc`` and ``firmware-bridge``) share: checked number
arguments, parsing that returns instead of exiting, and the one-line error policy.

``argparse`` turns an :class:`argparse.ArgumentTypeError` raised here into its usual one-line
``error: argument --x: ...`` and exit status 2, so NaN, infinities and out-of-range values never
reach the code behind an option.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any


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


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> Any:
    """The parsed arguments, or argparse's exit status (2 for bad input, 0 for --help) as an
    int, so that ``main()`` returns instead of exiting."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2


def run_command(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a subcommand: bad input and environment problems end in one line on stderr and exit
    status 2, Ctrl-C in 130; a traceback is left only for a bug."""
    try:
        return int(func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, RuntimeError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # a size no check foresaw: still one line
        print(f"error: out of memory ({exc or 'allocation failed'})", file=sys.stderr)
        return 2

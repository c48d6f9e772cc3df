"""What the two command lines (``rtalloc`` and ``firmware-bridge``) share: checked number
arguments, parsing that returns instead of exiting, the one-line error policy, and SIGTERM as a
clean stop (``rtalloc`` only: the bridge daemon has its own handlers, which secure the vehicle).

``argparse`` turns an :class:`argparse.ArgumentTypeError` raised here into its usual one-line
``error: argument --x: ...`` and exit status 2, so NaN, infinities and out-of-range values never
reach the code behind an option.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from types import FrameType
from typing import Any, NamedTuple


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
    # The range, for the help and for the tests that fuzz every option against it.
    parse.range = NumberRange(lo, hi, lo_open, integer)  # type: ignore[attr-defined]
    return parse


class NumberRange(NamedTuple):
    """What :func:`number` accepts: ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``; None: no
    limit on that side), integers only with ``integer``."""

    lo: float | None
    hi: float | None
    lo_open: bool
    integer: bool

    def __contains__(self, value: object) -> bool:
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if self.integer and not isinstance(value, int):
            return False
        lo, hi = self.lo, self.hi
        if lo is not None and (value < lo or (self.lo_open and value == lo)):
            return False
        return hi is None or value <= hi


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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises :class:`KeyboardInterrupt` (see
    :func:`sigterm_as_interrupt`): every clean stop written for Ctrl-C (the real-time loop
    writing its outputs, a campaign keeping its finished flights) serves a service manager's
    stop as well."""


class TermSignal:
    """What :func:`sigterm_as_interrupt` yields: ``arrived`` once a SIGTERM came (raised as
    :class:`Terminated` until ``done``, only recorded after), ``installed`` when the handler
    was installed."""

    def __init__(self) -> None:
        self.arrived = False
        self.installed = False
        self.done = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.arrived = True
        if not self.done:
            raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[TermSignal]:
    """Within, SIGTERM raises :class:`Terminated` (a :class:`KeyboardInterrupt`).

    Only where SIGTERM has its default disposition (it would kill the process without its
    outputs) and in the main thread (the only one Python delivers signals to); a SIGTERM the
    parent ignores stays ignored, and another handler is left alone. The previous disposition
    is restored on the way out."""
    term = TermSignal()
    if threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, term)
            term.installed = True
    try:
        yield term
    finally:
        term.done = True  # the command has returned: a SIGTERM now changes nothing
        if term.installed:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_command(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a subcommand: bad input and environment problems end in one line on stderr and exit
    status 2, Ctrl-C in 130 and :class:`Terminated` (SIGTERM) in 143; a traceback is left only
    for a bug."""
    try:
        return int(func(args))
    except Terminated:
        print("terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, RuntimeError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # a size no check foresaw: still one line
        print(f"error: out of memory ({exc or 'allocation failed'})", file=sys.stderr)
        return 2

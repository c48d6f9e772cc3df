"""The real-time flight in a native thread: ``csrc/rtalloc_rtloop.c``.

:class:`NativeThreadLoop` is :class:`~rtalloc.rt.realtime.FixedRateLoop` running the step of
``rtalloc.rt.realtime_sim.NativeRealTimeStep``, both in C, in a thread that never holds
the GIL: absolute deadlines (``clock_nanosleep`` with ``TIMER_ABSTIME``, then a spin), the
compiled closed loop (plant, controllers, allocation) inside the tick, the same overrun policy
(skip ahead; the skipped samples flown on the held reference) and the same statistics.

Python starts the thread and, every :data:`POLL` seconds while it flies, does what the Python
step did inside the tick: refill the reference rows ahead of the thread (the trajectory is a
Python object), drain the log rows it flew into chunks on disk, and read its statistics for the
live view. The thread never waits for Python: a sample whose reference is not there in time is
flown on the held reference and counted (``starved``), a log row not drained in time is
overwritten and counted (``overwritten``, the run's lost rows); both are flagged in the
statistics and neither happens unless this process is stalled for seconds (the buffers hold
:data:`BUFFER_SECONDS` of flight).

On a virtual clock (``costs``: tick n takes ``costs[n % len(costs)]`` seconds, waits end exactly
at their deadlines) the loop is deterministic, and it makes the same ticks as the Python loop on
:class:`VirtualClock` (``tests/test_native_thread.py``).
"""

from __future__ import annotations

import ctypes
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.native.engine import load_library
from rtalloc.rt.realtime import LoopStats, StepFunction, check_loop_arguments, lock_memory
from rtalloc.sim.chunks import ChunkedRows
from rtalloc.sim.native_loop import (
    _FALLBACK_CODES,
    _STATUS_VALUES,
    DONE,
    LOG_POINTERS,
    FlightLog,
    NativeFlight,
)
from rtalloc.sim.simulation import LogRecorder, SimulationLog

_d, _i, _ll = ctypes.c_double, ctypes.c_int, ctypes.c_longlong
_pd, _pi = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)

#: Seconds between the caller's drains and refills while the thread flies.
POLL = 0.02
#: Seconds of flight the shared reference and log buffers hold (the caller's slack).
BUFFER_SECONDS = 8.0


class LoopConfig(ctypes.Structure):
    """``rtalloc_rtloop_config``; the layout is checked against C by
    ``tests/test_native_build.py``."""

    _fields_ = [
        ("flight", ctypes.c_void_p),
        ("state", ctypes.c_void_p),
        ("log", ctypes.c_void_p),
        ("row_sample", _pi),
        ("period", _d),
        ("start_delay", _d),
        ("duration", _d),
        ("max_steps", _ll),
        ("budget", _d),
        ("floor", _d),
        ("spin", _d),
        ("samples", _i),
        ("lateness", _pd),
        ("compute", _pd),
        ("capacity", _ll),
        ("priority", _i),
        ("cpu", _i),
        ("costs", _pd),
        ("n_costs", _ll),
    ]


class ThreadStats(ctypes.Structure):
    """``rtalloc_rtloop_stats``: what the thread measured so far."""

    _fields_ = [
        *((n, _ll) for n in ("steps", "missed", "skipped", "held", "starved", "overwritten")),
        ("lateness_max", _d),
        ("compute_max", _d),
        ("wall_time", _d),
        *((n, _i) for n in ("k", "running", "end", "priority", "cpu")),
        ("priority_error", _i),
        ("cpu_error", _i),
    ]


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    lib.rtalloc_rtloop_new.restype = ctypes.c_void_p
    lib.rtalloc_rtloop_new.argtypes = [ctypes.c_void_p]
    for name, res in (("start", _i), ("join", _i), ("publish", None), ("stop", None),
                      ("read", None), ("drain", _i), ("free", None)):  # fmt: skip
        getattr(lib, f"rtalloc_rtloop_{name}").restype = res
    lib.rtalloc_rtloop_publish.argtypes = [ctypes.c_void_p, _i]
    for name in ("start", "join", "stop", "free"):
        getattr(lib, f"rtalloc_rtloop_{name}").argtypes = [ctypes.c_void_p]
    lib.rtalloc_rtloop_read.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.rtalloc_rtloop_drain.argtypes = [ctypes.c_void_p, ctypes.c_void_p, _pi, _i]
    return lib


class VirtualClock:
    """The test clock of the Python loop that matches the native thread's virtual clock: time
    stands still except in ``sleep`` and in each tick, which takes ``costs[n % len(costs)]``
    (:meth:`step` wraps a step to add it). Starts at 1000 s, as the C clock does, so that the
    sums of a short flight's times are exact."""

    def __init__(self, costs: Sequence[float]) -> None:
        self.t = 1000.0
        self.costs = [float(c) for c in costs]
        self.n = 0

    def clock(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t = self.t + seconds

    def step(self, inner: StepFunction) -> StepFunction:
        def timed(k: int, deadline: float) -> bool | None:
            result = inner(k, deadline)
            self.t += self.costs[self.n % len(self.costs)]
            self.n += 1
            return result

        return timed


class NativeThreadLoop:
    """Fly ``flight`` at ``rate`` ticks per second in a native thread.

    Parameters
    ----------
    flight : NativeFlight
        Started, with its reference rows filled from sample 0 (rolling buffers when it has a
        ring; see ``rtalloc.rt.realtime_sim.native_thread_loop``).
    reference : callable
        ``reference(k)``: sample k's reference row (9 values), for the refills.
    rate : float
        Ticks per second [Hz] (wall time).
    samples : int
        The flight's control samples.
    allocation_fraction : float
        The allocation's deadline, as a share of the period after the tick's deadline; at least
        ``rtalloc.rt.realtime_sim.MIN_BUDGET_FRACTION`` of the period from its call.
    chunks : ChunkedRows, optional
        Where the drained rows go (every ``rows_per_chunk`` rows, a chunk written whole); with
        no writer every row is kept in memory.
    spin_threshold, capacity, start_delay, realtime_priority, cpu, memory_lock, on_tick
        As :class:`~rtalloc.rt.realtime.FixedRateLoop`'s; priority and CPU are the thread's.
    costs : sequence of float, optional
        A virtual clock (tests).
    min_budget_fraction : float
        The allocation's least budget from its call, as a share of the period.
    """

    def __init__(
        self,
        flight: NativeFlight,
        reference: Callable[[int], Sequence[float]],
        rate: float,
        samples: int,
        allocation_fraction: float = 0.5,
        chunks: ChunkedRows | None = None,
        spin_threshold: float = 200e-6,
        capacity: int = 1_000_000,
        start_delay: float | None = None,
        realtime_priority: int | None = None,
        cpu: int | None = None,
        memory_lock: bool = False,
        on_tick: Callable[[LoopStats], None] | None = None,
        costs: Sequence[float] | None = None,
        min_budget_fraction: float = 0.05,
    ) -> None:
        check_loop_arguments(rate, spin_threshold, capacity)
        if not 0 <= samples <= flight.flight.n:
            raise ValueError(f"samples must be in [0, {flight.flight.n}], got {samples!r}")
        if costs is not None and (len(costs) == 0 or not all(c >= 0 for c in costs)):
            raise ValueError("costs must be a non-empty sequence of times >= 0")
        self.lib = _bind(load_library())
        self.flight = flight
        self.reference = reference
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.samples = int(samples)
        self.budget = allocation_fraction * self.period
        self.floor = min_budget_fraction * self.period
        self.chunks = chunks or ChunkedRows(None, 1)
        self.spin_threshold = float(spin_threshold)
        self.capacity = int(capacity)
        self.start_delay = self.period if start_delay is None else float(start_delay)
        self.realtime_priority, self.cpu, self.memory_lock = realtime_priority, cpu, memory_lock
        self.on_tick = on_tick
        self.costs = None if costs is None else np.array(costs, dtype=np.float64)
        self.rows = flight.ring or len(flight.ref)
        self.row_sample = np.full(self.rows, -1, dtype=np.intc)
        # Drained rows wait here for their chunk (all of them without a writer).
        self.pending = LogRecorder(self.samples if self.chunks.writer is None else 2 * self.rows)
        self.pending_codes = np.zeros(self.pending.capacity, dtype=np.intc)
        self.pending_samples = np.zeros(self.pending.capacity, dtype=np.intc)
        self.filled = len(flight.ref) if flight.ring else self.samples
        self.logged = 0
        self.crash: str | None = None
        self.final: ThreadStats | None = None

    # -- the caller's work while the thread flies ---------------------------------------------
    def _refill(self, k: int) -> None:
        """Reference rows for the samples up to one ring ahead of sample ``k``, then publish."""
        if not self.flight.ring:
            return
        ref, ring, end = self.flight.ref, self.flight.ring, min(k + self.flight.ring, self.samples)
        j = self.filled
        while j < end:
            ref[j % ring] = self.reference(j)
            j += 1
        if j != self.filled:
            self.filled = j
            self.lib.rtalloc_rtloop_publish(self.handle, j)

    def _drain(self) -> None:
        """The rows flown since the last drain, into :attr:`pending`, then to a chunk when
        there are enough."""
        p, n = self.pending, self.pending.n
        room = p.capacity - n
        if room <= 0:
            self._chunk()
            p, n, room = self.pending, self.pending.n, self.pending.capacity - self.pending.n
        dst = FlightLog(
            *(p.arrays[name][n:].ctypes.data_as(_pd) for name in LOG_POINTERS),
            self.pending_codes[n:].ctypes.data_as(_pi),
        )
        m = self.lib.rtalloc_rtloop_drain(
            self.handle, ctypes.byref(dst), self.pending_samples[n:].ctypes.data_as(_pi), room
        )
        codes = self.pending_codes[n : n + m]
        p.arrays["status"][n : n + m] = _STATUS_VALUES[codes]
        p.arrays["fallback"][n : n + m] = _FALLBACK_CODES[codes]
        p.n += m
        self.logged += m
        if self.chunks.writer is not None and p.n >= self.chunks.rows_per_chunk:
            self._chunk()

    def _chunk(self) -> None:
        """The pending rows written as one chunk (kept in memory without a writer)."""
        writer, p = self.chunks.writer, self.pending
        if writer is None or p.n == 0:
            return
        writer.write({name: a[: p.n].copy() for name, a in p.arrays.items()})
        p.n = 0

    def _read(self) -> ThreadStats:
        s = ThreadStats()
        self.lib.rtalloc_rtloop_read(self.handle, ctypes.byref(s))
        return s

    def _live(self, s: ThreadStats, lateness: NDArray, compute: NDArray) -> None:
        if self.on_tick is None or s.steps == 0:
            return
        stats = LoopStats(rate=self.rate, steps=s.steps, missed=s.missed, skipped=s.skipped)
        stats.lateness_max, stats.compute_max = s.lateness_max, s.compute_max
        i = (s.steps - 1) % len(lateness)
        lo = max(0, i + 1 - int(self.rate))
        stats.lateness, stats.compute = lateness[lo : i + 1], compute[lo : i + 1]
        self.on_tick(stats)

    # -- the run ------------------------------------------------------------------------------
    def _config(
        self, duration: float | None, max_steps: int | None
    ) -> tuple[LoopConfig, NDArray, NDArray]:
        """The thread's configuration and its lateness and compute buffers (written now)."""
        f = self.flight
        n_cap = self.capacity
        if max_steps is not None:
            n_cap = min(n_cap, max(int(max_steps), 1))
        elif duration is not None:
            n_cap = min(n_cap, max(int(duration * self.rate) + 2, 1))
        lateness, compute = np.full(n_cap, 0.0), np.full(n_cap, 0.0)
        c = LoopConfig()
        c.flight = ctypes.addressof(f.flight)
        c.state = ctypes.addressof(f.state)
        f.attach(self._ring_log())
        c.log = ctypes.addressof(f._log)
        c.row_sample = self.row_sample.ctypes.data_as(_pi)
        c.period, c.start_delay = self.period, self.start_delay
        c.duration = math.inf if duration is None else float(duration)
        c.max_steps = 0 if max_steps is None else max(int(max_steps), 1)
        c.budget, c.floor, c.spin = self.budget, self.floor, self.spin_threshold
        c.samples = self.samples
        c.lateness, c.compute = lateness.ctypes.data_as(_pd), compute.ctypes.data_as(_pd)
        c.capacity = n_cap
        c.priority = 0 if self.realtime_priority is None else int(self.realtime_priority)
        c.cpu = -1 if self.cpu is None else int(self.cpu)
        if self.costs is not None:
            c.costs, c.n_costs = self.costs.ctypes.data_as(_pd), len(self.costs)
        return c, lateness, compute

    def _ring_log(self) -> dict[str, NDArray]:
        """The thread's log rows (the flight's ring rows; the statuses are filled on drain)."""
        self.ring_log = LogRecorder(self.rows)
        return self.ring_log.arrays

    def run(self, duration: float | None = None, max_steps: int | None = None) -> LoopStats:
        """Fly until ``duration`` seconds of wall time passed, ``max_steps`` ticks ran, the
        flight's samples are flown, it crashed, or KeyboardInterrupt (which stops the thread
        after its tick, flagged in the statistics)."""
        if duration is not None and not duration > 0.0:
            raise ValueError(f"duration must be > 0, got {duration!r}")
        stats = LoopStats(rate=self.rate)
        stats.realtime = {"scheduler": "default", "affinity": None, "memory_locked": False,
                          "loop": "native-thread"}  # fmt: skip
        if self.memory_lock:
            stats.realtime["memory_locked"] = lock_memory()
        config, lateness, compute = self._config(duration, max_steps)
        self.handle = self.lib.rtalloc_rtloop_new(ctypes.byref(config))  # copied; the arrays
        if not self.handle:  # stay alive here for the run
            raise ValueError("the native loop refused this configuration")
        try:
            self.lib.rtalloc_rtloop_publish(self.handle, self.filled)
            err = self.lib.rtalloc_rtloop_start(self.handle)
            if err:
                raise OSError(err, f"the loop's thread did not start: {os.strerror(err)}")
            self._fly(stats, lateness, compute)
        finally:
            self.lib.rtalloc_rtloop_stop(self.handle)
            self.lib.rtalloc_rtloop_join(self.handle)
            self.final = s = self._read()
            self._drain()
            self.lib.rtalloc_rtloop_free(self.handle)
            self.handle = None
        self._granted(stats, s)
        self._fill(stats, s, lateness, compute)
        if s.end != DONE:
            self.crash = f"the flight ended at sample {s.k} (code {s.end})"
        return stats

    def _fly(self, stats: LoopStats, lateness: NDArray, compute: NDArray) -> None:
        last_tick = time.perf_counter()
        try:
            while True:
                s = self._read()
                self._refill(s.k)
                self._drain()
                if not s.running:
                    break
                now = time.perf_counter()
                if now - last_tick >= 1.0:
                    last_tick = now
                    self._live(s, lateness, compute)
                time.sleep(POLL)
        except KeyboardInterrupt:
            stats.interrupted = True

    def _granted(self, stats: LoopStats, s: ThreadStats) -> None:
        if s.priority:
            stats.realtime["scheduler"] = f"SCHED_FIFO:{s.priority}"
        elif self.realtime_priority is not None:
            warnings.warn(f"real-time scheduling refused ({os.strerror(s.priority_error)}); "
                          "the loop ran at normal priority", RuntimeWarning, 3)  # fmt: skip
        if s.cpu >= 0:
            stats.realtime["affinity"] = s.cpu
        elif self.cpu is not None:
            warnings.warn(f"CPU affinity {self.cpu} refused ({os.strerror(s.cpu_error)}); "
                          "the loop ran unpinned", RuntimeWarning, 3)  # fmt: skip

    def _fill(self, stats: LoopStats, s: ThreadStats, lateness: NDArray, compute: NDArray) -> None:
        kept = min(s.steps, len(lateness))
        stats.steps, stats.missed, stats.skipped = s.steps, s.missed, s.skipped
        stats.lateness, stats.compute = lateness[:kept].copy(), compute[:kept].copy()
        stats.lateness_max, stats.compute_max = s.lateness_max, s.compute_max
        stats.wall_time = s.wall_time
        stats.held, stats.starved = s.held, s.starved

    @property
    def lost_rows(self) -> int:
        """Log rows lost: overwritten in the thread's buffer before they were drained."""
        if self.final is None:
            return 0
        return max(0, self.final.k - self.final.held - self.logged)

    def log(self, method: str) -> SimulationLog:
        """Every sample flown and drained (joined from the chunks), in order."""
        p = self.pending
        tail = {name: a[: p.n].copy() for name, a in p.arrays.items()}
        rows = self.chunks.whole(tail)
        return SimulationLog(rows, method, loop="native-thread", crash=self.crash)

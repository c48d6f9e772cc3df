"""A fixed-rate loop against the wall clock, for running the allocator in a hard loop.

:class:`FixedRateLoop` calls a step function at ``t0 + k T`` (absolute deadlines, so timing
errors do not accumulate as drift). Waiting is hybrid: ``sleep`` until ``spin_threshold`` before
the deadline (the OS wakes a sleeping thread late by tens of microseconds), then a busy spin on
the clock for the rest.

Overrun policy: a step that ends after the next deadline has missed it. The miss is counted, and
the schedule skips ahead to the first deadline still in the future (the skipped ticks are
counted too) instead of running late steps back to back to catch up: a control loop wants the
newest state, not a burst of stale steps.

Garbage collection: by default the heap that exists before the loop is frozen (``gc.freeze``)
and automatic collection is disabled while the loop runs, so no collection can start inside a
step; the young generation is collected in slack time (when at least half a period remains
before the next deadline, at most once per ``gc_interval`` seconds), and everything is restored
afterwards.

Real-time scheduling (``SCHED_FIFO``) and CPU affinity are optional requests; where the system
refuses (no privileges, another OS) the loop carries on with a warning.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtalloc.core.stats import percentile_summary

log = logging.getLogger(__name__)

#: A step returns ``False`` to stop the loop; anything else (``None``) continues.
StepFunction = Callable[[int, float], bool | None]


@dataclass
class LoopStats:
    """What a :class:`FixedRateLoop` run measured.

    Attributes
    ----------
    rate : float
        Requested rate [Hz].
    steps : int
        Steps run.
    missed : int
        Steps that ended after the next step's deadline.
    skipped : int
        Deadlines passed over by the overrun policy (no step ran for them).
    lateness, compute : ndarray
        Per step (the last ``capacity`` steps if more ran): wake-up lateness (start of the step
        minus its deadline) and compute time (end minus start of the step) [s].
    lateness_max, compute_max : float
        Exact maxima over every step, also beyond ``capacity``.
    gc_collections : int
        Young-generation collections run in slack time.
    wall_time : float
        Wall time of the run [s].
    realtime : dict
        What was requested and granted: ``{"scheduler": ..., "affinity": ...}``.
    interrupted : bool
        True when the loop ended on KeyboardInterrupt.
    missed_waiting : int or None
        Missed steps that the loop thread's own wait for a CPU explains (``measure_waits``):
        the time it was runnable but not running, from the deadline to the step's end, was at
        least the step's overrun, so with the CPU when it was ready the step would have ended
        in time. A miss it does not explain is the step's own doing (too much work, a blocking
        call). None where not measured.
    prepare : ndarray
        Per step, the time the ``prepare`` call before its deadline took [s] (empty without
        one); ``prepare_max`` its exact maximum.
    held, starved : int
        The native thread's (:mod:`rtalloc.rt.native_thread`; 0 elsewhere): samples flown on
        the held reference (skipped deadlines and starved ticks), and ticks whose reference
        row its caller had not refilled in time (a flagged fallback).
    """

    rate: float
    steps: int = 0
    missed: int = 0
    skipped: int = 0
    lateness: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    compute: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    lateness_max: float = 0.0
    compute_max: float = 0.0
    gc_collections: int = 0
    wall_time: float = 0.0
    realtime: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False
    held: int = 0
    starved: int = 0
    missed_waiting: int | None = None
    prepare: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    prepare_max: float = 0.0

    @property
    def miss_rate(self) -> float:
        """Missed steps per step run."""
        return self.missed / self.steps if self.steps else 0.0

    def summary(self) -> dict[str, Any]:
        """JSON-ready numbers: percentiles in microseconds, counts and rates."""
        lat = percentile_summary(self.lateness)
        comp = percentile_summary(self.compute)
        lat["max"] = self.lateness_max
        comp["max"] = self.compute_max
        return {
            "rate_hz": self.rate,
            "steps": self.steps,
            "missed": self.missed,
            "skipped": self.skipped,
            "miss_rate": self.miss_rate,
            "lateness_us": {k: v * 1e6 for k, v in lat.items()},
            "compute_us": {k: v * 1e6 for k, v in comp.items()},
            "gc_collections": self.gc_collections,
            "wall_time_s": self.wall_time,
            "realtime": self.realtime,
            "interrupted": self.interrupted,
            "held": self.held,
            "starved": self.starved,
            "missed_waiting": self.missed_waiting,
            "prepare_us": self._prepare_summary(),
        }

    def _prepare_summary(self) -> dict[str, float] | None:
        if not self.prepare.size:
            return None
        prep = percentile_summary(self.prepare)
        prep["max"] = self.prepare_max
        return {k: v * 1e6 for k, v in prep.items()}


#: mlockall(2) flags: the pages mapped now and those mapped later.
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def lock_memory() -> bool:
    """Lock the process's memory (``mlockall``) so a page fault never stalls the loop; warn
    and carry on where refused (RLIMIT_MEMLOCK, no CAP_IPC_LOCK, not Linux)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            return True
        reason = os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        reason = str(exc)
    warnings.warn(f"memory locking refused ({reason}); pages may fault", RuntimeWarning, 2)
    return False


def request_realtime(
    priority: int | None, cpu: int | None, memory_lock: bool = False
) -> dict[str, Any]:
    """Ask for ``SCHED_FIFO`` at ``priority``, pinning to ``cpu`` and locked memory; warn and
    carry on where the system refuses. Returns what was granted."""
    granted: dict[str, Any] = {"scheduler": "default", "affinity": None, "memory_locked": False}
    if memory_lock:
        granted["memory_locked"] = lock_memory()
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            granted["scheduler"] = f"SCHED_FIFO:{int(priority)}"
        except (AttributeError, OSError, ValueError) as exc:
            warnings.warn(
                f"real-time scheduling refused ({exc}); running at normal priority",
                RuntimeWarning,
                stacklevel=2,
            )
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
            granted["affinity"] = int(cpu)
        except (AttributeError, OSError, ValueError) as exc:
            warnings.warn(
                f"CPU affinity {cpu} refused ({exc}); running unpinned",
                RuntimeWarning,
                stacklevel=2,
            )
    return granted


class RunQueueWait:
    """The calling thread's time runnable but waiting for a CPU so far [s]: the second field of
    ``/proc/thread-self/schedstat`` (Linux, schedstats on), read with one ``pread`` (about 3 us).
    Opened in the thread it measures; :attr:`available` False where the file is not there."""

    def __init__(self) -> None:
        self._fd: int | None = None
        try:
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self.read()
        except (OSError, ValueError, IndexError):
            self.close()

    @property
    def available(self) -> bool:
        return self._fd is not None

    def read(self) -> float:
        assert self._fd is not None
        return int(os.pread(self._fd, 64, 0).split()[1]) * 1e-9

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
        self._fd = None


def check_loop_arguments(rate: float, spin_threshold: float, capacity: int) -> None:
    """ValueError for a loop's rate, spin threshold or statistics capacity out of range."""
    if not (math.isfinite(rate) and rate > 0.0):
        raise ValueError(f"rate must be finite and > 0, got {rate!r}")
    if not (spin_threshold >= 0.0 and math.isfinite(spin_threshold)):
        raise ValueError(f"spin_threshold must be finite and >= 0, got {spin_threshold!r}")
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity!r}")


class FixedRateLoop:
    """Run ``step(k, deadline)`` at a fixed rate with absolute deadlines.

    Parameters
    ----------
    rate : float
        Steps per second [Hz], > 0.
    step : callable
        ``step(k, deadline) -> bool | None``: ``k`` is the tick index (skipped ticks included)
        and ``deadline`` the absolute clock time by which the step should end (the next tick).
        Returning ``False`` stops the loop.
    clock, sleep : callable
        Time source [s] and sleep function; injectable for deterministic tests.
    spin_threshold : float
        Sleep until this long before a deadline, then spin [s]. 0 disables spinning.
    capacity : int
        Per-step samples kept for the percentiles (a ring buffer; maxima and counts are exact
        beyond it).
    gc_mode : {"freeze", "off"}
        ``"freeze"`` (default): no automatic collection during the loop, young generation
        collected in slack time. ``"off"``: leave the garbage collector alone.
    gc_interval : float
        Minimum time between slack-time collections [s].
    realtime_priority, cpu : int, optional
        Request ``SCHED_FIFO`` at this priority and pinning to this CPU (see
        :func:`~rtalloc.rt.realtime.request_realtime`).
    memory_lock : bool
        Lock the process's memory (:func:`~rtalloc.rt.realtime.lock_memory`).
    on_tick : callable, optional
        Called as ``on_tick(stats)`` about once per second, in slack time (live statistics).
    start_delay : float, optional
        Time from :meth:`run` to the first tick [s]; default one period (time to settle). A
        loop that takes over a stream already running (the bridge's idle setpoints) starts at
        once (0), so the stream has no gap.
    prepare : callable, optional
        Called as ``prepare()`` ``prepare_lead`` seconds before each step's start, its time
        measured apart (:attr:`LoopStats.prepare`): work that has to be done before the step
        but not at its deadline (the bridge drains its receive queue there, so that the step
        finds the state digested and its caches warm).
    prepare_lead : float
        See ``prepare`` [s], 0 <= lead < one period.
    idle : callable, optional
        Called as ``idle(timeout)`` in place of the sleep from ``prepare`` to the step, with
        ``timeout`` [s] up to the spin before the deadline; it may return early (the loop
        sleeps what is left), and whatever it runs past ``timeout`` makes the step late. The
        bridge waits on its links there and digests each arrival as it comes, so that the
        step's own receive finds only what came in the spin. Needs ``prepare``.
    measure_waits : bool or callable
        Read the loop thread's run-queue wait (:class:`~rtalloc.rt.realtime.RunQueueWait`)
        at each wake-up and step end, and count the misses it explains
        (:attr:`~rtalloc.rt.realtime.LoopStats.missed_waiting`); two reads of about 3 us per
        step. Off by default, and off where the kernel does not say. A callable is read
        instead (seconds waited so far: a virtual clock's, in tests).
    """

    def __init__(
        self,
        rate: float,
        step: StepFunction,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        spin_threshold: float = 200e-6,
        capacity: int = 1_000_000,
        gc_mode: str = "freeze",
        gc_interval: float = 1.0,
        realtime_priority: int | None = None,
        cpu: int | None = None,
        on_tick: Callable[[LoopStats], None] | None = None,
        start_delay: float | None = None,
        memory_lock: bool = False,
        measure_waits: bool | Callable[[], float] = False,
        prepare: Callable[[], None] | None = None,
        prepare_lead: float = 0.0,
        idle: Callable[[float], None] | None = None,
    ) -> None:
        check_loop_arguments(rate, spin_threshold, capacity)
        if not (math.isfinite(prepare_lead) and 0.0 <= prepare_lead < 1.0 / rate):
            raise ValueError(f"prepare_lead must be in [0, one period), got {prepare_lead!r}")
        if idle is not None and prepare is None:
            raise ValueError("idle waits between prepare and the step: it needs a prepare")
        if gc_mode not in ("freeze", "off"):
            raise ValueError(f"gc_mode must be 'freeze' or 'off', got {gc_mode!r}")
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.step = step
        self.clock = clock
        self.sleep = sleep
        self.spin_threshold = float(spin_threshold)
        self.capacity = int(capacity)
        self.gc_mode = gc_mode
        self.gc_interval = float(gc_interval)
        self.realtime_priority = realtime_priority
        self.cpu = cpu
        self.memory_lock = memory_lock
        self.measure_waits = measure_waits
        self.prepare = prepare
        self.prepare_lead = float(prepare_lead)
        self.idle = idle
        self.on_tick = on_tick
        if start_delay is not None and not (math.isfinite(start_delay) and start_delay >= 0.0):
            raise ValueError(f"start_delay must be finite and >= 0, got {start_delay!r}")
        self.start_delay = self.period if start_delay is None else float(start_delay)

    def _wait_until(self, target: float, idle: Callable[[float], None] | None = None) -> float:
        clock = self.clock
        now = clock()
        remaining = target - now
        if idle is not None and remaining > self.spin_threshold:
            idle(remaining - self.spin_threshold)
            now = clock()
            remaining = target - now
        if remaining > self.spin_threshold:
            self.sleep(remaining - self.spin_threshold)
            now = clock()
        while now < target:
            now = clock()
        return now

    def run(self, duration: float | None = None, max_steps: int | None = None) -> LoopStats:
        """Run until ``duration`` seconds have passed, ``max_steps`` steps ran, the step
        returned ``False`` or KeyboardInterrupt (which ends the loop cleanly, flagged in the
        statistics). At least one bound or a step that stops is expected."""
        stats = LoopStats(rate=self.rate)
        stats.realtime = request_realtime(self.realtime_priority, self.cpu, self.memory_lock)
        n_cap = self.capacity
        if max_steps is not None:
            n_cap = min(n_cap, max(int(max_steps), 1))
        elif duration is not None:
            n_cap = min(n_cap, max(int(duration * self.rate) + 2, 1))
        # Written now, not lazily: np.zeros maps pages on first touch, and RSS would then grow
        # through the run as the buffers fill (measured: +9.6 MB over 10 min at 1 kHz).
        lateness = np.full(n_cap, 0.0)
        compute = np.full(n_cap, 0.0)
        prepare, lead = self.prepare, self.prepare_lead
        prepared = np.full(n_cap if prepare is not None else 0, 0.0)
        prep_max = 0.0
        gc_was_enabled = gc.isenabled()
        if self.gc_mode == "freeze":
            gc.collect()
            gc.freeze()
            gc.disable()
        clock, period, step = self.clock, self.period, self.step
        t_start = clock()
        t0 = t_start + self.start_delay
        end = math.inf if duration is None else t0 + float(duration)
        limit = math.inf if max_steps is None else int(max_steps)
        k = 0
        n = 0
        last_gc = last_tick = t_start
        lat_max = comp_max = 0.0
        waits, own = self._wait_reader()
        if waits is not None:
            stats.missed_waiting = 0
            w_done = waits()
        try:
            while n < limit:
                target = t0 + k * period
                if target >= end:
                    break
                if prepare is not None:
                    p0 = self._wait_until(target - lead)
                    prepare()
                    p = clock() - p0
                    prepared[n % n_cap] = p
                    if p > prep_max:
                        prep_max = p
                wake = self._wait_until(target, self.idle)
                if waits is not None:
                    w_wake = waits()
                next_deadline = target + period
                result = step(k, next_deadline)
                done = clock()
                if waits is not None:
                    # Waited from the deadline on: at most the lateness of the wake-up's wait,
                    # and all of the step's.
                    w_prev, w_done = w_done, waits()
                    waited = min(wake - target, w_wake - w_prev) + (w_done - w_wake)
                late = wake - target
                used = done - wake
                i = n % n_cap
                lateness[i] = late
                compute[i] = used
                if late > lat_max:
                    lat_max = late
                if used > comp_max:
                    comp_max = used
                n += 1
                if result is False:
                    break
                if done > next_deadline:
                    stats.missed += 1
                    if waits is not None and waited >= done - next_deadline:
                        stats.missed_waiting += 1  # type: ignore[operator]
                    # Skip ahead to the first deadline still in the future; never burst.
                    k_next = math.ceil((done - t0) / period)
                    stats.skipped += k_next - (k + 1)
                    k = k_next
                else:
                    k += 1
                    slack = next_deadline - done
                    if self.gc_mode == "freeze" and slack > 0.5 * period:
                        if done - last_gc >= self.gc_interval:
                            gc.collect(0)
                            stats.gc_collections += 1
                            last_gc = clock()
                    if self.on_tick is not None and done - last_tick >= 1.0:
                        # Live view: counts, maxima and the newest samples (views, no copy).
                        last_tick = done
                        lo = max(0, i + 1 - int(self.rate))
                        stats.steps, stats.lateness_max, stats.compute_max = n, lat_max, comp_max
                        stats.lateness, stats.compute = lateness[lo : i + 1], compute[lo : i + 1]
                        self.on_tick(stats)
        except KeyboardInterrupt:
            stats.interrupted = True
        finally:
            if own is not None:
                own.close()
            if self.gc_mode == "freeze":
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
        stats.wall_time = clock() - t_start
        self._fill(stats, lateness, compute, n, n_cap, lat_max, comp_max)
        if prepare is not None:
            stats.prepare, stats.prepare_max = prepared[: min(n, n_cap)].copy(), prep_max
        return stats

    def _wait_reader(self) -> tuple[Callable[[], float] | None, RunQueueWait | None]:
        """The run-queue wait reader of ``measure_waits`` (None: off or unavailable), and the
        file to close after the run (None: nothing opened)."""
        if callable(self.measure_waits):
            return self.measure_waits, None
        if not self.measure_waits:
            return None, None
        own = RunQueueWait()
        return (own.read, own) if own.available else (None, None)

    @staticmethod
    def _fill(
        stats: LoopStats,
        lateness: NDArray[np.float64],
        compute: NDArray[np.float64],
        n: int,
        n_cap: int,
        lat_max: float,
        comp_max: float,
    ) -> None:
        kept = min(n, n_cap)
        stats.steps = n
        stats.lateness = lateness[:kept].copy()
        stats.compute = compute[:kept].copy()
        stats.lateness_max = lat_max
        stats.compute_max = comp_max

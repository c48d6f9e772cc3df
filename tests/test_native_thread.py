"""The real-time loop in a native thread (rtalloc.rt.native_thread, csrc/rtalloc_rtloop.c) held
to the Python loops, tick for tick.

On one virtual clock (each tick takes a scripted time, with overruns; the waits end at their
deadlines) three loops fly the same flight: the native thread, the Python FixedRateLoop calling
the compiled step (NativeRealTimeStep), and the Python FixedRateLoop with the Python step
(RealTimeStep, ClosedLoop). Each test names the loops it compares. Then the native thread's own
paths: its caller starved of time (reference rows not refilled, log rows not drained), a flight
that is lost, refused scheduling requests, Ctrl-C, and real-clock flights with rolling buffers
and chunks on disk.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams
from rtalloc.rt import native_thread
from rtalloc.rt.native_thread import NativeThreadLoop, VirtualClock
from rtalloc.rt.realtime import FixedRateLoop
from rtalloc.rt.realtime_sim import (
    LoopChoiceError,
    NativeRealTimeStep,
    RealTimeStep,
    _native_flight,
    loop_config,
    loop_kind,
    run_realtime,
)
from rtalloc.sim.chunks import ChunkedRows, ChunkWriter
from rtalloc.sim.methods import SQPOptions
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.simulation import ClosedLoop, LogRecorder
from rtalloc.sim.trajectory import WaypointTrajectory

P = QuadParams()
RATE = 250.0
CONFIG = loop_config(RATE)
PERIOD = CONFIG.control_period
BOUNDS = AllocationBounds.paper().rescaled(PERIOD)
PATH = WaypointTrajectory([0.0, 1.0, 2.0, 3.0], [[0, 0, 0], [0, 0, 1], [1, 1, 1], [1, 1, 1]])
#: Tick costs [s], cycled: mostly 0.3 periods, one of 2.6 (two deadlines skipped) and one of
#: 1.2 (one skipped) per 50 ticks.
COSTS = [0.3 * PERIOD] * 50
COSTS[17], COSTS[41] = 2.6 * PERIOD, 1.2 * PERIOD
#: The allocation's budget in periods: 4 s of wall time, so that no wall-clock deadline enters.
BUDGET = 1000.0
FIELDS = ("t", "position", "velocity", "attitude", "body_rates", "zeta", "tau", "controls",
          "rotor_speeds", "residual", "iterations", "status", "fallback")  # fmt: skip


def _allocator(method: str):
    return make_allocator(method, P, BOUNDS, options=SQPOptions(engine="native"))


def _flight(method: str, samples: int, rows: int | None = None):
    return _native_flight(_allocator(method), PATH, P, CONFIG, samples, rows or samples)


def _fly_thread(method: str, duration: float, samples: int):
    flight, reference = _flight(method, samples)
    loop = NativeThreadLoop(flight, reference, RATE, samples, allocation_fraction=BUDGET,
                            spin_threshold=0.0, costs=COSTS)  # fmt: skip
    return loop.run(duration=duration), loop.log("x")


class _NoWallDeadline:
    """The Python step without a deadline: its allocator takes an absolute time on the wall
    clock, which a virtual clock's is not (the thread's budget is 4 s: none either)."""

    def __init__(self, step: RealTimeStep) -> None:
        self.step = step

    def __call__(self, k: int, deadline: float) -> bool | None:
        return self.step(k, math.inf)

    def log(self, method: str):
        return self.step.log(method)


def _fly_python(step_kind: str, method: str, duration: float, samples: int):
    clock = VirtualClock(COSTS)
    step: RealTimeStep | NativeRealTimeStep
    if step_kind == "compiled step":
        flight, _ = _flight(method, samples)
        step = NativeRealTimeStep(flight, samples, PERIOD, BUDGET, clock=clock.clock)
    else:
        closed = ClosedLoop(_allocator(method), PATH, P, CONFIG)
        python = RealTimeStep(closed, LogRecorder(samples), BUDGET, clock=clock.clock,
                              samples=samples)  # fmt: skip
        step = _NoWallDeadline(python)  # type: ignore[assignment]
    loop = FixedRateLoop(RATE, clock.step(step), clock=clock.clock, sleep=clock.sleep,
                         spin_threshold=0.0)  # fmt: skip
    return loop.run(duration=duration), step.log("x")


@pytest.mark.parametrize("method", ["analytic-saturated", "sqp-bounded-yaw"])
@pytest.mark.parametrize("python", ["compiled step", "python step"])
def test_the_thread_ticks_as_the_python_loop_on_one_virtual_clock(method: str, python: str):
    """Native thread against the Python loop (with the compiled step, and with the Python
    step), 2.5 s of a 3 s path on the virtual clock: the same ticks run, missed and skipped,
    the same lateness and compute time for every tick, and the same log. Bit for bit where both
    run the same C code (the compiled step; the Python step with the closed form); to the
    compiled loop's tolerance for the SQP in Python's loop (tests/test_native_loop.py)."""
    samples = int(3.0 * RATE) + 2
    ts, tlog = _fly_thread(method, 2.5, samples)
    ps, plog = _fly_python(python, method, 2.5, samples)
    long, longer = (sum(1 for n in range(ts.steps) if n % 50 == i) for i in (41, 17))
    assert ts.steps == ps.steps > 500 and ts.missed == ps.missed == long + longer > 20
    assert ts.skipped == ps.skipped == long + 2 * longer and ts.held == ts.skipped
    assert ts.starved == 0 and not ts.interrupted
    np.testing.assert_array_equal(ts.lateness, ps.lateness)  # 0: the skips wake on time
    np.testing.assert_array_equal(ts.compute, ps.compute)
    assert ts.compute.max() == pytest.approx(2.6 * PERIOD, rel=1e-9)
    assert tlog.n == plog.n == ts.steps and tlog.loop == "native-thread"
    exact = python == "compiled step" or method == "analytic-saturated"
    for name in FIELDS:
        if exact or name in ("t", "status", "fallback", "iterations"):
            np.testing.assert_array_equal(tlog[name], plog[name], err_msg=name)
        else:
            np.testing.assert_allclose(tlog[name], plog[name], rtol=1e-6, atol=1e-6, err_msg=name)
    # The samples held through the skipped deadlines are not in the log: steps of 1, 2 or 3.
    steps = np.round(np.diff(tlog["t"]) / PERIOD).astype(int)
    assert set(steps) == {1, 2, 3}
    assert np.ptp(tlog["position"][:, 2]) > 0.5  # it flew the climb


def _thread_on_virtual_clock(rows: int, samples: int = 400) -> NativeThreadLoop:
    flight, reference = _flight("analytic-saturated", samples, rows)
    assert flight.ring == rows
    return NativeThreadLoop(flight, reference, RATE, samples, spin_threshold=0.0, costs=[0.0])


def test_a_caller_that_never_refills_starves_the_thread_onto_the_held_reference():
    """Native thread whose caller never refills the reference (a stalled process): it flies the
    40 samples whose rows it has, then every later sample on the held reference, counted as
    starved; it never waits, never reads a stale row, and its log holds the 40 samples."""
    loop = _thread_on_virtual_clock(rows=40)
    loop._refill = lambda k: None  # type: ignore[method-assign]
    stats = loop.run(max_steps=400)
    assert stats.starved == 360 and stats.held == 360 and stats.steps == 400
    log = loop.log("x")
    assert log.n == 40 and loop.lost_rows == 0
    np.testing.assert_array_equal(log["t"], np.arange(40) * PERIOD)


def test_log_rows_not_drained_in_time_are_overwritten_counted_and_left_out():
    """Native thread whose caller never drains while it flies (but the reference is all there):
    the 40-row log ring comes round 9 times; the rows overwritten are counted (the thread's
    ``overwritten`` and the run's lost rows), and the final drain returns only the last 40
    samples, whole and in order, none torn or repeated."""
    loop = _thread_on_virtual_clock(rows=40)
    loop.filled = 400  # published at the start (the reference rows wrap: stale, but there)
    loop._refill = lambda k: None  # type: ignore[method-assign]
    drain = loop._drain
    loop._drain = lambda: None if loop._read().running else drain()  # type: ignore
    loop.run(max_steps=400)
    assert loop.final is not None and loop.final.overwritten == 360
    log = loop.log("x")
    assert log.n == 40 and loop.lost_rows == 360
    np.testing.assert_array_equal(log["t"], np.arange(360, 400) * PERIOD)


def test_a_lost_flight_stops_the_thread_and_is_recorded():
    """Native thread: a reference the position loop cannot turn into a command (1e300 m at
    sample 120) ends the flight there (rtalloc_flight_run's CRASHED), the log ends before it
    and says why."""
    samples = 400
    flight, reference = _flight("analytic-saturated", samples)
    flight.ref[120:, 0] = 1e300
    loop = NativeThreadLoop(flight, reference, RATE, samples, spin_threshold=0.0, costs=[0.0])
    stats = loop.run(max_steps=samples)
    log = loop.log("x")
    assert log.n == 120 and stats.steps == 121
    assert log.crash is not None and "sample 120" in log.crash and "code 1" in log.crash


def test_refused_scheduling_requests_warn_and_the_loop_flies_on():
    """Native thread asked for an impossible priority and a CPU that does not exist: both
    refused by the system, warned about, reported as not granted, and the flight flies."""
    flight, reference = _flight("analytic-saturated", 100)
    loop = NativeThreadLoop(flight, reference, RATE, 100, spin_threshold=0.0, costs=[0.0],
                            realtime_priority=1000, cpu=4095)  # fmt: skip
    with pytest.warns(RuntimeWarning) as caught:
        stats = loop.run(max_steps=100)
    text = " ".join(str(w.message) for w in caught)
    assert "real-time scheduling refused" in text and "CPU affinity 4095 refused" in text
    assert stats.realtime["scheduler"] == "default" and stats.realtime["affinity"] is None
    assert stats.steps == 100 and loop.log("x").n == 100


def test_bad_configurations_are_refused_with_a_reason():
    flight, reference = _flight("analytic-saturated", 100)
    for kwargs, match in (
        ({"rate": math.inf}, "rate"),
        ({"rate": 0.0}, "rate"),
        ({"samples": 101}, "samples"),
        ({"costs": []}, "costs"),
        ({"costs": [-1.0]}, "costs"),
        ({"spin_threshold": -1.0}, "spin_threshold"),
        ({"capacity": 0}, "capacity"),
    ):
        args = {"rate": RATE, "samples": 100, **kwargs}
        with pytest.raises(ValueError, match=match):
            NativeThreadLoop(flight, reference, **args)
    loop = NativeThreadLoop(flight, reference, RATE, 100)
    with pytest.raises(ValueError, match="duration"):
        loop.run(duration=-1.0)
    with pytest.raises(LoopChoiceError, match="loop must be"):
        loop_kind("fast", "auto", _allocator("analytic-saturated"))
    python_sqp = make_allocator("sqp-bounded-yaw", P, BOUNDS, options=SQPOptions(engine="python"))
    with pytest.raises(LoopChoiceError, match="Python engine"):
        loop_kind("native-thread", "auto", python_sqp)
    assert loop_kind("auto", "auto", python_sqp) == "python"
    assert loop_kind("auto", "auto", _allocator("sqp-bounded-yaw")) == "native-thread"


@pytest.mark.e2e  # wall clock: 3 s at 500 Hz
def test_a_real_clock_flight_with_rolling_buffers_logs_every_sample_in_chunks(tmp_path: Path):
    """Native thread on the wall clock, 3 s at 500 Hz with buffers of 1 s and a chunk every
    0.2 s on disk: the caller kept up (no starved tick, no row lost), and the chunks joined
    hold every sample flown, in order; the samples missing are exactly those held."""
    samples = 3 * 500 + 2
    config = loop_config(500.0)
    alloc = make_allocator("sqp-bounded-yaw", P, AllocationBounds.paper().rescaled(0.002))
    flight, reference = _native_flight(alloc, PATH, P, config, samples, 500)
    assert flight.ring == 500
    chunks = ChunkedRows(ChunkWriter(tmp_path / "chunks"), 100)
    loop = NativeThreadLoop(flight, reference, 500.0, samples, chunks=chunks)
    stats = loop.run(duration=3.0)
    log = loop.log("x")
    assert stats.starved == 0 and loop.lost_rows == 0 and chunks.writer is not None
    assert chunks.writer.chunks >= 10 and chunks.writer.lost_rows == 0
    assert loop.final is not None and log.n + stats.held == loop.final.k
    assert stats.steps - log.n in (0, 1)  # 1: the last tick found the flight done
    gaps = np.round(np.diff(log["t"]) / 0.002).astype(int)
    assert gaps.min() >= 1 and gaps.sum() - len(gaps) <= stats.held
    assert stats.lateness.size == stats.steps and stats.compute.max() > 0.0
    assert np.all(np.abs(log["zeta"][:, :3]) <= AllocationBounds.paper().upper[:3] + 1e-12)


@pytest.mark.e2e  # wall clock: stopped after a fraction of a second
def test_ctrl_c_stops_the_thread_after_its_tick_and_keeps_what_it_flew(monkeypatch):
    """Native thread: KeyboardInterrupt in the caller's wait (Ctrl-C, or SIGTERM in ``rtalloc
    run``) stops the thread after the tick in progress; the run is flagged interrupted and its
    log holds what was flown."""
    polls = {"n": 0}
    real_sleep = native_thread.time.sleep

    def sleep(seconds: float) -> None:
        polls["n"] += 1
        if polls["n"] == 15:
            raise KeyboardInterrupt
        real_sleep(seconds)

    monkeypatch.setattr(native_thread.time, "sleep", sleep)
    run = run_realtime(rate=250.0, duration=60.0, figures=False)
    s = run.stats.summary()
    assert s["interrupted"] and 0 < s["steps"] < 250 * 5 and run.log.n > 0
    assert run.log.loop == "native-thread"

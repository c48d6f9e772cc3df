"""The fixed-rate loop (fake clock), the deadline-aware SQP in it, memory, and a real smoke run."""

from __future__ import annotations

import gc
import json
import math
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams, SQPAllocator, SQPSettings
from rtalloc.cli import main
from rtalloc.core.qp import OSQPBoxSolver
from rtalloc.rt.realtime import FixedRateLoop, RunQueueWait, request_realtime
from rtalloc.rt.realtime_sim import loop_config, run_realtime
from rtalloc.sim.methods import SQPOptions
from rtalloc.sim.scenarios import make_allocator
from rtalloc.sim.simulation import ClosedLoop, LogRecorder, SimulationLog
from rtalloc.sim.trajectory import WaypointTrajectory


class FakeClock:
    """A clock that moves only when slept on or when a step says it worked."""

    def __init__(self, oversleep: float = 0.0) -> None:
        self.now = 100.0
        self.oversleep = oversleep
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.now += dt + self.oversleep


def make_loop(clock: FakeClock, step, rate: float = 100.0, **kw) -> FixedRateLoop:
    return FixedRateLoop(rate, step, clock=clock, sleep=clock.sleep, spin_threshold=0.0, **kw)


def test_absolute_deadlines_do_not_drift() -> None:
    clock = FakeClock()
    starts, deadlines = [], []

    def step(k: int, deadline: float) -> None:
        starts.append(clock.now)
        deadlines.append(deadline)
        clock.now += 0.003  # 3 ms of work in a 10 ms period

    stats = make_loop(clock, step).run(max_steps=50)
    t0 = starts[0]
    np.testing.assert_allclose(np.diff(starts), 0.01, atol=1e-12)
    assert starts[-1] == pytest.approx(t0 + 49 * 0.01, abs=1e-9)  # no accumulated drift
    np.testing.assert_allclose(np.array(deadlines) - np.array(starts), 0.01, atol=1e-12)
    assert stats.steps == 50 and stats.missed == 0 and stats.skipped == 0
    np.testing.assert_allclose(stats.compute, 0.003, atol=1e-12)
    assert stats.lateness_max == pytest.approx(0.0, abs=1e-12)


def test_overrun_is_counted_and_skips_ahead_without_burst() -> None:
    clock = FakeClock()
    ticks, starts = [], []

    def step(k: int, deadline: float) -> None:
        ticks.append(k)
        starts.append(clock.now)
        clock.now += 0.025 if k == 3 else 0.001  # tick 3 overruns by 1.5 periods

    stats = make_loop(clock, step).run(max_steps=8)
    assert ticks == [0, 1, 2, 3, 6, 7, 8, 9]  # 4 and 5 skipped, 6 on its own deadline
    assert stats.missed == 1 and stats.skipped == 2
    assert starts[4] - starts[0] == pytest.approx(0.06, abs=1e-9)
    assert min(np.diff(starts)) > 0.009  # never two steps back to back


def test_misses_are_told_apart_by_the_run_queue_wait() -> None:
    """The Python loop, on a fake clock and a scripted run-queue wait: a step that overran
    because it waited for a CPU at least its overrun is counted in ``missed_waiting``; one that
    overran on its own work, or waited less than its overrun, is not."""
    clock = FakeClock()
    waited = [0.0]

    def step(k: int, deadline: float) -> None:
        work = {2: 0.015, 5: 0.015, 8: 0.015}.get(k, 0.001)  # 5 ms overruns
        queue = {2: 0.006, 5: 0.0, 8: 0.004}.get(k, 0.0)  # 2: explained; 5, 8: not
        clock.now += work
        waited[0] += queue

    stats = make_loop(clock, step, measure_waits=lambda: waited[0]).run(max_steps=10)
    assert stats.missed == 3 and stats.missed_waiting == 1
    assert stats.summary()["missed_waiting"] == 1
    # A wait before the deadline (the wake-up was on time: lateness 0) explains nothing.
    clock, waited[0] = FakeClock(oversleep=0.0), 0.0

    def early_wait(k: int, deadline: float) -> None:
        clock.now += 0.015 if k == 1 else 0.001

    def reader() -> float:
        waited[0] += 0.003  # 3 ms at every read, but the lateness is 0: none counts
        return waited[0]

    stats = make_loop(clock, early_wait, measure_waits=reader).run(max_steps=4)
    assert stats.missed == 1 and stats.missed_waiting == 0  # 3 ms in the step < 5 ms overrun
    stats_off = make_loop(FakeClock(), step).run(max_steps=3)
    assert stats_off.missed_waiting is None  # not measured


def test_prepare_runs_its_lead_before_each_deadline_and_is_measured_apart() -> None:
    """The Python loop on a fake clock: ``prepare`` at 2 ms before each tick, 1 ms of work,
    measured in ``prepare`` and not in the step's compute; the steps still start on their
    deadlines. A prepare that runs 1 ms past the deadline makes that step 1 ms late."""
    clock = FakeClock()
    calls: list[tuple[str, float]] = []

    def prepare() -> None:
        calls.append(("prepare", clock.now))
        clock.now += 0.003 if len(calls) == 9 else 0.001  # the fifth prepare overruns 1 ms

    def step(k: int, deadline: float) -> None:
        calls.append(("step", clock.now))
        clock.now += 0.002

    stats = make_loop(clock, step, prepare=prepare, prepare_lead=0.002).run(max_steps=6)
    steps = [t for what, t in calls if what == "step"]
    preps = [t for what, t in calls if what == "prepare"]
    assert [w for w, _ in calls] == ["prepare", "step"] * 6
    np.testing.assert_allclose(np.array(steps[:4]) - np.array(preps[:4]), 0.002, atol=1e-12)
    np.testing.assert_allclose(stats.compute, 0.002, atol=1e-12)  # the step's own work only
    np.testing.assert_allclose(stats.prepare, [0.001] * 4 + [0.003, 0.001], atol=1e-12)
    assert stats.prepare_max == pytest.approx(0.003)
    np.testing.assert_allclose(stats.lateness, [0, 0, 0, 0, 0.001, 0], atol=1e-12)
    assert stats.missed == 0 and stats.summary()["prepare_us"]["max"] == pytest.approx(3000)
    assert make_loop(FakeClock(), step).run(max_steps=2).summary()["prepare_us"] is None
    for lead in (-1e-3, 0.01, math.nan):
        with pytest.raises(ValueError, match="prepare_lead"):
            FixedRateLoop(100.0, step, prepare=prepare, prepare_lead=lead)


def test_idle_waits_from_prepare_to_the_step_and_the_loop_sleeps_what_it_leaves() -> None:
    """The Python loop on a fake clock (no spin: a fake clock never moves while spun on):
    ``idle`` is called after each prepare with the time up to the step (2 ms lead, 1 ms of
    prepare: 1 ms), in place of the sleep. An idle that returns early leaves the rest to the
    loop's sleep; one that runs past its timeout makes that step late, by as much; without a
    prepare, ``idle`` is refused."""
    clock = FakeClock()
    timeouts: list[float] = []
    calls: list[str] = []

    def prepare() -> None:
        calls.append("prepare")
        clock.now += 0.001

    def idle(timeout: float) -> None:
        calls.append("idle")
        timeouts.append(timeout)
        clock.now += {2: 0.0001, 3: timeout + 0.0007}.get(len(timeouts), timeout)

    def step(k: int, deadline: float) -> None:
        calls.append("step")
        clock.now += 0.002

    loop = make_loop(clock, step, prepare=prepare, prepare_lead=0.002, idle=idle)
    stats = loop.run(max_steps=4)
    assert calls == ["prepare", "idle", "step"] * 4
    np.testing.assert_allclose(timeouts, 0.001, atol=1e-12)
    np.testing.assert_allclose(stats.lateness, [0, 0, 0.0007, 0], atol=1e-12)
    np.testing.assert_allclose(stats.compute, 0.002, atol=1e-12)
    assert any(abs(d - 0.0009) < 1e-12 for d in clock.sleeps)  # what the early idle left
    with pytest.raises(ValueError, match="needs a prepare"):
        FixedRateLoop(100.0, step, idle=idle)


def test_the_thread_run_queue_wait_is_read_where_linux_says() -> None:
    """The real reader: a count that never goes down, and the loop's count within its misses."""
    w = RunQueueWait()
    if sys.platform.startswith("linux"):
        assert w.available
        a = w.read()
        sum(range(200_000))
        assert w.read() >= a
    w.close()
    stats = FixedRateLoop(200.0, lambda k, d: None, measure_waits=True).run(max_steps=20)
    assert stats.missed_waiting is not None and 0 <= stats.missed_waiting <= stats.missed


def test_statistics_from_a_late_waking_sleep() -> None:
    clock = FakeClock(oversleep=50e-6)  # the OS wakes us 50 us late, no spin to correct it

    def step(k: int, deadline: float) -> None:
        clock.now += 0.0001 * (1 + k % 10)  # 0.1 .. 1.0 ms

    stats = make_loop(clock, step, rate=500.0).run(max_steps=1000)
    s = stats.summary()
    assert s["lateness_us"]["p50"] == pytest.approx(50.0, abs=1e-3)
    assert s["compute_us"]["max"] == pytest.approx(1000.0, abs=1e-3)
    assert s["compute_us"]["p50"] == pytest.approx(550.0, abs=60.0)
    assert s["steps"] == 1000 and s["missed"] == 0 and s["miss_rate"] == 0.0


def test_spin_absorbs_sleep_lateness() -> None:
    clock = FakeClock(oversleep=50e-6)
    calls = {"n": 0}

    def ticking_clock() -> float:
        calls["n"] += 1
        clock.now += 1e-6  # every read costs a microsecond: the spin terminates
        return clock.now

    loop = FixedRateLoop(
        100.0, lambda k, d: None, clock=ticking_clock, sleep=clock.sleep, spin_threshold=200e-6
    )
    stats = loop.run(max_steps=20)
    # Slept to 200 us before the deadline (woken 50 us late, still early), then spun.
    assert all(s > 0.009 for s in clock.sleeps[1:])
    assert stats.lateness_max < 5e-6


def test_duration_and_stop_by_step() -> None:
    clock = FakeClock()
    stats = make_loop(clock, lambda k, d: None).run(duration=1.0)
    assert stats.steps == 100
    clock = FakeClock()
    stats = make_loop(clock, lambda k, d: k < 4).run(duration=10.0)
    assert stats.steps == 5  # the step returning False is the last


def test_keyboard_interrupt_ends_cleanly() -> None:
    clock = FakeClock()

    def step(k: int, deadline: float) -> None:
        if k == 7:
            raise KeyboardInterrupt

    stats = make_loop(clock, step).run(duration=10.0)
    assert stats.interrupted and stats.steps == 7
    assert gc.isenabled()


def test_gc_frozen_inside_steps_and_restored() -> None:
    clock = FakeClock()
    seen = []

    def step(k: int, deadline: float) -> None:
        seen.append(gc.isenabled())
        clock.now += 0.001

    was = gc.isenabled()
    stats = make_loop(clock, step, gc_interval=0.05).run(max_steps=30)
    assert not any(seen)
    assert gc.isenabled() == was
    assert stats.gc_collections >= 4  # in slack time, every 50 ms of a 300 ms run
    seen.clear()
    make_loop(clock, step, gc_mode="off").run(max_steps=3)
    assert all(seen) == was


def test_refused_realtime_requests_warn_and_carry_on(monkeypatch) -> None:
    def refuse(*args):
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr("os.sched_setscheduler", refuse)
    monkeypatch.setattr("os.sched_setaffinity", refuse)
    with pytest.warns(RuntimeWarning, match="refused"):
        granted = request_realtime(50, 0)
    assert granted == {"scheduler": "default", "affinity": None, "memory_locked": False}

    class NoLock:
        def mlockall(self, flags: int) -> int:
            return -1

    monkeypatch.setattr("ctypes.CDLL", lambda *a, **k: NoLock())
    monkeypatch.setattr("ctypes.get_errno", lambda: 12)
    with pytest.warns(RuntimeWarning, match="memory locking refused"):
        granted = request_realtime(None, None, memory_lock=True)
    assert granted["memory_locked"] is False
    clock = FakeClock()
    with pytest.warns(RuntimeWarning):
        stats = make_loop(clock, lambda k, d: None, realtime_priority=50).run(max_steps=3)
    assert stats.steps == 3


def test_bad_loop_arguments() -> None:
    with pytest.raises(ValueError, match="rate"):
        FixedRateLoop(0.0, lambda k, d: None)
    with pytest.raises(ValueError, match="gc_mode"):
        FixedRateLoop(10.0, lambda k, d: None, gc_mode="sometimes")


class RecordingQP:
    """Wraps the OSQP back end and records the time limit it is given."""

    name = "osqp"

    def __init__(self) -> None:
        self.inner = OSQPBoxSolver(4)
        self.limits: list[float | None] = []

    def solve(self, P, q, l, u, time_limit=None):  # noqa: E741
        self.limits.append(time_limit)
        return self.inner.solve(P, q, l, u, time_limit)

    def reset(self) -> None:
        self.inner.reset()


def test_osqp_time_limit_follows_the_remaining_budget(bounds: AllocationBounds) -> None:
    t = {"now": 0.0}

    def clock() -> float:
        t["now"] += 1e-5  # each read: 10 us
        return t["now"]

    qp = RecordingQP()
    settings = SQPSettings(interior_step=False, active_set_guess=False)
    alloc = SQPAllocator(
        QuadParams(), bounds, settings=settings, qp=qp, clock=clock, engine="python"
    )
    r = alloc.allocate([6.0, 0.0, 0.0], [0, 0, 0, 6.4], budget=1e-3)
    assert qp.limits and all(lim is not None for lim in qp.limits)
    assert all(0.0 < lim <= 1e-3 for lim in qp.limits)
    assert qp.limits == sorted(qp.limits, reverse=True)  # shrinking with the budget
    assert r.status in ("converged", "deadline")
    unbounded = SQPAllocator(
        QuadParams(), bounds, settings=settings, qp=RecordingQP(), engine="python"
    )
    unbounded.allocate([6.0, 0.0, 0.0], [0, 0, 0, 6.4])
    assert set(unbounded.qp.limits) == {None}


def test_closed_loop_allocates_nothing_per_step(engine: str) -> None:
    """tracemalloc over 6,000 control steps at 1 kHz of an aggressive, saturating path: memory
    in use does not grow over the last 4,500 by more than 16 KB, under 4 bytes a step, where any
    object kept per step would show (bench/bench_loop.py measures 10,000 steps of the paper
    path)."""
    params = QuadParams()
    config = loop_config(1000.0)
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    alloc = make_allocator(
        "sqp-bounded-yaw", params, bounds, SQPSettings.realtime(), options=SQPOptions(engine=engine)
    )
    assert getattr(alloc, "engine", None) == engine
    dash = WaypointTrajectory(
        [0.0, 1.0, 2.5, 4.0, 5.5], [[0, 0, 0], [0, 0, 1], [4, 3, 1], [0, 0, 1], [0, 0, 1]]
    )
    loop = ClosedLoop(alloc, dash, params, config)
    rec = LogRecorder(6_000)
    tracemalloc.start()
    try:
        for i in range(6_000):
            x = list(loop.plant.state_values())
            t = loop.time
            loop.step(deadline=math.inf)
            rec.record(loop, x, t)
            if i == 1499:
                # After a warm-up (one-off allocations of the interpreter and numpy as code
                # paths get hot, a few KB that land at random) and a full collection, which
                # also empties the free lists: what they held depends on the tests run before.
                gc.collect()
                mid, _ = tracemalloc.get_traced_memory()
                tracemalloc.reset_peak()
        _, peak = tracemalloc.get_traced_memory()
        gc.collect()
        end, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert np.abs(rec.arrays["zeta"][:, 1]).max() == pytest.approx(bounds.upper[1])  # saturated
    assert end - mid < 16 * 1024, (mid, end)  # flat
    assert peak - mid < 64 * 1024, (mid, peak)  # transient objects only


@pytest.mark.e2e  # wall clock: 2 s of real time at 250 Hz
@pytest.mark.parametrize("loop", ["native-thread", "native-step", "python"])
def test_real_time_smoke_run(tmp_path: Path, loop: str) -> None:
    engine = "python" if loop == "python" else "native"
    run = run_realtime(rate=250.0, duration=2.0, out_dir=tmp_path, figures=False,
                       options=SQPOptions(engine=engine), loop=loop)  # fmt: skip
    assert run.log.loop == {"native-step": "native"}.get(loop, loop) and run.engine == engine
    s = run.stats.summary()
    assert 490 <= s["steps"] + s["skipped"] <= 502  # every tick ran or was skipped
    assert s["wall_time_s"] == pytest.approx(2.0, abs=0.1)
    assert 0.0 <= s["lateness_us"]["p50"] <= s["lateness_us"]["max"]
    assert 0.0 < s["compute_us"]["p50"] <= s["compute_us"]["max"]
    assert s["missed"] + s["skipped"] < s["steps"]
    assert run.log.n == s["steps"]
    # Take-off has begun and the references stayed bounded.
    assert np.all(np.abs(run.log["zeta"][:, :3]) <= AllocationBounds.paper().upper[:3] + 1e-12)
    loop = json.loads((tmp_path / "loop.json").read_text())
    assert loop["steps"] == s["steps"]
    assert (tmp_path / "sqp-bounded-yaw.npz").exists() and (tmp_path / "metrics.json").exists()


def test_run_command(tmp_path: Path, capsys) -> None:
    code = main(["run", "--rate", "200", "--duration", "1", "--out", str(tmp_path),
                 "--quiet", "--no-figures", "--scenario", "fixed-yaw"])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "lateness p50/p99/max" in out and "sqp-fixed-yaw" in out
    assert main(["run", "--rate", "-5", "--quiet"]) == 2


@pytest.mark.e2e  # wall clock: a real run, stopped after its first second of flight
def test_sigterm_stops_a_run_and_its_outputs_are_written(tmp_path: Path) -> None:
    """``kill`` or a service manager's stop ends ``rtalloc run`` as Ctrl-C does: exit 0, the
    log of what was flown joined, the loop flagged interrupted (SIGTERM's default disposition
    killed it with no outputs at all)."""
    import signal
    import subprocess
    import sys
    import time

    method = "sqp-bounded-yaw"
    cmd = [sys.executable, "-m", "rtalloc", "run", "--rate", "100", "--duration", "120",
           "--out", str(tmp_path), "--quiet", "--no-figures"]  # fmt: skip
    default = lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default)  # fmt: skip
    first_chunk = tmp_path / f"{method}.chunks" / "00000.npz"
    deadline = time.monotonic() + 60
    while not first_chunk.exists():  # a second of flight is on disk: the loop is flying
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stdout + stderr
    assert "(interrupted)" in stdout
    loop = json.loads((tmp_path / "loop.json").read_text())
    assert loop["interrupted"] is True
    with np.load(tmp_path / f"{method}.npz") as z:
        n = len(z["t"])
    assert 100 <= n == loop["steps"] < 120 * 100  # the chunk on disk and the rest, not 120 s
    assert (tmp_path / "metrics.json").exists() and not first_chunk.parent.exists()


def _fly_both_steps(tmp_path: Path, chunked: bool) -> dict[str, tuple[SimulationLog, int]]:
    """RealTimeStep and NativeRealTimeStep on a fake clock with overruns (ticks 30-32 and
    100-104 skipped); chunked: every 37 rows to disk, the Python recorder 212 rows, the
    compiled loop's reference and log rings of 40 rows (the skips make the ring come round
    before a chunk is due). ``{kind: (log, skipped ticks)}``."""
    from rtalloc.rt.realtime_sim import NativeRealTimeStep, RealTimeStep
    from rtalloc.sim.chunks import ChunkedRows, ChunkWriter
    from rtalloc.sim.native_loop import NativeFlight
    from rtalloc.sim.simulation import plant_setup

    params, config = QuadParams(), loop_config(250.0)
    period = config.control_period
    bounds = AllocationBounds.paper().rescaled(period)
    traj = WaypointTrajectory([0.0, 1.0, 2.0, 3.0], [[0, 0, 0], [0, 0, 1], [1, 1, 1], [1, 1, 1]])
    n = 250 * 2 + 2
    logs = {}
    for kind in ("python", "native"):
        clock = FakeClock()
        alloc = make_allocator("analytic-saturated", params, bounds)
        folder = tmp_path / f"{kind}.chunks"
        chunks = ChunkedRows(ChunkWriter(folder) if chunked else None, 37)
        inner: RealTimeStep | NativeRealTimeStep
        if kind == "python":
            rec = LogRecorder(4 * 37 + 64 if chunked else n)
            closed = ClosedLoop(alloc, traj, params, config)
            inner = RealTimeStep(closed, rec, chunks=chunks, samples=n)
        else:
            _, plant_cfg, x0 = plant_setup(traj, params, config, None)
            rows = 40 if chunked else n
            ref = np.array([traj.sample(k * period) for k in range(rows)])
            periods = (period, config.attitude_period)
            flight = NativeFlight(alloc, (params, plant_cfg), config.controller, periods, x0, ref,
                                  samples=n)  # fmt: skip
            assert flight.ring == (40 if chunked else 0)
            inner = NativeRealTimeStep(flight, n, period, 0.5, chunks=chunks,
                                       reference=lambda k: traj.sample(k * period))  # fmt: skip

        def step(k: int, deadline: float, inner=inner, clock=clock) -> bool | None:
            if k in (29, 99):
                clock.now += 0.013 if k == 29 else 0.021  # an overrun: later ticks skipped
            return inner(k, deadline)

        stats = make_loop(clock, step, rate=250.0).run(duration=2.0)
        logs[kind] = (inner.log("x"), stats.skipped)
        if chunked:
            assert chunks.writer is not None
            assert chunks.writer.chunks >= 10 and chunks.writer.lost_rows == 0
    return logs


def test_native_real_time_step_flies_what_the_python_step_flies(tmp_path: Path) -> None:
    """The compiled per-tick step against the Python one: the same ticks, the same rows, the
    same values (the closed form, so no wall-clock deadline enters); and each step's log
    written in chunks, with rolling buffers, is its in-memory log bit for bit."""
    plain = _fly_both_steps(tmp_path / "plain", chunked=False)
    (py, py_skipped), (na, na_skipped) = plain["python"], plain["native"]
    assert py_skipped == na_skipped == 8
    assert py.n == na.n > 400 and na.loop == "native"
    for name in ("t", "position", "velocity", "attitude", "zeta", "tau", "controls", "status"):
        np.testing.assert_array_equal(py[name], na[name], err_msg=name)
    assert np.ptp(na["position"][:, 2]) > 0.5  # it flew
    chunked = _fly_both_steps(tmp_path / "chunked", chunked=True)
    for kind in ("python", "native"):
        whole, parts = plain[kind][0], chunked[kind][0]
        assert parts.arrays.keys() == whole.arrays.keys()
        for name in set(whole.arrays) - {"solve_time"}:  # the one field read off the clock
            np.testing.assert_array_equal(parts[name], whole[name], err_msg=f"{kind} {name}")
        assert parts["solve_time"].shape == whole["solve_time"].shape


class _SteadyClock:
    """A fake clock that keeps nothing per tick (FakeClock records its sleeps)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.now += dt


@pytest.mark.parametrize("kind", ["python", "native"])
def test_a_chunked_real_time_flight_does_not_grow_with_its_length(tmp_path: Path, kind) -> None:
    """12,000 samples (48 s at 250 Hz, the saturated closed form on a fake clock), the log on
    disk every second: after the first 3,000 samples the memory in use grows by less than
    64 KB (the in-memory log grows by 401 B a sample, 3.6 MB over the 9,000), the step's
    buffers are the same for a flight of five hours, and the chunks joined hold every
    sample flown."""
    from rtalloc.rt.realtime_sim import CHUNK_SECONDS, NativeRealTimeStep, real_time_step

    params, config = QuadParams(), loop_config(250.0)
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    alloc = make_allocator("analytic-saturated", params, bounds)
    traj = WaypointTrajectory([0.0, 2.0, 30.0, 48.0], [[0, 0, 0], [0, 0, 1], [3, 2, 1], [0, 0, 1]])

    def buffers(samples: int, folder: Path) -> int:
        step = real_time_step(alloc, traj, params, config, samples, chunk_dir=folder, engine=kind)
        if isinstance(step, NativeRealTimeStep):
            arrays = [*step.full.arrays.values(), step.flight.ref, step.flight.codes, step.rows]
        else:
            arrays = list(step.recorder.arrays.values())
        return sum(a.nbytes for a in arrays)

    five_hours = 5 * 3600 * 250
    assert buffers(12_002, tmp_path / "a") == buffers(five_hours, tmp_path / "b")
    assert buffers(five_hours, tmp_path / "b") < 2e6  # a few chunks' rows
    step = real_time_step(alloc, traj, params, config, 12_002, chunk_dir=tmp_path / "c",
                          engine=kind)  # fmt: skip
    assert (kind == "native") == isinstance(step, NativeRealTimeStep)
    clock = _SteadyClock()
    marks: dict[str, int] = {}

    def tick(k: int, deadline: float) -> bool | None:
        if k == 3_000:
            gc.collect()
            marks["mid"] = tracemalloc.get_traced_memory()[0]
        return step(k, deadline)

    tracemalloc.start()
    try:
        stats = make_loop(clock, tick, rate=250.0).run(max_steps=12_000)  # type: ignore[arg-type]
        gc.collect()
        end = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    writer = step.chunks.writer
    assert writer is not None and writer.chunks >= 40 * CHUNK_SECONDS and writer.lost_rows == 0
    assert end - marks["mid"] < 64 * 1024, (marks, end)
    log = step.log("x")
    assert log.n == stats.steps == 12_000
    np.testing.assert_allclose(np.diff(log["t"]), config.control_period)  # every sample, in order
    assert np.ptp(log["position"][:, 0]) > 2.0  # it flew the path

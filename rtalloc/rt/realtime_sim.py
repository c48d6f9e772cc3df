"""The closed loop flown in real time: :class:`~rtalloc.sim.simulation.ClosedLoop` inside a
:class:`~rtalloc.rt.realtime.FixedRateLoop`, the plant advanced one control period per tick.

Each tick measures the plant, runs the position PID and the allocator with a deadline, then
advances the plant (attitude PID and physics) to the next tick. When the loop skips ticks after an
overrun, the plant is flown through them on the held references, so simulated time stays equal
to wall time (or ``time_scale`` times it). This is ``rtalloc run``; the outputs are those of
``rtalloc simulate`` plus ``loop.json`` with the loop statistics.

With an output folder the log is written as it flies (:mod:`rtalloc.sim.chunks`): a chunk of
:data:`CHUNK_SECONDS` of flight to ``<out>/<method>.chunks/`` one field per tick, so resident
memory does not grow with the flight; the compiled loop's inputs (the reference) and log are
rolling buffers refilled and drained the same way. At the end the chunks are joined into
``<method>.npz`` (and removed once it is written); after a kill they are what is left.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp import SQPSettings
from rtalloc.core.sqp_settings import Engine
from rtalloc.rt.native_thread import BUFFER_SECONDS, NativeThreadLoop
from rtalloc.rt.realtime import FixedRateLoop, LoopStats
from rtalloc.sim.chunks import ChunkedRows, ChunkWriter
from rtalloc.sim.methods import SQPOptions, engine_of
from rtalloc.sim.metrics import RunMetrics, compute_metrics
from rtalloc.sim.native_loop import DONE, NativeFlight, loop_for
from rtalloc.sim.outputs import metrics_document, save_log, simulation_setup, write_json
from rtalloc.sim.plant import PlantConfig
from rtalloc.sim.scenarios import PAPER_TRANSITIONS, is_fixed_yaw, make_allocator
from rtalloc.sim.simulation import (
    ClosedLoop,
    LogRecorder,
    SimulationConfig,
    SimulationLog,
    plant_setup,
)
from rtalloc.sim.trajectory import Trajectory, paper_trajectory

#: Seconds of flight per log chunk.
CHUNK_SECONDS = 1.0
#: Share of the period an allocation always gets, even on a tick that started late.
MIN_BUDGET_FRACTION = 0.05


def loop_config(rate: float, motor_time_constant: float = 0.0) -> SimulationConfig:
    """Rates for a control loop at ``rate`` Hz: attitude at 500 Hz or the control rate if
    faster, physics at 1 kHz or the attitude rate if faster (whole ratios)."""
    if not rate > 0.0:
        raise ValueError(f"rate must be > 0, got {rate!r}")
    control = 1.0 / rate
    attitude = control / max(1, round(control / 0.002))
    physics = attitude / max(1, round(attitude / 0.001))
    plant = PlantConfig(physics_dt=physics, motor_time_constant=motor_time_constant)
    return SimulationConfig(control_period=control, attitude_period=attitude, plant=plant)


class RealTimeStep:
    """The step of a :class:`FixedRateLoop` that flies a :class:`ClosedLoop` in real time.

    Tick ``k`` flies control sample ``k - offset``: skipped ticks are first flown on the held
    references (:meth:`ClosedLoop.hold`); the allocator gets the deadline
    ``tick start + allocation_fraction * period``, but at least
    :data:`MIN_BUDGET_FRACTION` of the period from the moment it is called (the closed forms
    ignore it); ``period`` is the loop's, ``control_period / time_scale``. Each sample is
    recorded into ``recorder``; the step returns False (stop) after ``samples`` samples
    (default: the recorder's capacity). With ``chunks``, the recorder's rows go to disk every
    chunk and the recorder starts again (it needs only a chunk's rows and a few ticks).
    """

    def __init__(
        self,
        closed: ClosedLoop,
        recorder: LogRecorder,
        allocation_fraction: float = 0.5,
        clock: Callable[[], float] = time.perf_counter,
        chunks: ChunkedRows | None = None,
        samples: int | None = None,
        time_scale: float = 1.0,
    ) -> None:
        self.closed = closed
        self.clock = clock  # the loop's clock (injectable for tests)
        self.recorder = recorder
        self.chunks = chunks or ChunkedRows(None, 1)
        self.samples = recorder.capacity if samples is None else samples
        self.recorded = 0
        self.offset = 0
        self.period = closed.config.control_period / time_scale
        self.budget = allocation_fraction * self.period
        self.floor = MIN_BUDGET_FRACTION * self.period

    def __call__(self, k: int, deadline: float) -> bool | None:
        closed = self.closed
        behind = k - self.offset - closed.k
        if behind > 0:  # ticks skipped after an overrun; never past the flight's end
            closed.hold(min(behind, max(self.samples - closed.k, 0)))
        if closed.k >= self.samples:
            return False
        x_before = list(closed.plant.state_values())
        t = closed.time
        # A tick that starts late still gives the allocator a small budget from now: with a
        # zero budget it could only hold the last reference (a flagged fallback), while its own
        # bounded worst case (SQPSettings.realtime) keeps the overrun small.
        alloc_deadline = max(deadline - self.period + self.budget, self.clock() + self.floor)
        closed.step(deadline=alloc_deadline)
        rec = self.recorder
        rec.record(closed, x_before, t)
        self.recorded += 1
        if self.chunks.tick(self._rows, rec.n):
            rec.n = 0
        return self.recorded < self.samples and rec.n < rec.capacity

    def _rows(self) -> dict[str, np.ndarray]:
        n = self.recorder.n
        return {name: a[:n].copy() for name, a in self.recorder.arrays.items()}

    def log(self, method: str) -> SimulationLog:
        """Every sample flown (joined from the chunks)."""
        rec = self.recorder
        return SimulationLog(self.chunks.whole(rec.log(method).arrays), method)


class NativeRealTimeStep:
    """:class:`RealTimeStep` with the closed loop compiled (:class:`NativeFlight`): the same
    ticks, deadlines and held references, one call into C per tick. The C log is indexed by
    control sample (modulo the flight's :attr:`~NativeFlight.ring`); :meth:`log` keeps the
    samples a tick flew, in order, as the Python step records them.

    With a ring, ``reference(k)`` gives sample k's reference row: the row of each sample
    flown is refilled with the sample one ring ahead, and the rows flown go to ``chunks``
    before the ring comes round to them."""

    def __init__(
        self,
        flight: NativeFlight,
        capacity: int,
        period: float,
        allocation_fraction: float,
        recorder: LogRecorder | None = None,
        chunks: ChunkedRows | None = None,
        reference: Callable[[int], tuple[float, ...]] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.flight = flight
        self.clock = clock  # the loop's clock (injectable for tests)
        self.ring = flight.ring
        if self.ring and reference is None:
            raise ValueError("a flight with rolling buffers needs its reference function")
        rows = self.ring or capacity
        self.full = recorder if recorder is not None else LogRecorder(rows)
        flight.attach(self.full.arrays)
        self.samples = capacity
        self.chunks = chunks or ChunkedRows(None, 1)
        self.reference = reference
        self.filled = len(flight.ref)  # the reference rows hold samples < filled
        self.rows = np.zeros(rows, dtype=np.intp)  # samples flown since the last chunk
        self.count = 0
        self.flown = 0
        self.offset = 0
        self.period = period
        self.budget = allocation_fraction * period
        self.floor = MIN_BUDGET_FRACTION * period
        self.crash: str | None = None

    def __call__(self, k: int, deadline: float) -> bool | None:
        flight, state = self.flight, self.flight.state
        behind = k - self.offset - state.k
        if behind > 0:  # ticks skipped after an overrun; never past the flight's end
            flight.hold(min(behind, self.samples - state.k))
        if state.k >= self.samples:
            return False
        sample = state.k
        if self.count and self.ring and sample - self.rows[0] >= self.ring:
            self._drain()  # the ring is about to come round to rows not yet in a chunk
        now = self.clock()
        budget = max(deadline - self.period + self.budget, now + self.floor) - now
        flown, end = flight.run(sample + 1, budget)
        if flown:
            self.rows[self.count] = sample
            self.count += 1
            self.flown += 1
        if end != DONE:
            self.crash = f"the flight ended at sample {sample} (code {end})"
            return False
        if self.ring:
            self._refill()
            if self.chunks.tick(self._chunk_rows, self.count):
                self.count = 0
        return self.flown < self.samples and self.count < len(self.rows)

    def _refill(self) -> None:
        """The reference rows of the samples flown or held: the samples one ring ahead."""
        assert self.reference is not None
        ref, ring = self.flight.ref, self.ring
        k = max(self.filled, self.flight.state.k)
        end = self.flight.state.k + ring
        while k < end:
            ref[k % ring] = self.reference(k)
            k += 1
        self.filled = k

    def _chunk_rows(self) -> dict[str, np.ndarray]:
        """Copies of the rows flown since the last chunk: one slice each when they are
        consecutive in the log (no skipped tick, no wrap: a memcpy, 6x faster than gathering)."""
        arrays, samples = self.full.arrays, self.rows[: self.count]
        if self.count:
            first = int(samples[0]) % self.ring if self.ring else int(samples[0])
            end = first + self.count
            if samples[-1] - samples[0] == self.count - 1 and end <= len(self.rows):
                return {name: a[first:end].copy() for name, a in arrays.items()}
        index = samples % self.ring if self.ring else samples
        return {name: a[index] for name, a in arrays.items()}

    def _drain(self) -> None:
        writer = self.chunks.writer
        if writer is None:
            raise RuntimeError("a ring without a chunk writer would lose rows")
        writer.begin(self._chunk_rows())
        self.count = 0

    def log(self, method: str) -> SimulationLog:
        tail = self._chunk_rows()
        return SimulationLog(self.chunks.whole(tail), method, loop="native", crash=self.crash)


@dataclass
class RealTimeRun:
    """Outcome of :func:`run_realtime`."""

    method: str
    log: SimulationLog
    stats: LoopStats
    metrics: RunMetrics
    #: "native", "python" (the SQP's engine) or "closed-form".
    engine: str = "closed-form"
    #: Rows that could not be written to disk (a full disk, say), and the errors.
    lost_rows: int = 0
    log_errors: int = 0


#: How ``rtalloc run`` flies: the fixed-rate loop in a native thread
#: (:mod:`~rtalloc.rt.native_thread`), the Python loop calling the compiled step once per tick,
#: or the Python loop and step.
LOOPS = ("native-thread", "native-step", "python")


class LoopChoiceError(ValueError):
    """A loop that does not exist, or a compiled loop asked for a method it cannot fly."""


def loop_kind(loop: str, engine: Engine | str, allocator: AllocatorBase) -> str:
    """The loop that flies: ``loop`` if the compiled loop can fly ``allocator``
    (:class:`LoopChoiceError` otherwise); for ``auto`` the native thread where ``engine``
    lets the compiled loop fly it, else Python."""
    if loop not in ("auto", *LOOPS):
        raise LoopChoiceError(f"loop must be auto or one of {LOOPS}, got {loop!r}")
    if loop == "python":
        return loop
    try:
        native = loop_for(Engine.NATIVE if loop != "auto" else engine, allocator)
    except ValueError as exc:
        raise LoopChoiceError(f"--loop {loop}: {exc}") from None
    if loop == "auto":
        return "native-thread" if native is Engine.NATIVE else "python"
    return loop


def _native_flight(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    config: SimulationConfig,
    samples: int,
    rows: int,
) -> tuple[NativeFlight, Callable[[int], tuple[float, ...]]]:
    """The compiled flight of ``samples`` samples with ``rows`` reference and log rows
    (rolling when fewer than the samples), and its reference function."""
    period = config.control_period
    _, plant_cfg, x0 = plant_setup(trajectory, params, config, None)
    sample = trajectory.sample
    ref = np.array([sample(k * period) for k in range(rows)], dtype=np.float64)
    periods = (period, config.attitude_period)
    flight = NativeFlight(allocator, (params, plant_cfg), config.controller, periods, x0, ref,
                          samples=samples)  # fmt: skip
    return flight, lambda k: sample(k * period)


def _chunks(config: SimulationConfig, chunk_dir: Path | None) -> ChunkedRows:
    writer = None
    if chunk_dir is not None:
        shutil.rmtree(chunk_dir, ignore_errors=True)  # an earlier run's leftovers
        writer = ChunkWriter(chunk_dir)
    return ChunkedRows(writer, max(1, round(CHUNK_SECONDS / config.control_period)))


def real_time_step(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    config: SimulationConfig,
    samples: int,
    allocation_fraction: float = 0.5,
    time_scale: float = 1.0,
    chunk_dir: Path | None = None,
    engine: Engine | str = Engine.AUTO,
) -> RealTimeStep | NativeRealTimeStep:
    """The step of a real-time flight of ``samples`` control samples: compiled when ``engine``
    allows (:func:`~rtalloc.sim.native_loop.loop_for`). With ``chunk_dir`` the log goes there
    in chunks and the step's buffers hold a few chunks' rows whatever the flight's length;
    without, the whole log is kept in memory."""
    LogRecorder.check_capacity(samples)  # the outputs hold the whole log at the end
    chunks = _chunks(config, chunk_dir)
    # A chunk's rows, plus the ticks a chunk takes to write (one field each) and a margin.
    rows = samples if chunk_dir is None else min(samples, 4 * chunks.rows_per_chunk + 64)
    if loop_for(engine, allocator) is Engine.NATIVE:
        flight, reference = _native_flight(allocator, trajectory, params, config, samples, rows)
        return NativeRealTimeStep(
            flight,
            samples,
            config.control_period / time_scale,
            allocation_fraction,
            chunks=chunks,
            reference=reference,
        )
    closed = ClosedLoop(allocator, trajectory, params, config)
    return RealTimeStep(closed, LogRecorder(rows), allocation_fraction, chunks=chunks,
                        samples=samples, time_scale=time_scale)  # fmt: skip


def native_thread_loop(
    allocator: AllocatorBase,
    trajectory: Trajectory,
    params: QuadParams,
    config: SimulationConfig,
    samples: int,
    rate: float,
    chunk_dir: Path | None = None,
    **loop: Any,
) -> NativeThreadLoop:
    """A real-time flight of ``samples`` control samples in a native thread ticking at
    ``rate`` (wall time), with rolling buffers of :data:`~rtalloc.rt.native_thread.BUFFER_SECONDS`
    of flight; ``loop``: :class:`~rtalloc.rt.native_thread.NativeThreadLoop`'s options."""
    LogRecorder.check_capacity(samples)
    chunks = _chunks(config, chunk_dir)
    buffer = max(round(BUFFER_SECONDS / config.control_period), 4 * chunks.rows_per_chunk)
    rows = min(samples, buffer)
    flight, reference = _native_flight(allocator, trajectory, params, config, samples, rows)
    return NativeThreadLoop(flight, reference, rate, samples, chunks=chunks,
                            min_budget_fraction=MIN_BUDGET_FRACTION, **loop)  # fmt: skip


def run_realtime(
    method: str = "sqp-bounded-yaw",
    rate: float = 500.0,
    duration: float = 60.0,
    out_dir: Path | None = None,
    params: QuadParams | None = None,
    trajectory: Trajectory | None = None,
    settings: SQPSettings | None = None,
    allocation_fraction: float = 0.5,
    realtime_priority: int | None = None,
    cpu: int | None = None,
    figures: bool = True,
    on_tick: Callable[[LoopStats], None] | None = None,
    spin_threshold: float = 200e-6,
    options: SQPOptions | None = None,
    time_scale: float = 1.0,
    loop: str = "auto",
    memory_lock: bool = False,
) -> RealTimeRun:
    """Fly ``method`` on the internal plant at ``rate`` Hz for ``duration`` seconds of flight.

    ``allocation_fraction`` of each period is the SQP's deadline (the rest is for the plant,
    the attitude loop and logging); the real-time SQP profile (:meth:`SQPSettings.realtime`) is
    the default. ``time_scale`` flies that many seconds of flight per second of wall time (the
    loop ticks at ``rate * time_scale``; deadlines and loop statistics are in wall time): a soak
    test of hours in minutes. With ``out_dir`` the log is written as it flies (see the module
    docstring). KeyboardInterrupt ends the run early and the outputs are still written.
    ``loop`` (:data:`LOOPS`; ``auto``: the native thread wherever the compiled loop flies the
    method) says what ticks; ``realtime_priority``, ``cpu`` and ``memory_lock`` are requests
    for the ticking thread (warned about when refused).
    """
    if not 0.0 < allocation_fraction <= 1.0:
        raise ValueError(f"allocation_fraction must be in (0, 1], got {allocation_fraction!r}")
    if not (0.0 < time_scale <= 1000.0):
        raise ValueError(f"time_scale must be in (0, 1000], got {time_scale!r}")
    params = params or QuadParams()
    config = loop_config(rate)
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    is_paper = trajectory is None
    trajectory = trajectory or paper_trajectory()
    allocator = make_allocator(
        method, params, bounds, settings or SQPSettings.realtime(), options=options
    )
    samples = int(duration * rate) + 2
    chunk_dir = None if out_dir is None else Path(out_dir) / f"{method}.chunks"
    engine = (options or SQPOptions()).engine
    kind = loop_kind(loop, engine, allocator)
    requests = dict(spin_threshold=spin_threshold, realtime_priority=realtime_priority, cpu=cpu,
                    on_tick=on_tick, memory_lock=memory_lock)  # fmt: skip
    ticking: FixedRateLoop | NativeThreadLoop
    if kind == "native-thread":
        ticking = native_thread_loop(
            allocator,
            trajectory,
            params,
            config,
            samples,
            rate * time_scale,
            chunk_dir,
            allocation_fraction=allocation_fraction,
            **requests,
        )
        stepper: RealTimeStep | NativeRealTimeStep | NativeThreadLoop = ticking
    else:
        stepper = real_time_step(
            allocator,
            trajectory,
            params,
            config,
            samples,
            allocation_fraction,
            time_scale,
            chunk_dir,
            Engine.NATIVE if kind == "native-step" else Engine.PYTHON,
        )
        ticking = FixedRateLoop(rate * time_scale, stepper, **requests)  # type: ignore[arg-type]
    writer = stepper.chunks.writer
    stats = ticking.run(duration=duration / time_scale)
    log = stepper.log(method)
    metrics = compute_metrics(
        log,
        bounds,
        fixed_yaw=is_fixed_yaw(method),
        transitions=PAPER_TRANSITIONS if is_paper else (),
        wall_time=stats.wall_time,
    )
    run = RealTimeRun(method, log, stats, metrics, engine_of(allocator))
    if writer is not None:
        run.lost_rows, run.log_errors = writer.lost_rows, writer.errors
    if isinstance(stepper, NativeThreadLoop):
        run.lost_rows += stepper.lost_rows
    if out_dir is not None:
        name = "paper" if is_paper else type(trajectory).__name__
        write_outputs(run, Path(out_dir), bounds, params, config, figures, name)
        if writer is not None and (Path(out_dir) / f"{method}.npz").exists():
            shutil.rmtree(writer.folder, ignore_errors=True)  # all in <method>.npz now
    return run


def write_outputs(
    run: RealTimeRun,
    out_dir: Path,
    bounds: AllocationBounds,
    params: QuadParams,
    config: SimulationConfig,
    figures: bool = True,
    trajectory_name: str = "paper",
) -> None:
    """``<method>.npz``, ``metrics.json``, ``loop.json`` and the figures that apply."""
    out_dir.mkdir(parents=True, exist_ok=True)
    save_log(run.log, out_dir / f"{run.method}.npz")
    doc = metrics_document(
        "real-time",
        {run.method: {**run.metrics.to_json(), "engine": run.engine, "loop": run.log.loop}},
        simulation_setup(config),
        bounds,
        trajectory=trajectory_name,
    )
    write_json(out_dir / "metrics.json", doc)
    log = {"lost_rows": run.lost_rows, "errors": run.log_errors}
    write_json(out_dir / "loop.json", {**run.stats.summary(), "log": log})
    if figures and run.log.n > 1:
        from rtalloc.sim.figures import write_figures

        write_figures({run.method: run.log}, bounds, params, out_dir)

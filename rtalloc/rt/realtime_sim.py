"""The closed loop flown in real time: :class:`~rtalloc.sim.simulation.ClosedLoop` inside a
:class:`~rtalloc.rt.realtime.FixedRateLoop`, the plant advanced one control period per tick.

Each tick measures the plant, runs the position PID and the allocator with a deadline, then
advances the plant (attitude PID and physics) to the next tick. When the loop skips ticks after an
overrun, the plant is flown through them on the held references, so simulated time stays equal
to wall time. This is ``rtalloc run``; the outputs are those of ``rtalloc simulate`` plus
``loop.json`` with the loop statistics.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp import SQPSettings
from rtalloc.core.sqp_settings import Engine
from rtalloc.rt.realtime import FixedRateLoop, LoopStats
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


#: Share of the period an allocation always gets, even on a tick that started late.
MIN_BUDGET_FRACTION = 0.05


class RealTimeStep:
    """The step of a :class:`FixedRateLoop` that flies a :class:`ClosedLoop` in real time.

    Tick ``k`` flies control sample ``k - offset``: skipped ticks are first flown on the held
    references (:meth:`ClosedLoop.hold`); the allocator gets the deadline
    ``tick start + allocation_fraction * period``, but at least
    :data:`MIN_BUDGET_FRACTION` of the period from the moment it is called (the closed forms
    ignore it). Each sample is
    recorded into ``recorder``; the step returns False (stop) once the recorder is full.
    """

    def __init__(
        self,
        closed: ClosedLoop,
        recorder: LogRecorder,
        allocation_fraction: float = 0.5,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.closed = closed
        self.clock = clock  # the loop's clock (injectable for tests)
        self.recorder = recorder
        self.offset = 0
        self.period = closed.config.control_period
        self.budget = allocation_fraction * self.period
        self.floor = MIN_BUDGET_FRACTION * self.period

    def __call__(self, k: int, deadline: float) -> bool | None:
        closed = self.closed
        behind = k - self.offset - closed.k
        if behind > 0:
            closed.hold(behind)  # ticks skipped after an overrun
        x_before = list(closed.plant.state_values())
        t = closed.time
        # A tick that starts late still gives the allocator a small budget from now: with a
        # zero budget it could only hold the last reference (a flagged fallback), while its own
        # bounded worst case (SQPSettings.realtime) keeps the overrun small.
        alloc_deadline = max(deadline - self.period + self.budget, self.clock() + self.floor)
        closed.step(deadline=alloc_deadline)
        rec = self.recorder
        rec.record(closed, x_before, t)
        return rec.n < rec.arrays["t"].shape[0]


class NativeRealTimeStep:
    """:class:`RealTimeStep` with the closed loop compiled (:class:`NativeFlight`): the same
    ticks, deadlines and held references, one call into C per tick. The C log is indexed by
    control sample; :meth:`log` keeps the samples a tick flew, in order, as the Python step
    records them."""

    def __init__(
        self,
        flight: NativeFlight,
        capacity: int,
        period: float,
        allocation_fraction: float,
        recorder: LogRecorder | None = None,
    ) -> None:
        self.flight = flight
        self.full = recorder if recorder is not None else LogRecorder(capacity)
        flight.attach(self.full.arrays)
        self.rows = np.zeros(capacity, dtype=np.intp)
        self.count = 0
        self.offset = 0
        self.period = period
        self.budget = allocation_fraction * period
        self.floor = MIN_BUDGET_FRACTION * period
        self.crash: str | None = None

    def __call__(self, k: int, deadline: float) -> bool | None:
        flight, state = self.flight, self.flight.state
        behind = k - self.offset - state.k
        if behind > 0:
            flight.hold(behind)  # ticks skipped after an overrun
        if state.k >= len(self.rows):
            return False
        now = time.perf_counter()
        budget = max(deadline - self.period + self.budget, now + self.floor) - now
        sample = state.k
        flown, end = flight.run(sample + 1, budget)
        if flown:
            self.rows[self.count] = sample
            self.count += 1
        if end != DONE:
            self.crash = f"the flight ended at sample {sample} (code {end})"
            return False
        return self.count < len(self.rows)

    def log(self, method: str) -> SimulationLog:
        rows = self.rows[: self.count]
        arrays = {name: a[rows] for name, a in self.full.arrays.items()}
        return SimulationLog(arrays, method, loop="native", crash=self.crash)


@dataclass
class RealTimeRun:
    """Outcome of :func:`run_realtime`."""

    method: str
    log: SimulationLog
    stats: LoopStats
    metrics: RunMetrics
    #: "native", "python" (the SQP's engine) or "closed-form".
    engine: str = "closed-form"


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
) -> RealTimeRun:
    """Fly ``method`` on the internal plant at ``rate`` Hz for ``duration`` seconds of wall time.

    ``allocation_fraction`` of each period is the SQP's deadline (the rest is for the plant,
    the attitude loop and logging); the real-time SQP profile (:meth:`SQPSettings.realtime`) is
    the default. KeyboardInterrupt ends the run early and the outputs are still written.
    """
    if not 0.0 < allocation_fraction <= 1.0:
        raise ValueError(f"allocation_fraction must be in (0, 1], got {allocation_fraction!r}")
    params = params or QuadParams()
    config = loop_config(rate)
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    is_paper = trajectory is None
    trajectory = trajectory or paper_trajectory()
    allocator = make_allocator(
        method, params, bounds, settings or SQPSettings.realtime(), options=options
    )
    capacity = int(duration * rate) + 2
    loop_kind = loop_for((options or SQPOptions()).engine, allocator)
    step: RealTimeStep | NativeRealTimeStep
    if loop_kind is Engine.NATIVE:
        _, plant_cfg, x0 = plant_setup(trajectory, params, config, None)
        times = np.arange(capacity) * config.control_period
        ref = np.array([trajectory.sample(float(t)) for t in times], dtype=np.float64)
        flight = NativeFlight(allocator, (params, plant_cfg), config.controller,
                              (config.control_period, config.attitude_period), x0, ref)  # fmt: skip
        step = NativeRealTimeStep(flight, capacity, config.control_period, allocation_fraction)
    else:
        rec = LogRecorder(capacity)
        step = RealTimeStep(ClosedLoop(allocator, trajectory, params, config), rec,
                            allocation_fraction)  # fmt: skip

    loop = FixedRateLoop(
        rate,
        step,
        spin_threshold=spin_threshold,
        realtime_priority=realtime_priority,
        cpu=cpu,
        on_tick=on_tick,
    )
    stats = loop.run(duration=duration)
    log = step.log(method) if isinstance(step, NativeRealTimeStep) else rec.log(method)
    metrics = compute_metrics(
        log,
        bounds,
        fixed_yaw=is_fixed_yaw(method),
        transitions=PAPER_TRANSITIONS if is_paper else (),
        wall_time=stats.wall_time,
    )
    run = RealTimeRun(method, log, stats, metrics, engine_of(allocator))
    if out_dir is not None:
        name = "paper" if is_paper else type(trajectory).__name__
        write_outputs(run, Path(out_dir), bounds, params, config, figures, name)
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
    write_json(out_dir / "loop.json", run.stats.summary())
    if figures and run.log.n > 1:
        from rtalloc.sim.figures import write_figures

        write_figures({run.method: run.log}, bounds, params, out_dir)

"""The paper's Section V scenarios on the internal plant: :func:`run_scenarios` flies the methods
of :mod:`rtalloc.sim.methods` and writes ``<method>.npz``, ``metrics.json`` and the figures.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp import SQPSettings
from rtalloc.sim.methods import (
    METHODS,
    PAPER_FIXED_YAW,
    SCENARIOS,
    SQPOptions,
    engine_of,
    scenario_methods,
)
from rtalloc.sim.methods import method as method_spec
from rtalloc.sim.metrics import RunMetrics, compute_metrics
from rtalloc.sim.outputs import metrics_document, save_log, simulation_setup, write_json
from rtalloc.sim.simulation import SimulationConfig, SimulationLog, simulate
from rtalloc.sim.trajectory import Trajectory, paper_trajectory

__all__ = [
    "METHODS",
    "PAPER_FIXED_YAW",
    "PAPER_TRANSITIONS",
    "SCENARIOS",
    "MethodRun",
    "is_fixed_yaw",
    "make_allocator",
    "run_scenarios",
    "save_log",
    "scenario_methods",
]

#: Hover-to-straight and straight-to-hover transitions of :func:`paper_trajectory` [s]: the
#: straight legs start at 15 s and 65 s and end at 27 s and 77 s; landing starts at 85 s.
PAPER_TRANSITIONS: tuple[tuple[float, float], ...] = (
    (14.0, 20.0),
    (25.0, 30.0),
    (64.0, 70.0),
    (75.0, 80.0),
)


def is_fixed_yaw(name: str) -> bool:
    return method_spec(name).fixed_yaw


def make_allocator(
    name: str,
    params: QuadParams,
    bounds: AllocationBounds,
    settings: SQPSettings | None = None,
    qp: str = "osqp",
    yaw: float = PAPER_FIXED_YAW,
    options: SQPOptions | None = None,
) -> AllocatorBase:
    """The allocator behind a method name (:data:`rtalloc.sim.methods.METHODS`)."""
    return method_spec(name).make(params, bounds, settings, qp, yaw, options)


#: Name suffix of the paper-problem run flown next to a run with problem options.
BASELINE_SUFFIX = "-paper-problem"


@dataclass
class MethodRun:
    """One method's log, metrics and wall time."""

    method: str
    log: SimulationLog
    metrics: RunMetrics
    wall_time: float
    #: "native", "python" (the SQP's engine) or "closed-form".
    engine: str = "closed-form"


def run_scenarios(
    scenario: str = "all",
    out_dir: Path | None = None,
    params: QuadParams | None = None,
    bounds: AllocationBounds | None = None,
    trajectory: Trajectory | None = None,
    config: SimulationConfig | None = None,
    settings: SQPSettings | None = None,
    qp: str = "osqp",
    duration: float | None = None,
    methods: Sequence[str] | None = None,
    figures: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
    options: SQPOptions | None = None,
) -> dict[str, MethodRun]:
    """Fly the methods of ``scenario`` and, with ``out_dir``, write the outputs.

    Defaults: OS4 parameters, Table II bounds at the control period, :func:`paper_trajectory`,
    the default :class:`SimulationConfig` and SQP settings (Table I). ``transitions`` metrics use
    :data:`PAPER_TRANSITIONS` for the paper trajectory and are empty for other paths.
    ``options``: the SQP engine and problem options (:class:`SQPOptions`).
    """
    params = params or QuadParams()
    config = config or SimulationConfig()
    bounds = bounds or AllocationBounds.paper().rescaled(config.control_period)
    is_paper = trajectory is None
    trajectory = trajectory or paper_trajectory()
    chosen = tuple(methods) if methods is not None else scenario_methods(scenario)

    def fly(method: str, name: str, opts: SQPOptions | None) -> MethodRun:
        alloc = make_allocator(method, params, bounds, settings, qp, options=opts)
        cb = None if progress is None else (lambda k, n: progress(name, k, n))
        t0 = time.perf_counter()
        engine = (opts or SQPOptions()).engine  # the same word picks the SQP engine and loop
        log = simulate(alloc, trajectory, params, config, duration, name, cb, engine=engine)
        wall = time.perf_counter() - t0
        metrics = compute_metrics(
            log,
            bounds,
            fixed_yaw=is_fixed_yaw(method),
            transitions=PAPER_TRANSITIONS if is_paper else (),
            wall_time=wall,
        )
        return MethodRun(name, log, metrics, wall, engine_of(alloc))

    runs: dict[str, MethodRun] = {}
    for method in chosen:
        runs[method] = fly(method, method, options)
    # With problem options, each SQP method also flies the paper's problem: the comparison.
    baselines: dict[str, MethodRun] = {}
    if options is not None and (options.yaw_preference or options.rate_smoothing):
        for method in chosen:
            if method.startswith("sqp"):
                name = f"{method}{BASELINE_SUFFIX}"
                baselines[name] = fly(method, name, SQPOptions(engine=options.engine))
    runs.update(baselines)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        for run in runs.values():
            save_log(run.log, out_dir / f"{run.method}.npz")
        doc = metrics_document(
            "simulate",
            {
                m: {**r.metrics.to_json(), "engine": r.engine, "loop": r.log.loop}
                for m, r in runs.items()
            },
            simulation_setup(config),
            bounds,
            scenario=scenario,
            trajectory="paper" if is_paper else type(trajectory).__name__,
        )
        write_json(out_dir / "metrics.json", doc)
        if figures:
            from rtalloc.sim.figures import options_figure, write_figures

            paper_runs = {m: r.log for m, r in runs.items() if m not in baselines}
            write_figures(paper_runs, bounds, params, out_dir)
            if baselines and options is not None:
                pairs = {
                    m[: -len(BASELINE_SUFFIX)]: (r.log, runs[m[: -len(BASELINE_SUFFIX)]].log)
                    for m, r in baselines.items()
                }
                options_figure(pairs, bounds, options, out_dir / "fig_options.png")
    return runs

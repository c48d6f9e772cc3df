"""Command line: ``rtalloc <command>``. Degrees appear only here (and in config and plots)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rtalloc import (
    AllocationBounds,
    AllocatorBase,
    ClosedFormAllocator,
    QuadParams,
    SaturatedClosedFormAllocator,
    SQPAllocator,
    SQPSettings,
    __version__,
)
from rtalloc.cli_args import (
    ACCELERATION,
    ANGLE_DEG,
    DURATION,
    RATE,
    SAMPLE_TIME,
    TIME_CONSTANT,
    Terminated,
    number,
    parse_args,
    run_command,
    sigterm_as_interrupt,
)
from rtalloc.core.sqp_settings import (
    REALTIME_MAX_FUNCTION_EVALUATIONS,
    REALTIME_MAX_ITERATIONS,
    Engine,
)
from rtalloc.rt.realtime_sim import LOOPS
from rtalloc.sim.control import AntiWindup
from rtalloc.sim.methods import METHODS, SCENARIOS, SQPOptions

if TYPE_CHECKING:
    from rtalloc.rt.realtime import LoopStats
    from rtalloc.rt.realtime_sim import RealTimeRun
    from rtalloc.sim.metrics import RunMetrics
    from rtalloc.sim.trajectory import Trajectory


def add_sqp_options(p: argparse.ArgumentParser) -> None:
    """The SQP engine and problem options shared by allocate, simulate and run."""
    p.add_argument(
        "--engine",
        choices=[e.value for e in Engine],
        default=Engine.AUTO.value,
        help="engine: native (the SQP in C and, for simulate and campaign, the whole loop "
        "compiled; built at install), python (the readable reference), or auto (native where "
        "available; default)",
    )
    p.add_argument(
        "--yaw-preference",
        type=number(0.0, 1e3),
        default=0.0,
        help="relative weight pulling a free yaw back to the desired heading (0: paper)",
    )
    p.add_argument(
        "--rate-smoothing",
        type=number(0.0, 1e3),
        default=0.0,
        help="relative weight on the change from the previous reference (0: paper)",
    )


def sqp_options(args: argparse.Namespace) -> SQPOptions:
    return SQPOptions(args.engine, args.yaw_preference, args.rate_smoothing)


def _allocate(args: argparse.Namespace) -> int:
    params = QuadParams()
    bounds = AllocationBounds.paper(sample_time=args.sample_time)
    tau = np.array(args.tau, dtype=float)
    prev_deg = args.prev if args.prev is not None else [0.0, 0.0, 0.0, params.hover_thrust]
    prev = np.array([*np.deg2rad(prev_deg[:3]), prev_deg[3]])
    yaw = None if args.yaw is None else math.radians(args.yaw)
    fixed = 0.0 if yaw is None else yaw
    settings = SQPSettings(hessian=args.hessian)
    allocators: dict[str, AllocatorBase] = {
        "analytic": ClosedFormAllocator(params, fixed),
        "analytic-saturated": SaturatedClosedFormAllocator(params, bounds, fixed),
        "sqp": SQPAllocator(
            params,
            bounds,
            yaw=yaw,
            settings=settings,
            qp=args.qp,
            engine=args.engine,
            yaw_preference=args.yaw_preference,
            rate_smoothing=args.rate_smoothing,
        ),
    }
    chosen = allocators if args.method == "all" else {args.method: allocators[args.method]}
    print(f"tau = {tau.tolist()} m/s^2 (z up), zeta_prev = {prev_deg} (deg, deg, deg, N)")
    print(
        f"{'method':<20} {'phi':>8} {'theta':>8} {'psi':>8} {'U1 [N]':>8} "
        f"{'residual':>10} {'status':<18} {'its':>4} {'time [us]':>9}"
    )
    for name, alloc in chosen.items():
        try:
            r = alloc.allocate(tau, prev)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        phi, theta, psi = np.rad2deg(r.zeta[:3])
        print(
            f"{name:<20} {phi:8.3f} {theta:8.3f} {psi:8.3f} {r.zeta[3]:8.3f} "
            f"{r.residual:10.3e} {r.status.value:<18} {r.iterations:4d} "
            f"{r.solve_time * 1e6:9.0f}"
        )
    print(f"angles in degrees; bounds: Table II at a sample time of {bounds.sample_time} s")
    return 0


class ProgressBar:
    """A one-line progress bar on an interactive stderr; silent otherwise."""

    def __init__(self, enabled: bool | None = None, width: int = 30) -> None:
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.width = width

    def __call__(self, label: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        filled = self.width * done // max(total, 1)
        bar = "#" * filled + "." * (self.width - filled)
        end = "\n" if done >= total else ""
        sys.stderr.write(f"\r[{bar}] {100 * done // max(total, 1):3d}% {label:<20}{end}")
        sys.stderr.flush()


def fresh_directory(base: Path, stem: str) -> Path:
    """A new directory ``base/stem-YYYYmmdd-HHMMSS`` (suffixed ``-2``, ``-3``... if taken)."""
    name = f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    path = base / name
    n = 2
    while path.exists():
        path = base / f"{name}-{n}"
        n += 1
    return path


def summary_table(runs: dict) -> str:
    """One line per method: tracking, bounds, smoothness and cost."""
    w = max([20, *(len(m) for m in runs)])
    head = (
        f"{'method':<{w}} {'rms err':>8} {'max err':>8} {'land':>6} {'max ang':>19} "
        f"{'out/rate':>8} {'TV trans':>9} {'step th':>7} {'psi@bd':>6} {'yaw rv':>6} "
        f"{'alloc p50/p99':>14} {'its':>7} {'x RT':>6}"
    )
    lines = [head, "-" * len(head)]
    for m, r in runs.items():
        x: RunMetrics = r.metrics
        ang = "/".join(f"{a:.1f}" for a in x.max_abs_reference_angle_deg)
        tv = sum(x.transitions["total_variation_deg"][:2])
        at, it = x.allocation_time_us, x.sqp_iterations
        rt = math.nan if x.real_time_factor is None else x.real_time_factor
        lines.append(
            f"{m:<{w}} {x.rms_position_error_norm_m:8.3f} "
            f"{max(x.max_abs_position_error_m):8.3f} {x.landing_error_m:6.3f} "
            f"{ang:>19} {x.samples_outside_bounds:>3}/{x.samples_over_rate_limit:<4} "
            f"{tv:9.1f} {x.max_abs_reference_rate_deg_per_sample[1]:7.2f} "
            f"{x.time_at_yaw_bound_s:6.1f} {x.yaw_reversals:6d} "
            f"{at['p50']:6.0f}/{at['p99']:<7.0f} "
            f"{it['p50']:3.0f}/{int(it['max']):<3d} {rt:6.1f}"
        )
    lines.append(
        "errors in m (norm); max ang = max |phi_r|/|theta_r|/|psi_r| in deg; out/rate = samples "
        "outside Table II / over its rate limits; TV trans = total variation of phi_r + theta_r "
        "in the hover-straight transitions [deg]; step th = largest per-sample step of theta_r "
        "[deg]; psi@bd = time psi_r sits at a yaw bound [s]; yaw rv = reversals of psi_r's "
        "direction; alloc in us; its = SQP iterations p50/max; x RT = simulated seconds per wall "
        "second"
    )
    return "\n".join(lines)


def _simulate(args: argparse.Namespace) -> int:
    from rtalloc.sim.control import ControllerConfig
    from rtalloc.sim.plant import PlantConfig
    from rtalloc.sim.scenarios import run_scenarios
    from rtalloc.sim.simulation import SimulationConfig
    from rtalloc.sim.trajectory import load_waypoints

    try:
        trajectory = load_waypoints(args.waypoints) if args.waypoints else None
        config = SimulationConfig(
            control_period=1.0 / args.control_rate,
            attitude_period=1.0 / args.attitude_rate,
            plant=PlantConfig(
                physics_dt=1.0 / args.physics_rate, motor_time_constant=args.motor_lag
            ),
            controller=ControllerConfig(anti_windup=AntiWindup(args.anti_windup)),
        )
        settings = SQPSettings(hessian=args.hessian)
        bounds = AllocationBounds.paper().rescaled(config.control_period)
        if args.tilt_rate is not None:
            rate = bounds.rate.copy()
            rate[:2] = math.radians(args.tilt_rate) * config.control_period
            bounds = AllocationBounds(bounds.lower, bounds.upper, rate, bounds.sample_time)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else fresh_directory(Path.cwd(), "rtalloc-sim")
    progress = ProgressBar(None if not args.quiet else False)
    try:
        runs = run_scenarios(
            args.scenario,
            out,
            bounds=bounds,
            trajectory=trajectory,
            config=config,
            settings=settings,
            qp=args.qp,
            duration=args.duration,
            figures=not args.no_figures,
            progress=progress,
            options=sqp_options(args),
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary_table(runs))
    engines = sorted({r.engine for r in runs.values()} - {"closed-form"})
    loops = sorted({r.log.loop for r in runs.values()})
    print(f"loop: {', '.join(loops)}" + (f"; SQP engine: {', '.join(engines)}" if engines else ""))
    print(
        f"outputs in {out}/ (<method>.npz, metrics.json"
        + ("" if args.no_figures else ", fig*.png")
        + ")"
    )
    return 0


def _live_line(stats: LoopStats) -> None:
    import numpy as np

    lat = np.percentile(stats.lateness, 99) * 1e6 if stats.lateness.size else float("nan")
    comp = np.percentile(stats.compute, 99) * 1e6 if stats.compute.size else float("nan")
    sys.stderr.write(
        f"\r{stats.steps:8d} steps  missed {stats.missed:5d}  skipped {stats.skipped:5d}  "
        f"last 1 s: lateness p99 {lat:7.1f} us  compute p99 {comp:7.1f} us   "
    )
    sys.stderr.flush()


def _fly_realtime(
    args: argparse.Namespace, method: str, out: Path, trajectory: Trajectory | None, live: bool
) -> RealTimeRun:
    """``rtalloc run``'s flight, as its options say."""
    from rtalloc.rt.realtime_sim import run_realtime

    return run_realtime(
        method,
        args.rate,
        args.duration,
        out,
        trajectory=trajectory,
        realtime_priority=args.rt_priority,
        cpu=args.cpu,
        figures=not args.no_figures,
        on_tick=_live_line if live else None,
        options=sqp_options(args),
        time_scale=args.time_scale,
        loop=args.loop,
        memory_lock=args.lock_memory,
    )


def _run(args: argparse.Namespace) -> int:
    from rtalloc.rt.realtime_sim import LoopChoiceError
    from rtalloc.sim.trajectory import load_waypoints

    method = args.method or next(m for m in SCENARIOS[args.scenario] if m.startswith("sqp"))
    try:
        trajectory = load_waypoints(args.waypoints) if args.waypoints else None
        if not (args.rate > 0 and args.duration > 0):
            raise ValueError("--rate and --duration must be > 0")
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else fresh_directory(Path.cwd(), "rtalloc-run")
    live = sys.stderr.isatty() and not args.quiet
    pace = "in real time" if args.time_scale == 1.0 else f"{args.time_scale:g}x real time"
    print(
        f"flying {method} {pace} at {args.rate:g} Hz for {args.duration:g} s "
        "(Ctrl-C or SIGTERM stops and still writes the outputs)"
    )
    try:
        run = _fly_realtime(args, method, out, trajectory, live)
    except LoopChoiceError as exc:  # --loop native-* for a method the compiled loop cannot fly
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if live:
        sys.stderr.write("\n")
    s = run.stats.summary()
    lat, comp = s["lateness_us"], s["compute_us"]
    print(
        f"{s['steps']} steps in {s['wall_time_s']:.1f} s"
        + (" (interrupted)" if s["interrupted"] else "")
        + f"; missed {s['missed']} ({100 * s['miss_rate']:.3f} %), skipped {s['skipped']}\n"
        f"lateness p50/p99/max {lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.1f} us; "
        f"compute p50/p99/max {comp['p50']:.1f} / {comp['p99']:.1f} / {comp['max']:.1f} us\n"
        f"scheduler {s['realtime']['scheduler']}, affinity {s['realtime']['affinity']}, "
        f"allocator engine {run.engine}, loop {run.log.loop}"
        + (f"; {s['starved']} ticks starved of their reference" if s["starved"] else "")
    )
    print(summary_table({method: run}))
    if run.lost_rows:
        print(f"warning: {run.lost_rows} log rows could not be written ({run.log_errors} errors)")
    print(
        f"outputs in {out}/ ({method}.npz, metrics.json, loop.json"
        + ("" if args.no_figures else ", fig*.png")
        + ")"
    )
    return 0


def _campaign(args: argparse.Namespace) -> int:
    from rtalloc.campaign import SpecError, load_spec
    from rtalloc.campaign.runner import run_campaign

    try:
        spec = load_spec(args.spec)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    flights = spec.cases * len(spec.methods)
    where = args.scheduler or f"an embedded LocalCluster ({args.workers or 'one per core'} workers)"
    print(
        f"campaign: {spec.cases} cases x {len(spec.methods)} methods = {flights} flights on {where}"
    )
    try:
        summary = run_campaign(
            spec, out, scheduler=args.scheduler, workers=args.workers,
            progress=None if not args.quiet else False,
        )  # fmt: skip
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for m, s in summary["methods"].items():
        rms = s.get("rms_error_m", {})
        print(
            f"  {m:<20} flights {s['flights']:5d}  failed {s['failed']:3d}  crashed "
            f"{s['crashed']:3d}  rms median {rms.get('median', math.nan):.3f} m, p90 "
            f"{rms.get('p90', math.nan):.3f} m"
        )
    for pair, c in summary["paired"].items():
        if c.get("cases"):
            for label, what in (("rms", "RMS"), ("max", "largest")):
                w = c[f"{label}_a_better"]
                lo, hi = w["ci95"]
                dlo, dhi = c[f"median_{label}_difference_ci95_m"]
                print(
                    f"  {pair}: first lower {what} error in {100 * w['fraction']:.1f} % of "
                    f"{c['cases']} cases (Wilson 95 % {100 * lo:.1f}-{100 * hi:.1f} %); median "
                    f"difference {1e3 * c[f'median_{label}_difference_m']:+.2f} mm "
                    f"(95 % {1e3 * dlo:+.2f} .. {1e3 * dhi:+.2f})"
                )
    t = summary["timing"]
    print(
        f"{summary['flights']}/{summary['planned']} flights in {out}/ (flights.parquet, "
        f"summary.json, fig_campaign_*.png); {t['flights_per_second']:.2f} flights/s"
    )
    if summary.get("interrupted"):
        print("interrupted: finished flights kept; run the same command again to resume")
        return 130
    return 0


def _codegen_settings(args: argparse.Namespace) -> SQPSettings | None:
    """The baked settings: Table I (None: codegen's default for the precision) or the real-time
    limits, with the float tolerances for --float."""
    from rtalloc.embedded.codegen import float_settings, reference_settings

    limits: dict[str, float] = {}
    if args.realtime:
        limits |= {
            "max_iterations": REALTIME_MAX_ITERATIONS,
            "max_function_evaluations": REALTIME_MAX_FUNCTION_EVALUATIONS,
        }
    if args.max_iterations is not None:
        limits["max_iterations"] = args.max_iterations
    if args.max_evaluations is not None:
        limits["max_function_evaluations"] = args.max_evaluations
    if args.float and (limits or args.target != "host"):
        return float_settings(**limits)
    return reference_settings(**limits) if limits else None


def _codegen_target(args: argparse.Namespace) -> int:
    """Cross-compile for a Cortex-M, replay 500 samples of a saturating circle under QEMU."""
    from rtalloc.embedded import cortexm

    yaw = None if args.yaw is None else math.radians(args.yaw)
    if args.float and yaw is None:
        yaw = 0.0  # float cannot pin free yaw's flat valley to Python's choice: compare fixed
    bounds = AllocationBounds.paper(sample_time=args.sample_time)
    settings = _codegen_settings(args) or SQPSettings()
    py = SQPAllocator(QuadParams(), bounds, yaw=yaw, settings=settings, engine="python")
    t = np.arange(500) * args.sample_time
    taus = np.column_stack([-4.3 * np.cos(1.2 * t), -4.3 * np.sin(1.2 * t), np.sin(0.5 * t)])
    prev, prevs, zetas = py.hover_zeta(), [], []
    for tau in taus:
        prevs.append(prev)
        prev = py.allocate(tau, prev).zeta
        zetas.append(prev)
    tol = 1e-3 if args.float else 1e-6
    try:
        built = cortexm.build(
            args.out, args.target, taus, prevs, zetas, tol, bounds=bounds, yaw=yaw,
            settings=settings, single_precision=args.float,
        )  # fmt: skip
        fp = built.footprint
        print(
            f"{args.target} ({'float' if args.float else 'double'}): {built.elf}\n"
            f"  allocator flash {fp['flash_bytes']} B, static RAM {fp['static_ram_bytes']} B"
        )
        run = cortexm.run(built)
    except (OSError, RuntimeError, ValueError, subprocess.TimeoutExpired) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    mean_us, max_us = run.microseconds(built.target.clock_mhz)
    print(
        f"  QEMU {built.target.machine}: {run.rows} samples, max |zeta - Python| "
        f"{run.max_abs_diff:.1e} (tolerance {tol:g}), {run.mismatches} mismatches; stack "
        f"{run.stack_bytes} B\n"
        f"  instructions per allocation: mean {run.instructions_mean}, max "
        f"{run.instructions_max} (~{mean_us:.0f} / {max_us:.0f} us at "
        f"{built.target.clock_mhz:g} MHz, one cycle per instruction)"
    )
    return 0 if run.mismatches == 0 else 1


def _codegen(args: argparse.Namespace) -> int:
    from rtalloc.embedded.codegen import generate, record_replay, reference_settings

    if args.target != "host":
        return _codegen_target(args)
    yaw = None if args.yaw is None else math.radians(args.yaw)
    bounds = AllocationBounds.paper(sample_time=args.sample_time)
    out = Path(args.out)
    settings = _codegen_settings(args)
    try:
        result = generate(
            out,
            bounds=bounds,
            yaw=yaw,
            settings=settings,
            single_precision=args.float,
            c_library=args.c,
        )
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    fp = result.footprint
    print(f"generated and built in {out}/")
    print(f"  QP back end: {result.shared_library} (SQPAllocator(..., qp='osqp-codegen:{out}'))")
    if args.c:
        print(
            f"  C library: {result.static_library} (header {out}/rtalloc_embedded.h, "
            f"parameters {out}/rtalloc_params.h)"
        )
        print(
            f"  static RAM {fp['static_ram_bytes']} B (data {fp['data_bytes']} + bss "
            f"{fp['bss_bytes']}), code {fp['text_bytes']} B"
        )
        if not args.float:
            # Replay a smooth sequence through Python and C and compare.
            params = QuadParams()
            py = SQPAllocator(
                params, bounds, yaw=yaw, settings=settings or reference_settings(), engine="python"
            )
            t = np.arange(500) * args.sample_time
            taus = np.column_stack([3 * np.sin(0.8 * t), 2.5 * np.cos(0.6 * t), np.sin(1.1 * t)])
            csv = out / "replay.csv"
            record_replay(csv, py, taus)
            assert result.replay is not None
            proc = subprocess.run([str(result.replay), str(csv)], capture_output=True, text=True)
            print(f"  replay of 500 Python samples: {proc.stdout.strip()}")
            if proc.returncode != 0:
                return 1
    return 0


def _pil(args: argparse.Namespace) -> int:
    """The paper flight and a disturbed one with every allocation on the target under QEMU."""
    from rtalloc.embedded.pil import compare_flights

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        result = compare_flights(out, args.target, args.duration)
    except (OSError, RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    (out / "pil.json").write_text(json.dumps(result, indent=2))
    print(f"processor in the loop: {args.target} (float build under QEMU) vs the host's double "
          "C engine, fixed-yaw SQP")  # fmt: skip
    for name in ("paper", "disturbed"):
        r = result[name]
        print(
            f"  {name:9s} {r['samples']} allocations: RMS error {r['rms_error_target_m']:.4f} m "
            f"(host {r['rms_error_host_m']:.4f}), max {r['max_error_target_m']:.3f} m (host "
            f"{r['max_error_host_m']:.3f}); largest position difference "
            f"{r['max_position_difference_m']:.2e} m, reference difference "
            f"{r['max_reference_difference']:.2e}; instructions mean "
            f"{r['instructions_mean']:.0f}, p99 {r['instructions_p99']:.0f}, max "
            f"{r['instructions_max']:.0f}; statuses {r['statuses']}"
        )
    print(f"  {out}/pil.json")
    return 0 if all(result[n]["nonfinite_references"] == 0 for n in ("paper", "disturbed")) else 1


#: The sub-command registry of the parser (one ``_add_<command>`` function each).
_Commands = argparse._SubParsersAction  # the type argparse gives ``add_subparsers``


def _add_allocate(sub: _Commands) -> None:
    """``rtalloc allocate``."""
    a = sub.add_parser(
        "allocate",
        help="allocate one desired acceleration and print the references",
        description="Solve one allocation tau -> [phi, theta, psi, U1] and print each method's "
        "answer, residual ||tau - B(zeta)|| and status.",
    )
    a.add_argument(
        "--tau",
        type=ACCELERATION,
        nargs=3,
        required=True,
        metavar=("AX", "AY", "AZ"),
        help="desired world acceleration [m/s^2], z up",
    )
    a.add_argument(
        "--prev",
        type=number(-1e6, 1e6),
        nargs=4,
        metavar=("PHI", "THETA", "PSI", "U1"),
        help="previous reference, degrees and N (default: level hover)",
    )
    a.add_argument(
        "--yaw",
        type=ANGLE_DEG,
        default=None,
        help="fixed yaw [deg] (scenario 1); default: free yaw within bounds",
    )
    a.add_argument(
        "--method", choices=["all", "analytic", "analytic-saturated", "sqp"], default="all"
    )
    a.add_argument("--hessian", choices=["exact", "bfgs", "gauss-newton"], default="exact")
    a.add_argument("--qp", default="osqp", help="QP back end: osqp or qpsolvers:<name>")
    add_sqp_options(a)
    a.add_argument(
        "--sample-time",
        type=SAMPLE_TIME,
        default=0.01,
        help="control period [s] the per-sample rate limits refer to",
    )
    a.set_defaults(func=_allocate)


def _add_simulate(sub: _Commands) -> None:
    """``rtalloc simulate``."""
    s = sub.add_parser(
        "simulate",
        help="fly the paper's scenarios on the internal plant (the default command)",
        description="Fly the closed loop (position PID, allocator, attitude PID, 6-DOF plant) on "
        "the paper's trajectory or your waypoints, and write <method>.npz, metrics.json and "
        "Figs 3-9 to --out.",
    )
    s.add_argument("--scenario", choices=[*SCENARIOS, "all"], default="all")
    s.add_argument("--out", default=None, help="output folder (default: a fresh ./rtalloc-sim-*)")
    s.add_argument(
        "--waypoints", default=None, help="TOML or CSV waypoint file instead of the paper path"
    )
    s.add_argument("--duration", type=DURATION, default=None, help="simulated time [s]")
    s.add_argument("--control-rate", type=RATE, default=100.0, help="position/allocation rate [Hz]")
    s.add_argument("--attitude-rate", type=RATE, default=500.0, help="attitude loop rate [Hz]")
    s.add_argument("--physics-rate", type=RATE, default=1000.0, help="RK4 rate [Hz]")
    s.add_argument(
        "--motor-lag", type=TIME_CONSTANT, default=0.0, help="motor time constant [s] (0: none)"
    )
    s.add_argument("--hessian", choices=["exact", "bfgs", "gauss-newton"], default="exact")
    s.add_argument(
        "--tilt-rate",
        type=number(1.0, 1e4),
        default=None,
        help="roll and pitch rate bound [deg/s] instead of Table II's 8.5 deg per sample "
        "(850 deg/s at 100 Hz)",
    )
    s.add_argument(
        "--anti-windup",
        choices=[a.value for a in AntiWindup],
        default=AntiWindup.CONDITIONAL.value,
        help="position loop: conditional integration (the paper's controller, default) or "
        "back-calculation from what the allocator achieved",
    )
    s.add_argument("--qp", default="osqp", help="QP back end: osqp or qpsolvers:<name>")
    add_sqp_options(s)
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_simulate)


def _add_run(sub: _Commands) -> None:
    """``rtalloc run``."""
    r = sub.add_parser(
        "run",
        help="fly the closed loop in real time against the internal plant",
        description="Run the position loop and allocator at a fixed rate against the wall clock "
        "(absolute deadlines, sleep-then-spin, skip-ahead on overruns), the plant advanced inside "
        "the loop; live loop statistics; writes the simulate outputs plus loop.json.",
    )
    r.add_argument("--rate", type=number(1.0, 1e5), default=500.0, help="control loop rate [Hz]")
    r.add_argument(
        "--duration",
        type=number(0.0, 86400.0, lo_open=True),
        default=60.0,
        help="flight time [s] (at most a day; wall time unless --time-scale)",
    )
    r.add_argument(
        "--time-scale",
        type=number(0.0, 1000.0, lo_open=True),
        default=1.0,
        help="fly this many seconds of flight per second of wall time (soak tests; deadlines "
        "and loop statistics stay in wall time)",
    )
    r.add_argument(
        "--scenario",
        choices=list(SCENARIOS),
        default="bounded-yaw",
        help="which SQP allocator flies (sqp-fixed-yaw or sqp-bounded-yaw)",
    )
    r.add_argument(
        "--method",
        choices=list(METHODS),
        default=None,
        help="any method instead (overrides --scenario)",
    )
    r.add_argument("--out", default=None, help="output folder (default: a fresh ./rtalloc-run-*)")
    r.add_argument("--waypoints", default=None, help="TOML or CSV waypoint file")
    r.add_argument(
        "--rt-priority",
        type=number(1, 99, integer=True),
        default=None,
        help="request SCHED_FIFO at this priority (warns if refused)",
    )
    r.add_argument(
        "--cpu",
        type=number(0, 4095, integer=True),
        default=None,
        help="pin to this CPU (warns if refused)",
    )
    r.add_argument(
        "--lock-memory",
        action="store_true",
        help="lock the process's memory (mlockall) so no page fault stalls a tick (warns if "
        "refused)",
    )
    r.add_argument(
        "--loop",
        choices=["auto", *LOOPS],
        default="auto",
        help="what ticks: the loop in a native thread (auto, wherever the compiled loop flies "
        "the method), the Python loop calling the compiled step, or the Python loop and step",
    )
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("--quiet", action="store_true", help="no live statistics")
    add_sqp_options(r)
    r.set_defaults(func=_run)


def _add_campaign(sub: _Commands) -> None:
    """``rtalloc campaign``."""
    c = sub.add_parser(
        "campaign",
        help="fly many flights under wind, model error and noise on Dask",
        description="Sample the spec's paired cases, fly every method on each on a Dask cluster "
        "(embedded LocalCluster by default), and write flights.parquet, summary.json and "
        "figures to --out. Re-running the same command resumes; Ctrl-C or SIGTERM keeps "
        "finished flights.",
    )
    c.add_argument("spec", help="campaign spec (TOML, see rtalloc.campaign.spec)")
    c.add_argument("--out", required=True, help="output folder (resumed if it holds this spec)")
    c.add_argument("--scheduler", default=None, help="tcp://HOST:8786 of a running Dask scheduler")
    c.add_argument(
        "--workers", type=number(1, 1024, integer=True), default=None,
        help="workers of the embedded cluster (default: one per core)",
    )  # fmt: skip
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_campaign)


def _add_codegen(sub: _Commands) -> None:
    """``rtalloc codegen``."""
    g = sub.add_parser(
        "codegen",
        help="generate and build the embedded allocator (OSQP codegen + C SQP)",
        description="Generate OSQP's embedded workspace for the 4-variable QP step and build it "
        "(the 'osqp-codegen' QP back end); with --c also the standalone C allocator "
        "(rtalloc_allocate), its CMake build and the replay test harness.",
    )
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--c", action="store_true", help="also the standalone C allocator")
    g.add_argument("--yaw", type=ANGLE_DEG, default=None, help="fixed yaw [deg]; default free")
    g.add_argument(
        "--sample-time", type=SAMPLE_TIME, default=0.01, help="period of the rate limits [s]"
    )
    g.add_argument("--float", action="store_true", help="single precision")
    g.add_argument(
        "--realtime",
        action="store_true",
        help="bake the real-time limits (10 iterations, 30 evaluations of B) "
        "instead of Table I's (400, 100)",
    )
    g.add_argument(
        "--max-iterations",
        type=number(1, 1000, integer=True),
        default=None,
        help="bake this iteration cap (the worst case: docs/guides/firmware.md 'Worst case on "
        "the target'; 5 with --max-evaluations 12 keeps a Cortex-M4F at 168 MHz under 100 us "
        "and converges 99.9 %% of allocations)",
    )
    g.add_argument(
        "--max-evaluations",
        type=number(1, 5000, integer=True),
        default=None,
        help="bake this cap on evaluations of B per allocation",
    )
    g.add_argument(
        "--target",
        choices=["host", "cortex-m4f", "cortex-m7"],
        default="host",
        help="host: build with CMake here; cortex-m4f / cortex-m7: cross-compile the C allocator "
        "with a replay harness (arm-none-eabi-gcc) and run it on QEMU's MPS2 board",
    )
    g.set_defaults(func=_codegen)


def _add_pil(sub: _Commands) -> None:
    """``rtalloc pil``."""
    p = sub.add_parser(
        "pil",
        help="processor in the loop: every allocation on a Cortex-M under QEMU",
        description="Fly the paper flight and a disturbed one twice with the fixed-yaw SQP: "
        "every allocation executed by the float build on the target (QEMU's MPS2 board, one "
        "UART exchange per allocation) and by the host's double C engine; report the tracking "
        "difference and the instructions per allocation (pil.json in --out).",
    )
    p.add_argument("--target", choices=["cortex-m4f", "cortex-m7"], default="cortex-m4f")
    p.add_argument("--out", required=True, help="output folder (builds and pil.json)")
    p.add_argument("--duration", type=DURATION, default=None, help="flight time [s] (100)")
    p.set_defaults(func=_pil)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="rtalloc",
        description="Real-time control allocation for quadrotors: reference attitude and thrust "
        "from desired accelerations, by closed form (eqs 22-24) or SQP with OSQP subproblems "
        "under the bounds of Table II.",
        epilog="Exit status: 0 done; 2 bad input or an environment problem (one line on stderr); "
        "130 stopped by Ctrl-C, 143 by SIGTERM, finished work kept (a campaign's flights; "
        "'run' writes its outputs and exits 0).",
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_allocate(sub)
    _add_simulate(sub)
    _add_run(sub)
    _add_campaign(sub)
    _add_codegen(sub)
    _add_pil(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        argv = ["simulate"]  # the main job: everything with defaults
    args = parse_args(build_parser(), argv)
    if isinstance(args, int):
        return args
    # SIGTERM (a service manager's stop, ``kill``) stops as Ctrl-C does, with Ctrl-C's exit
    # status but 143 for 130: a campaign keeps its flights, ``rtalloc run`` writes its outputs.
    try:
        with sigterm_as_interrupt() as term:
            status = run_command(args.func, args)
    except Terminated:  # in the few instructions between the command's return and ``done``
        return 143
    return 143 if term.arrived and status == 130 else status


if __name__ == "__main__":
    sys.exit(main())

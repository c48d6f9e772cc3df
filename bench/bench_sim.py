"""Closed-loop simulation speed: wall time of each scenario and simulated seconds per wall second.

Flies the paper trajectory (100 s) with each method of ``rtalloc simulate`` (no figures), in
the compiled loop (``engine="native"``: the whole loop and the SQP in C) and in the Python loop
(``engine="python"``, the SQP on its native engine too, so the rows differ only in the loop),
nominal and with every disturbance of ``examples/campaign_quick.toml`` on (case 0), and splits
the wall time into allocation (the allocators' own ``solve_time``) and the rest (plant, PID
loops, trajectory, wind, logging). Runs alternate between the loops; the best of ``--repeat``
is reported with the ratio in the same run. Target: the whole bounded-yaw scenario at least 20x
faster than real time. Prints markdown tables and writes ``bench/results/sim.json``.

    python bench/bench_sim.py [--repeat N] [--duration S]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from machine_info import machine

from rtalloc import AllocationBounds, QuadParams
from rtalloc.campaign.spec import disturbances_of, load_spec
from rtalloc.sim.disturbances import Disturbances
from rtalloc.sim.methods import SQPOptions
from rtalloc.sim.scenarios import METHODS, SCENARIOS, make_allocator
from rtalloc.sim.simulation import SimulationConfig, simulate
from rtalloc.sim.trajectory import paper_trajectory

RESULTS = Path(__file__).resolve().parent / "results"
TARGET = 20.0


def quick_disturbances(params: QuadParams, duration: float) -> Disturbances:
    """Case 0 of the quick campaign: the disturbances its flights see."""
    spec = load_spec(Path(__file__).resolve().parents[1] / "examples" / "campaign_quick.toml")
    return disturbances_of(spec.case(0), params, duration, spec.sensors)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per method (best and p50)")
    ap.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    args = ap.parse_args(argv)
    params, config = QuadParams(), SimulationConfig()
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    traj = paper_trajectory()
    sim_time = traj.duration if args.duration is None else args.duration
    dist = quick_disturbances(params, sim_time)
    rows = []
    for air, disturbances in (("nominal", None), ("disturbed", dist)):
        for method in METHODS:
            walls: dict[str, list[float]] = {"native": [], "python": []}
            alloc: dict[str, list[float]] = {"native": [], "python": []}
            for _ in range(args.repeat):
                for loop in ("native", "python"):  # alternated: the machine's drift hits both
                    opts = SQPOptions(engine="native")
                    allocator = make_allocator(method, params, bounds, options=opts)
                    t0 = time.perf_counter()
                    log = simulate(allocator, traj, params, config, args.duration, method,
                                   disturbances=disturbances, engine=loop)  # fmt: skip
                    walls[loop].append(time.perf_counter() - t0)
                    alloc[loop].append(float(np.sum(log["solve_time"])))
                    assert log.loop == loop
            for loop in ("native", "python"):
                best = int(np.argmin(walls[loop]))
                rows.append(
                    {
                        "air": air,
                        "method": method,
                        "loop": loop,
                        "wall_s": walls[loop][best],
                        "wall_p50_s": float(np.median(walls[loop])),
                        "wall_all_s": walls[loop],
                        "allocation_s": alloc[loop][best],
                        "other_s": walls[loop][best] - alloc[loop][best],
                        "real_time_factor": sim_time / walls[loop][best],
                    }
                )
    scen = {
        f"{name} ({air}, {loop})": {
            "wall_s": (w := sum(r["wall_s"] for r in rows if sel(r, ms, air, loop))),
            "real_time_factor": sim_time * len(ms) / w,
        }
        for name, ms in SCENARIOS.items()
        for air in ("nominal", "disturbed")
        for loop in ("native", "python")
    }
    out = {
        "machine": machine(),
        "simulated_s": sim_time,
        "control_period_s": config.control_period,
        "attitude_period_s": config.attitude_period,
        "physics_dt_s": config.plant.physics_dt,
        "methods": rows,
        "scenarios": scen,
        "target_real_time_factor": TARGET,
    }
    print(f"machine: {out['machine']}")
    print(f"paper trajectory, {sim_time:g} s simulated; control 100 Hz, attitude 500 Hz, RK4 1 kHz")
    print(f"best and p50 of {args.repeat} runs, the loops alternated\n")
    print(
        "| air | method | loop | wall best / p50 [s] | allocation [s] | rest [s] "
        "| x real time (p50) | speed-up (p50) |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        py = next(q for q in rows if sel(q, [r["method"]], r["air"], "python"))
        print(
            f"| {r['air']} | {r['method']} | {r['loop']} | {r['wall_s']:.3f} / "
            f"{r['wall_p50_s']:.3f} | {r['allocation_s']:.3f} | {r['other_s']:.3f} | "
            f"{sim_time / r['wall_p50_s']:.0f} | {py['wall_p50_s'] / r['wall_p50_s']:.1f}x |"
        )
    print("\n| scenario (air, loop) | wall [s] | x real time per flight |")
    print("|---|---:|---:|")
    for name, sc in scen.items():
        print(f"| {name} | {sc['wall_s']:.3f} | {sc['real_time_factor']:.0f} |")
    ok = scen["bounded-yaw (nominal, native)"]["real_time_factor"] >= TARGET
    print(f"\nbounded-yaw target >= {TARGET:g}x real time: {'met' if ok else 'NOT met'}")
    out["issue19_targets"] = issue19_targets(rows, sim_time)
    for line, met in out["issue19_targets"].items():
        print(f"{line}: {'met' if met else 'NOT met'}")
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "sim.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")
    return 0


def issue19_targets(rows: list[dict], sim_time: float) -> dict[str, bool]:
    """Issue 19's targets on the nominal flight, judged on the p50 of the compiled loop."""
    targets = {}
    for r in rows:
        if r["air"] != "nominal" or r["loop"] != "native":
            continue
        factor = sim_time / r["wall_p50_s"]
        py = next(q for q in rows if sel(q, [r["method"]], "nominal", "python"))
        if r["method"].startswith("sqp"):
            targets[f"{r['method']} >= 2000x real time ({factor:.0f}x)"] = factor >= 2000.0
            ratio = py["wall_p50_s"] / r["wall_p50_s"]
            targets[f"{r['method']} >= 40x the Python loop ({ratio:.0f}x)"] = ratio >= 40.0
        elif r["method"] == "analytic-saturated":
            targets[f"{r['method']} >= 5000x real time ({factor:.0f}x)"] = factor >= 5000.0
    return targets


def sel(r: dict, methods: list[str] | tuple[str, ...], air: str, loop: str) -> bool:
    return r["method"] in methods and r["air"] == air and r["loop"] == loop


if __name__ == "__main__":
    sys.exit(main())

"""Closed-loop simulation speed: wall time of each scenario and simulated seconds per wall second.

Flies the paper trajectory (100 s) with each method of ``rtalloc simulate`` (no figures) and
splits the wall time into allocation (the allocators' own ``solve_time``) and the rest (plant,
PID loops, trajectory, logging). Target: the whole bounded-yaw scenario at least 20x faster
than real time. Prints a markdown table and writes ``bench/results/sim.json``.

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
from rtalloc.sim.scenarios import METHODS, SCENARIOS, make_allocator
from rtalloc.sim.simulation import SimulationConfig, simulate
from rtalloc.sim.trajectory import paper_trajectory

RESULTS = Path(__file__).resolve().parent / "results"
TARGET = 20.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per method (best is reported)")
    ap.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    args = ap.parse_args(argv)
    params, config = QuadParams(), SimulationConfig()
    bounds = AllocationBounds.paper().rescaled(config.control_period)
    traj = paper_trajectory()
    sim_time = traj.duration if args.duration is None else args.duration
    rows = []
    for method in METHODS:
        walls, alloc = [], []
        for _ in range(args.repeat):
            allocator = make_allocator(method, params, bounds)
            t0 = time.perf_counter()
            log = simulate(allocator, traj, params, config, args.duration, method)
            walls.append(time.perf_counter() - t0)
            alloc.append(float(np.sum(log["solve_time"])))
        best = int(np.argmin(walls))
        rows.append(
            {
                "method": method,
                "wall_s": walls[best],
                "wall_all_s": walls,
                "allocation_s": alloc[best],
                "other_s": walls[best] - alloc[best],
                "real_time_factor": sim_time / walls[best],
            }
        )
    scen = {
        name: {
            "wall_s": sum(r["wall_s"] for r in rows if r["method"] in ms),
            "real_time_factor": sim_time / sum(r["wall_s"] for r in rows if r["method"] in ms),
        }
        for name, ms in SCENARIOS.items()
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
    print(f"best of {args.repeat} runs\n")
    print("| method | wall [s] | allocation [s] | plant + control [s] | x real time |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['method']} | {r['wall_s']:.2f} | {r['allocation_s']:.2f} | "
            f"{r['other_s']:.2f} | {r['real_time_factor']:.1f} |"
        )
    print("\n| scenario | wall [s] | x real time |")
    print("|---|---|---|")
    for name, s in scen.items():
        print(f"| {name} | {s['wall_s']:.2f} | {s['real_time_factor']:.1f} |")
    ok = scen["bounded-yaw"]["real_time_factor"] >= TARGET
    print(f"\nbounded-yaw target >= {TARGET:g}x real time: {'met' if ok else 'NOT met'}")
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "sim.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Campaign cost: Dask's overhead per flight against plain in-process flights, the scaling from
one to two local workers, and flights per second per core with each SQP engine.

* ``overhead``: the same flights (a disturbed 20 s stretch of the paper flight, two methods)
  flown one after the other in this process with :func:`rtalloc.campaign.runner.fly`, then as
  campaigns of N and 2N cases on a one-worker embedded cluster: the difference of the two
  campaigns' wall times over the N extra cases is the campaign's cost per flight, without what
  is paid once per campaign (cluster start-up, the worker importing rtalloc, the summary).
* ``scaling``: the campaign's marginal flights per second (the same N-to-2N difference) with 1
  and 2 workers (figures off).
* ``engines``: the full 100 s paper flight with disturbances, in-process, per engine.

    python bench/bench_campaign.py [--cases N]

Prints a table and writes ``bench/results/campaign.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from machine_info import machine

from rtalloc.campaign import parse_spec
from rtalloc.campaign.runner import embedded_cluster, fly, plan, run_campaign

RESULTS = Path(__file__).resolve().parent / "results"
SPEC = {
    "campaign": {"cases": 8, "seed": 2, "duration": 20.0,
                 "methods": ["analytic-saturated", "sqp-bounded-yaw"]},
    "wind": {"mean": [0.0, 3.0], "turbulence": "light", "gust": [0.0, 2.0]},
    "model_error": {"mass": 0.1, "inertia": 0.1},
    "sensors": {"position_noise": 0.02, "attitude_noise": 0.003},
}  # fmt: skip


def cluster_startup() -> float:
    from distributed import Client

    t0 = time.perf_counter()
    cluster = embedded_cluster(1)  # the campaign's own cluster, with its worker settings
    client = Client(cluster)
    client.close()
    cluster.close()
    return time.perf_counter() - t0


def _noop(x: int) -> int:
    return x


def task_overhead(n: int = 300) -> float:
    """Seconds per Dask task round trip for a no-op on one warm worker (submit to result)."""
    from distributed import Client

    with embedded_cluster(1) as cluster, Client(cluster) as client:
        client.gather(client.map(_noop, range(20), pure=False))  # warm
        t0 = time.perf_counter()
        for fut in client.map(_noop, range(n), pure=False):
            fut.result()
        return (time.perf_counter() - t0) / n


def campaign_time(spec, workers: int) -> tuple[float, int]:
    out = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        summary = run_campaign(spec, out, workers=workers, progress=False, figures=False)
        return time.perf_counter() - t0, summary["flights"]
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)  # the compiled loop: 20 s flights are 15 ms
    ap.add_argument("--repeat", type=int, default=3, help="interleaved repetitions (median)")
    args = ap.parse_args(argv)
    doc = {**SPEC, "campaign": {**SPEC["campaign"], "cases": args.cases}}
    spec = parse_spec(doc)
    flights = plan(spec)
    startup = cluster_startup()
    per_task = task_overhead()
    from rtalloc.campaign.runner import auto_batch

    batch = auto_batch(spec, 1)
    double = replace(spec, cases=2 * spec.cases)
    # Interleaved repetitions: this machine's speed drifts by tens of percent within minutes, so
    # each repetition compares measurements taken next to each other, and the median is kept.
    reps = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        for case, method in flights:
            fly(spec, case, method)
        plain = (time.perf_counter() - t0) / len(flights)
        one, n1 = campaign_time(spec, 1)
        one_double, n1d = campaign_time(double, 1)
        two, n2 = campaign_time(spec, 2)
        two_double, n2d = campaign_time(double, 2)
        marginal = (one_double - one) / (n1d - n1)
        marginal_two = (two_double - two) / (n2d - n2)
        fixed = one - n1 * marginal
        reps.append(
            {
                "plain_s_per_flight": plain,
                "campaign_marginal_s_per_flight": marginal,
                "fixed_cost_per_campaign_s": fixed,
                "overhead_fraction": marginal / plain - 1.0,
                # Marginal throughput: flights per second beyond the once-per-campaign costs.
                "throughput_ratio_2_vs_1": marginal / marginal_two,
            }
        )
    med = {k: float(np.median([r[k] for r in reps])) for k in reps[0]}
    per_flight_plain = med["plain_s_per_flight"]
    per_flight_campaign = med["campaign_marginal_s_per_flight"]
    fixed = med["fixed_cost_per_campaign_s"]
    overhead = med["overhead_fraction"]
    scaling = med["throughput_ratio_2_vs_1"]
    engines = {}
    paper = replace(spec, duration=None, cases=1)
    case = paper.case(0)
    for engine in ("native", "python"):
        s = replace(paper, engine=engine)
        t0 = time.perf_counter()
        row = fly(s, case, "sqp-bounded-yaw")
        dt = time.perf_counter() - t0
        engines[engine] = {"seconds_per_flight": dt, "flights_per_second_per_core": 1.0 / dt,
                           "engine_used": row["engine"], "error": row["error"]}  # fmt: skip
    out = {
        "machine": machine(),
        "flights": len(flights),
        "plain_s_per_flight": per_flight_plain,
        "campaign_1_worker_s_per_flight": per_flight_campaign,
        "marginal_vs_plain_fraction": overhead,
        "dask_task_round_trip_s": per_task,
        "flights_per_task": batch,
        "dask_overhead_fraction_per_flight": per_task / (batch * per_flight_plain),
        "cluster_startup_s": startup,
        "fixed_cost_per_campaign_s": fixed,
        "repetitions": reps,
        "throughput_ratio_2_vs_1": scaling,
        "paper_flight_100s": engines,
    }
    print(
        f"{machine()}; {len(flights)} flights of 20 s (2 methods, disturbed); medians of "
        f"{args.repeat} interleaved repetitions\n"
    )
    print("| measure | value |\n|---|---:|")
    print(f"| plain in-process flight | {per_flight_plain:.3f} s |")
    print(f"| campaign, 1 worker, marginal cost per flight | {per_flight_campaign:.3f} s |")
    print(f"| once per campaign (start-up, imports, summary) | {fixed:.2f} s |")
    print(f"| campaign vs plain, marginal per flight (noisy machine) | {100 * overhead:+.1f} % |")
    print(f"| Dask round trip per task (no-op, warm worker) | {1e3 * per_task:.2f} ms |")
    print(
        f"| Dask overhead per flight ({batch} flights per task) | "
        f"{100 * per_task / (batch * per_flight_plain):.2f} % |"
    )
    print(f"| cluster start-up (once per campaign) | {startup:.2f} s |")
    print(f"| throughput, 2 workers / 1 worker | {scaling:.2f}x |")
    for e, r in engines.items():
        print(f"| 100 s paper flight, {e} engine | {r['seconds_per_flight']:.2f} s "
              f"({r['flights_per_second_per_core']:.2f} flights/s/core) |")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "campaign.json").write_text(json.dumps(out, indent=2))
    print(f"\nwritten {RESULTS / 'campaign.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

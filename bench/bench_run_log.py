"""``rtalloc run``'s loop with its log written to disk in chunks against the log kept in memory.

The same flight (the paper path, SQP bounded yaw, ``run_realtime``) at each rate and engine,
the two log modes alternated in one run (``--repeats`` times each), so that the cost of the
chunk writing (one field per tick, a chunk a second) shows in the loop's own figures: lateness
p50 / p99 / max and missed ticks. Writes ``bench/results/run_log.json``.

    python bench/bench_run_log.py [--seconds 10] [--rates 500 1000] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from machine_info import machine

from rtalloc.rt.realtime_sim import run_realtime
from rtalloc.sim.methods import SQPOptions

RESULTS = Path(__file__).resolve().parent / "results"


def fly(rate: float, seconds: float, engine: str, on_disk: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        run = run_realtime(rate=rate, duration=seconds, out_dir=Path(tmp) if on_disk else None,
                           figures=False, options=SQPOptions(engine=engine))  # fmt: skip
    s = run.stats.summary()
    return {"rate": rate, "engine": engine, "log": "chunks on disk" if on_disk else "in memory",
            "lateness_us": s["lateness_us"], "compute_us": s["compute_us"],
            "missed": s["missed"], "skipped": s["skipped"], "steps": s["steps"],
            "lost_rows": run.lost_rows}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--engines", nargs="+", default=["native", "python"])
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    rows = []
    print(f"machine: {machine()}; {args.seconds:g} s per run, the two log modes alternated\n")
    print(
        "| rate [Hz] | engine | log | lateness p50 / p99 / max [us] | compute p99 [us] | missed |"
    )
    print("|---|---|---|---|---|---|")
    for rate in args.rates:
        for engine in args.engines:
            for _ in range(args.repeats):
                for on_disk in (False, True):
                    r = fly(rate, args.seconds, engine, on_disk)
                    rows.append(r)
                    lat = r["lateness_us"]
                    print(f"| {rate:g} | {engine} | {r['log']} | {lat['p50']:.1f} / "
                          f"{lat['p99']:.1f} / {lat['max']:.0f} | {r['compute_us']['p99']:.0f} | "
                          f"{r['missed']} |", flush=True)  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "rows": rows}
    (RESULTS / "run_log.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS / 'run_log.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``rtalloc run`` at 1 kHz: the tick in a native thread against the Python loops, one run.

Each case is ``rtalloc run --rate 1000 --duration S --loop LOOP`` in a process of its own (SQP,
bounded yaw, real-time profile, the paper path), read back from its ``loop.json``: tick
compute and wake-up lateness p50 / p99 / max, deadline misses and skipped ticks. The loops:
``native-thread`` (the whole tick in C, in a thread without the GIL), ``native-step`` (the
Python FixedRateLoop calling the compiled step once per tick) and ``python`` (the Python loop
and step, the allocation native). Cases: an idle machine, and beside two CPU burners (busy
Python processes, one per core on a 2-core machine) at normal priority and with
``--rt-priority 50 --lock-memory`` (where the system refuses, the row says what was granted).
The loops alternate within each case, so the machine's drift hits all of them. With
``--long S`` one more idle native-thread run of S seconds counts the deadline misses (the
target: none over 60 s). Writes ``bench/results/rt_tick.json``.

Targets (issue 34): native-thread tick compute p99 <= 20 us and at least 5x lower than the
Python loop's in the same run; lateness p99 <= 50 us idle at normal priority.

    python bench/bench_rt_tick.py [--seconds 10] [--repeats 2] [--long 60] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from machine_info import machine

RESULTS = Path(__file__).resolve().parent / "results"
BURN = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"
LOOPS = ("native-thread", "native-step", "python")


def run(loop: str, seconds: float, rt: bool) -> dict:
    """One ``rtalloc run``; its ``loop.json``."""
    with tempfile.TemporaryDirectory() as tmp:
        extra = ["--rt-priority", "50", "--lock-memory"] if rt else []
        cmd = [sys.executable, "-m", "rtalloc", "run", "--rate", "1000", "--duration",
               str(seconds), "--loop", loop, "--out", tmp, "--quiet", "--no-figures",
               *extra]  # fmt: skip
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
        out = json.loads((Path(tmp) / "loop.json").read_text())
        out["warnings"] = [line for line in p.stderr.splitlines() if "Warning" in line]
        return out


def case(name: str, burners: int, rt: bool, seconds: float, repeats: int) -> dict:
    burn = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(burners)]
    try:
        runs: dict[str, list[dict]] = {loop: [] for loop in LOOPS}
        for _ in range(repeats):
            for loop in LOOPS:
                runs[loop].append(run(loop, seconds, rt))
    finally:
        for p in burn:
            p.kill()
            p.wait()
    return {"case": name, "burners": burners, "rt": rt, "runs": runs}


def _row(name: str, loop: str, r: dict) -> str:
    lat, comp = r["lateness_us"], r["compute_us"]
    return (
        f"| {name} | {loop} | {comp['p50']:.1f} / {comp['p99']:.1f} / {comp['max']:.0f} | "
        f"{lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.0f} | {r['missed']} | "
        f"{r['skipped']} | {r['realtime']['scheduler']} |"
    )


def table(cases: list[dict]) -> list[str]:
    lines = ["| case | loop | compute p50 / p99 / max [us] | lateness p50 / p99 / max [us] | "
             "missed | skipped | scheduler |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in cases:
        for loop in LOOPS:
            lines += [_row(c["case"], loop, r) for r in c["runs"][loop]]
    return lines


def verdict(cases: list[dict]) -> list[str]:
    out = []
    for c in cases:
        thread = [r["compute_us"]["p99"] for r in c["runs"]["native-thread"]]
        python = [r["compute_us"]["p99"] for r in c["runs"]["python"]]
        step = [r["compute_us"]["p99"] for r in c["runs"]["native-step"]]
        ratio = min(p / t for p, t in zip(python, thread, strict=True))
        step_ratio = min(p / t for p, t in zip(step, thread, strict=True))
        line = (
            f"{c['case']}: native-thread compute p99 {max(thread):.1f} us (worst run), "
            f"python / thread >= {ratio:.1f}x, native-step / thread >= {step_ratio:.1f}x"
        )
        if c["burners"] == 0 and not c["rt"]:
            lat = max(r["lateness_us"]["p99"] for r in c["runs"]["native-thread"])
            ok = max(thread) <= 20.0 and ratio >= 5.0 and lat <= 50.0
            line += f", lateness p99 {lat:.1f} us: targets {'met' if ok else 'NOT met'}"
        out.append(line)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="flight per run [s]")
    ap.add_argument("--repeats", type=int, default=2, help="runs per loop and case")
    ap.add_argument("--long", type=float, default=60.0, help="idle native-thread run [s]; 0: none")
    ap.add_argument("--burners", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="3 s runs, one each, no long run")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.repeats, args.long = 3.0, 1, 0.0
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()  # fmt: skip
    print(f"machine: {machine()}; commit {commit}; {args.seconds:g} s runs x {args.repeats}\n")
    cases = [
        case("idle", 0, False, args.seconds, args.repeats),
        case(f"{args.burners} burners", args.burners, False, args.seconds, args.repeats),
        case(f"{args.burners} burners, SCHED_FIFO", args.burners, True, args.seconds, args.repeats),
    ]
    out: dict = {"machine": machine(), "commit": commit, "seconds": args.seconds, "cases": cases}
    print("\n".join(table(cases)))
    print()
    print("\n".join(verdict(cases)))
    if args.long > 0:
        for rt in (False, True):
            r = run("native-thread", args.long, rt)
            out[f"long_run{'_rt' if rt else ''}"] = r
            lat = r["lateness_us"]
            print(
                f"\nidle native-thread, {args.long:g} s, {r['realtime']['scheduler']}: "
                f"{r['steps']} ticks, missed {r['missed']}, skipped {r['skipped']}, lateness "
                f"p99 / max {lat['p99']:.1f} / {lat['max']:.0f} us"
            )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rt_tick.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS / 'rt_tick.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Soak of ``rtalloc run``: one simulated hour (time-scaled), memory, descriptors and log size.

Runs ``rtalloc run`` as its own process for ``--minutes`` of flight (default 60) at 500 Hz,
``--time-scale`` times faster than real time (the loop ticks at 500 x scale Hz against the wall
clock; deadlines and lateness in wall time), once per engine. Every few seconds of wall time
the process's resident memory (VmRSS), open descriptors (``/proc/PID/fd``) and the size of its
output folder (the log's chunks) are sampled; the table gives the start (the first sample
after take-off), the middle and the end (the last sample in flight, before the outputs are
joined and written), and the loop's figures from ``loop.json``. Writes
``bench/results/soak_run_<engines>.json``.

    python bench/soak_run.py [--minutes 60] [--engines native python] [--scale native=5 python=2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine_info import machine
from process_figures import folder_bytes, proc_figures

RESULTS = Path(__file__).resolve().parent / "results"
RATE = 500.0
#: How much faster than real time each engine's loop keeps up on a 2-core machine (a loop
#: that cannot keep up skips ticks and flies them on held references: the memory figures
#: stand, the loop's do not).
DEFAULT_SCALE = {"native": 5.0, "python": 2.0}


def soak(engine: str, minutes: float, scale: float) -> dict:
    wall = 60.0 * minutes / scale
    every = max(1.0, wall / 60.0)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        cmd = [sys.executable, "-m", "rtalloc", "run", "--engine", engine, "--rate", f"{RATE:g}",
               "--duration", f"{60.0 * minutes:g}", "--time-scale", f"{scale:g}", "--out", str(out),
               "--no-figures", "--quiet"]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        samples = []
        while proc.poll() is None and time.monotonic() - t0 < wall + 600:
            t = time.monotonic() - t0
            try:
                rss, fds = proc_figures(proc.pid)
            except (FileNotFoundError, ProcessLookupError):
                break
            chunks = out / "sqp-bounded-yaw.chunks"
            samples.append({"wall_s": round(t, 1), "rss_mib": round(rss, 2), "fds": fds,
                            "log_bytes": folder_bytes(chunks) if chunks.exists() else 0,
                            "in_flight": t < wall})  # fmt: skip
            time.sleep(every)
        text, _ = proc.communicate(timeout=600)
        loop = json.loads((out / "loop.json").read_text())
        npz = out / "sqp-bounded-yaw.npz"
        return {
            "engine": engine,
            "time_scale": scale,
            "exit": proc.returncode,
            "wall_s": round(time.monotonic() - t0, 1),
            "steps": loop["steps"],
            "skipped": loop["skipped"],
            "missed": loop["missed"],
            "lateness_us": loop["lateness_us"],
            "log": loop.get("log"),
            "npz_bytes": npz.stat().st_size if npz.exists() else 0,
            "chunks_left": (out / "sqp-bounded-yaw.chunks").exists(),
            "peak_rss_mib": max(s["rss_mib"] for s in samples),
            "samples": samples,
            "output": text[-2000:],
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated flight [min]")
    ap.add_argument("--engines", nargs="+", default=["native", "python"])
    ap.add_argument(
        "--scale", nargs="*", default=[], help="ENGINE=SCALE (default native=5 python=2)"
    )
    args = ap.parse_args(argv)
    scales = dict(DEFAULT_SCALE)
    for item in args.scale:
        name, value = item.split("=")
        scales[name] = float(value)
    rows = []
    for engine in args.engines:
        print(f"{engine}: {args.minutes:g} min of flight at {scales[engine]:g}x", flush=True)
        rows.append(soak(engine, args.minutes, scales[engine]))
    print(
        f"\nmachine: {machine()}; rtalloc run at {RATE:g} Hz for {args.minutes:g} min of flight\n"
    )
    print("| engine | scale | point | wall [s] | RSS [MiB] | fds | log chunks [MB] |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for r in rows:
        flying = [s for s in r["samples"] if s["in_flight"] and s["log_bytes"] > 0]
        picks = {"start": flying[0], "middle": flying[len(flying) // 2], "end": flying[-1]}
        r["picks"] = picks
        r["end_over_middle_rss"] = round(picks["end"]["rss_mib"] / picks["middle"]["rss_mib"], 4)
        for name, p in picks.items():
            print(f"| {r['engine']} | {r['time_scale']:g} | {name} | {p['wall_s']:.0f} | "
                  f"{p['rss_mib']:.1f} | {p['fds']} | {p['log_bytes'] / 1e6:.1f} |")  # fmt: skip
    print()
    for r in rows:
        lat = r["lateness_us"]
        print(f"{r['engine']}: exit {r['exit']}, {r['steps']} steps, skipped {r['skipped']}, "
              f"missed {r['missed']}, lateness p50/p99/max {lat['p50']:.0f} / {lat['p99']:.0f} / "
              f"{lat['max']:.0f} us; RSS end / middle {r['end_over_middle_rss']:.3f}, peak "
              f"{r['peak_rss_mib']:.0f} MiB (joining the outputs); {r['npz_bytes'] / 1e6:.0f} MB "
              f"npz; chunks left {r['chunks_left']}; log {r['log']}")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "rate": RATE,
           "minutes": args.minutes, "rows": rows}  # fmt: skip
    path = RESULTS / f"soak_run_{'_'.join(args.engines)}.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

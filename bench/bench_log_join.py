"""Joining a chunked flight log at the end of a run: the peak resident memory it costs.

``rtalloc run`` and the daemon join their chunks into one ``.npz`` at the end. An hour at 500 Hz
is 3,600 chunks of 500 rows; each join runs in a fresh process and its peak RSS (``ru_maxrss``)
over what the process held before is reported against the log's size, for the join by
:func:`rtalloc.sim.chunks.load_joined` (arrays allocated once, filled chunk by chunk) and for
the earlier one (every chunk read, then concatenated), in the same run. Writes
``bench/results/log_join.json``.

With ``--run MINUTES``, also a whole ``rtalloc run`` (native engine, 500 Hz, ``--time-scale``
10, no figures) of that many minutes of flight with each join, in fresh processes: the peak RSS
of the run (flight, join, metrics, ``<method>.npz``) against the log's size.

    python bench/bench_log_join.py [--minutes 10 30 60] [--rate 500] [--run 10]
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

from rtalloc.sim.chunks import ChunkWriter
from rtalloc.sim.simulation import LogRecorder

RESULTS = Path(__file__).resolve().parent / "results"

#: The earlier join (every chunk read, then concatenated), for both child scripts.
OLD_JOIN = """
import numpy as np
import rtalloc.sim.chunks as chunks
def concatenate(folder, tail=None):
    parts = [*chunks.load_chunks(folder), *([tail] if tail is not None else [])]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
"""

#: Run in a fresh interpreter: the join, its time and its peak RSS over the baseline [bytes].
CHILD = (
    OLD_JOIN
    + """
import json, resource, sys, time
from pathlib import Path
folder, how = Path(sys.argv[1]), sys.argv[2]
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
whole = concatenate(folder) if how == "concatenate" else chunks.load_joined(folder)
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
size = sum(a.nbytes for a in whole.values())
print(json.dumps({"peak_over_base": (peak - base) * 1024, "log_bytes": size, "seconds": wall}))
"""
)


#: A whole run in a fresh interpreter, the earlier join patched in for "concatenate".
RUN = (
    OLD_JOIN
    + """
import json, resource, sys, tempfile
from pathlib import Path
from rtalloc.rt.realtime_sim import run_realtime
from rtalloc.sim.methods import SQPOptions
minutes, how = float(sys.argv[1]), sys.argv[2]
if how == "concatenate":
    chunks.load_joined = concatenate
with tempfile.TemporaryDirectory() as tmp:
    run = run_realtime(rate=500.0, duration=60 * minutes, out_dir=Path(tmp), figures=False,
                       options=SQPOptions(engine="native"), time_scale=10.0)
    size = sum(a.nbytes for a in run.log.arrays.values())
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"peak_rss": peak, "log_bytes": size, "samples": run.log.n}))
"""
)


def write_chunks(folder: Path, chunks: int, rows: int) -> None:
    """``chunks`` chunks of ``rows`` rows with the log's real fields and dtypes."""
    arrays = LogRecorder(rows).arrays
    writer = ChunkWriter(folder)
    for _ in range(chunks):
        if not writer.write(arrays):
            raise OSError(f"could not write a chunk in {folder}")


def join(folder: Path, how: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(folder), how], capture_output=True,
                         text=True, check=True)  # fmt: skip
    return json.loads(out.stdout)


def whole_runs(minutes: float) -> list[dict]:
    """The whole run with each join, alternated twice."""
    print(f"\nrtalloc run, native, 500 Hz, {minutes:g} min of flight at 10x, no figures\n")
    print("| join | samples | log [MB] | peak RSS of the run [MB] | peak / log |")
    print("|---|---|---|---|---|")
    runs = []
    for how in ("concatenate", "load_joined") * 2:
        cmd = [sys.executable, "-c", RUN, str(minutes), how]
        r = {"join": how, **json.loads(subprocess.run(cmd, capture_output=True, text=True,
                                                      check=True).stdout)}  # fmt: skip
        runs.append(r)
        print(f"| {how} | {r['samples']} | {r['log_bytes'] / 1e6:.1f} | {r['peak_rss'] / 1e6:.1f} "
              f"| {r['peak_rss'] / r['log_bytes']:.2f} |", flush=True)  # fmt: skip
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 30.0, 60.0])
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--run", type=float, default=None, help="minutes of a whole rtalloc run")
    args = ap.parse_args(argv)
    rows_per_chunk = int(args.rate)  # a chunk per second of flight, as in rtalloc run
    print(f"machine: {machine()}; {args.rate:g} Hz, a chunk per second\n")
    print(
        "| flight [min] | log [MB] | join | peak RSS over baseline [MB] | peak / log | time [s] |"
    )
    print("|---|---|---|---|---|---|")
    rows = []
    for minutes in args.minutes:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "run.chunks"
            write_chunks(folder, int(minutes * 60), rows_per_chunk)
            for how in ("concatenate", "load_joined"):
                r = {"minutes": minutes, "join": how, **join(folder, how)}
                rows.append(r)
                mb = r["log_bytes"] / 1e6
                print(f"| {minutes:g} | {mb:.1f} | {how} | {r['peak_over_base'] / 1e6:.1f} | "
                      f"{r['peak_over_base'] / r['log_bytes']:.2f} | {r['seconds']:.2f} |",
                      flush=True)  # fmt: skip
    runs = [] if args.run is None else whole_runs(args.run)
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "rate": args.rate,
           "rows": rows, "runs": runs}  # fmt: skip
    (RESULTS / "log_join.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS / 'log_join.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The paper path flown N times in a row against a real autopilot SITL (``../shared/sitl``),
optionally beside CPU burners: outcome, tracking, state age and the vehicle clock's rate of
each flight, from the daemon's ``bridge.json`` and ``metrics.json``. One booted autopilot
serves every flight (as a vehicle flies again after landing). Writes
``bench/results/sitl_flights_<autopilot>.json``.

    python bench/bench_sitl_flights.py --autopilot px4 --flights 5 [--burners 2]
    python bench/bench_sitl_flights.py --autopilot ardupilot --flights 3
    python bench/bench_sitl_flights.py --autopilot px4 --flights 3 --rt-priority 50
    python bench/bench_sitl_flights.py --autopilot px4 --flights 8 --compare-scan
    python bench/bench_sitl_flights.py --autopilot px4 --flights 8 --compare-tree /tmp/old

``--rt-priority`` flies every other flight with the daemon at that SCHED_FIFO priority (and
its memory locked), the others at normal priority, interleaved on the same booted autopilot so
that both see the same machine; the rows say which. ``--compare-scan`` flies every other flight
with the Python frame scan instead of the compiled one (``FIRMWARE_BRIDGE_SCAN=python``), the
same way. ``--compare-tree`` flies every other flight with the daemon of another source tree
(``git worktree add /tmp/old <commit>``, then ``python setup.py build_ext --inplace`` in it),
the same way: an A/B of two commits on one booted autopilot.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine_info import machine

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from autopilot_rig import start_arducopter, start_px4  # noqa: E402  (the tests' rig)

from firmware_bridge.framing import SCAN_ENV  # noqa: E402

RESULTS = HERE / "results"
BURN = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"


def _tree_commit(tree: Path) -> str:
    # "-dirty" when the tree has changes not committed (its flights are not HEAD's)
    out = subprocess.run(["git", "-C", str(tree), "describe", "--always", "--dirty"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    return out.stdout.strip()


def _flight(
    url: str,
    flavor: str,
    logs: Path,
    time_scale: str,
    rt_priority: int = 0,
    scan: str = "compiled",
    tree: Path | None = None,
    commit: str = "",
) -> dict:
    cmd = [sys.executable, "-m", "firmware_bridge", "run", "--connect", url, "--flavor", flavor,
           "--time-scale", time_scale, "--log-dir", str(logs)]  # fmt: skip
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority), "--lock-memory"]
    env = dict(os.environ)
    env.pop(SCAN_ENV, None)
    if scan == "python":
        env[SCAN_ENV] = "python"
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    s = json.loads((logs / "bridge.json").read_text())
    try:
        m = json.loads((logs / "metrics.json").read_text())["methods"]["bridge"]
    except (OSError, KeyError, ValueError):
        m = {}
    st, loop = s["state"], s["loop"] or {}
    return {
        "rt_priority": rt_priority,
        "scan": scan,
        "commit": commit,
        "exit": p.returncode,
        "outcome": s["outcome"],
        "vehicle_state": s["vehicle_state"],
        "failsafe": s["failsafe_reason"],
        "rms_m": round(m.get("rms_position_error_norm_m", float("nan")), 3),
        "max_axis_m": round(max(m.get("max_abs_position_error_m", [float("nan")])), 3),
        "age_ms": st["ages_in_flight"],
        "timesync": (st["timesync_replies"], st["timesync_refused"]),
        "clock_rate": st.get("clock_rate"),
        "missed_ticks": loop.get("missed"),
        "compute_p99_us": round((loop.get("compute_us") or {}).get("p99", float("nan")), 1),
        "compute_p50_us": round((loop.get("compute_us") or {}).get("p50", float("nan")), 1),
        "lateness_p99_us": round((loop.get("lateness_us") or {}).get("p99", float("nan")), 1),
        # The work before each deadline (the receive queue, the log row): not in the tick.
        "prepare_p99_us": round((loop.get("prepare_us") or {}).get("p99", float("nan")), 1),
        "wall_s": round(time.monotonic() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    ap.add_argument("--flights", type=int, default=5)
    ap.add_argument("--burners", type=int, default=0, help="busy processes beside the flights")
    ap.add_argument("--time-scale", default="2")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="every other flight at this SCHED_FIFO priority (0: none)")  # fmt: skip
    ap.add_argument("--compare-scan", action="store_true",
                    help=f"every other flight with the Python frame scan ({SCAN_ENV})")  # fmt: skip
    ap.add_argument("--compare-tree", type=Path, default=None,
                    help="every other flight with the daemon of this source tree")  # fmt: skip
    args = ap.parse_args()
    if args.compare_tree is not None and not (args.compare_tree / "firmware_bridge").is_dir():
        ap.error(f"--compare-tree {args.compare_tree}: no firmware_bridge package there")
    if args.compare_tree is not None and args.compare_scan:
        ap.error("--compare-tree and --compare-scan alternate the same flights: one at a time")
    ours = _tree_commit(HERE.parent)
    theirs = _tree_commit(args.compare_tree) if args.compare_tree is not None else ours
    burn = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(args.burners)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        start = start_px4 if args.autopilot == "px4" else start_arducopter
        sitl = start(Path(tmp), instance=7)
        try:
            for k in range(args.flights):
                rt = args.rt_priority if k % 2 else 0
                scan = "python" if args.compare_scan and k % 2 == 0 else "compiled"
                tree = args.compare_tree if k % 2 == 0 else None
                rows.append(_flight(sitl.daemon_url, sitl.flavor, Path(tmp) / f"f{k}",
                                    args.time_scale, rt, scan, tree,
                                    theirs if tree is not None else ours))  # fmt: skip
                print(json.dumps(rows[-1]), flush=True)
        finally:
            sitl.stop()
            for p in burn:
                p.terminate()
                p.wait(10)
    done = sum(r["outcome"] == "trajectory done" and r["vehicle_state"] == "landed and disarmed"
               for r in rows)  # fmt: skip
    print(f"{args.autopilot}, {args.burners} burners: {done} of {len(rows)} flights "
          "'trajectory done', landed and disarmed")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "autopilot": args.autopilot, "burners": args.burners,
           "time_scale": args.time_scale, "rt_priority": args.rt_priority, "done": done,
           "flights": rows}  # fmt: skip
    name = (f"sitl_flights_{args.autopilot}{'_burners' if args.burners else ''}"
            f"{'_rt' if args.rt_priority else ''}"
            f"{'_scan' if args.compare_scan else ''}"
            f"{'_tree' if args.compare_tree else ''}.json")  # fmt: skip
    (RESULTS / name).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()

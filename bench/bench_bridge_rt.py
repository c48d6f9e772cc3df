"""The bridge daemon's setpoint timing beside a loaded CPU, with and without real-time
scheduling (SCHED_FIFO) and memory locking.

Each case flies the same hop against the SITL peer over loopback UDP (separate processes) and
reads the daemon's own figures from ``bridge.json``: the gaps between setpoints in flight
(p50 / p99 / max) and the flight loop's lateness. Cases, in one run: an idle machine; two CPU
burners (busy Python processes, one per core on a 2-core machine); the same burners with
``--rt-priority 50 --lock-memory``. Where the system refuses real-time scheduling the daemon
says so and the row shows what was granted. Writes ``bench/results/bridge_rt.json``.

    python bench/bench_bridge_rt.py [--quick] [--burners N]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine_info import machine

RESULTS = Path(__file__).resolve().parent / "results"
HOP = "t,x,y,z\n0,0,0,0\n3,0,0,1\n{hold},1,0,1\n{end},0,0,0\n"
BURN = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bridge(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "firmware_bridge", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def fly(case: str, burners: int, rt: bool, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hop.csv"
        path.write_text(HOP.format(hold=3 + seconds, end=6 + seconds))
        port = _port()
        peer = _bridge("sitl", "--connect", f"udpin:127.0.0.1:{port}", "--flavor", "px4")
        peer.stdout.readline()
        burn = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(burners)]
        extra = ["--rt-priority", "50", "--lock-memory"] if rt else []
        try:
            daemon = _bridge("run", "--connect", f"udpout:127.0.0.1:{port}", "--flavor", "px4",
                             "--trajectory", str(path), "--log-dir", tmp, *extra)  # fmt: skip
            _, err = daemon.communicate(timeout=seconds + 120)
        finally:
            for p in [*burn, peer]:
                p.terminate()
                p.wait(10)
        s = json.loads((Path(tmp) / "bridge.json").read_text())
    loop = s["loop"] or {}
    return {
        "case": case,
        "burners": burners,
        "exit": daemon.returncode,
        "outcome": s["outcome"],
        "realtime": loop.get("realtime"),
        "setpoint_gaps": s["setpoint_gaps_in_flight"],
        "lateness_us": loop.get("lateness_us"),
        "warnings": [ln for ln in err.splitlines() if "refused" in ln],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 4 s hold instead of 20 s")
    ap.add_argument("--burners", type=int, default=2, help="busy processes (default 2)")
    args = ap.parse_args(argv)
    seconds = 4.0 if args.quick else 20.0
    cases = [("idle", 0, False), (f"{args.burners} burners", args.burners, False),
             (f"{args.burners} burners, SCHED_FIFO 50 + mlockall", args.burners, True)]  # fmt: skip
    print(f"machine: {machine()}; a hop with a {seconds:g} s hold at 50 Hz, px4 peer over UDP\n")
    print("| case | granted | setpoint gap p50 / p99 / max [ms] | lateness p99 / max [us] | exit |")
    print("|---|---|---|---|---|")
    rows = []
    for name, burners, rt in cases:
        t0 = time.monotonic()
        row = fly(name, burners, rt, seconds)
        row["wall_s"] = round(time.monotonic() - t0, 1)
        rows.append(row)
        g, lat = row["setpoint_gaps"], row["lateness_us"] or {}
        granted = row["realtime"] or {}
        got = f"{granted.get('scheduler')}, locked {granted.get('memory_locked')}"
        print(f"| {name} | {got} | {g['p50_ms']} / {g['p99_ms']} / {g['max_ms']} | "
              f"{lat.get('p99', float('nan')):.0f} / {lat.get('max', float('nan')):.0f} | "
              f"{row['exit']} |")  # fmt: skip
    base, rt_row = rows[1]["setpoint_gaps"], rows[2]["setpoint_gaps"]
    lat_base, lat_rt = rows[1]["lateness_us"] or {}, rows[2]["lateness_us"] or {}
    if lat_rt.get("p99"):
        print(f"\nbeside the burners, normal / real-time: lateness p99 "
              f"{lat_base['p99'] / lat_rt['p99']:.0f}x, setpoint gap p99 {base['p99_ms']} / "
              f"{rt_row['p99_ms']} ms, max {base['max_ms']} / {rt_row['max_ms']} ms")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "hold_s": seconds, "rows": rows}
    (RESULTS / "bridge_rt.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {RESULTS / 'bridge_rt.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""rtalloc's attitude targets against the autopilot's own position controller, on real autopilots.

The paper path flown, each flight in a fresh SITL from ``../shared/sitl`` (the tests' rig), by

* the daemon with the SQP (``sqp``) and with the two baselines (``tilt-limited``,
  ``analytic-saturated``): rtalloc's position loop, SET_ATTITUDE_TARGET;
* the autopilot's own position controller (``autopilot``): the daemon with
  ``--control position``, the same trajectory as position, velocity and acceleration targets;

on PX4 (SIH) and ArduCopter, at time scales 1 (the paper's own size and speed) and 2, and
ArduCopter also in wind at time scale 1 (``SIM_WIND_SPD`` 3 and 6 m/s, ``SIM_WIND_TURB`` 1
m/s; the SQP and the autopilot's controller).

Every flight is judged on the vehicle's own positions, read by a process of its own on another
port (``bench/position_recorder.py``) and aligned with the reference on the vehicle's clock
(``time_boot_ms``; ``bridge.json``'s ``trajectory_clock`` maps it onto the trajectory's time),
over the same window of trajectory time: from the end of the hover after the take-off to the
start of the landing (15 s to 85 s of the paper's 100 s, divided by the time scale). Reported
per flight: RMS and max position error over the window and per segment, the tilt and thrust the
autopilot was asked for (its own ATTITUDE_TARGET), whether the targets went out on time (the
daemon's setpoint gaps, missed ticks) and whether the positions came in full (samples against
the stream's rate, the largest gap). Per cell: the mean and the range over its flights.
Writes ``bench/results/vs_autopilot.json``.

    python bench/bench_vs_autopilot.py                       # the whole table, 3 flights a cell
    python bench/bench_vs_autopilot.py --flights 1 --autopilots px4 --time-scales 2
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from machine_info import machine

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from autopilot_rig import start_arducopter, start_px4  # noqa: E402  (the tests' rig)

from rtalloc.sim.trajectory import ScaledTrajectory, paper_trajectory  # noqa: E402

RESULTS = HERE / "results"
WAYS = ("sqp", "tilt-limited", "analytic-saturated", "autopilot")
#: The paper path's segments in its own time [s] (paper_trajectory's timeline); the window is
#: the first straight to the last hover, take-off and landing left out.
SEGMENTS = {
    "straight 1": (15.0, 27.0),
    "circle": (27.0, 63.0),
    "straight 2": (65.0, 77.0),
    "hover": (77.0, 85.0),
}
WINDOW = (15.0, 85.0)
#: The recorder's stream rate [Hz] (bench/position_recorder.py).
STREAM_HZ = 50.0


def _daemon_args(way: str) -> list[str]:
    return ["--control", "position"] if way == "autopilot" else ["--allocator", way]


def fly(autopilot: str, time_scale: float, way: str, wind: float, instance: int) -> dict:
    """One flight in a fresh SITL: the daemon's summary and the recorder's samples, analysed."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        start = start_px4 if autopilot == "px4" else start_arducopter
        sitl = start(root, instance=instance)
        rec_out = root / "recorded.npz"
        params = [] if wind == 0 else [f"SIM_WIND_SPD={wind}", "SIM_WIND_TURB=1"]
        rec = subprocess.Popen(
            [sys.executable, str(HERE / "position_recorder.py"), sitl.observer_url, str(rec_out),
             *params],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        logs = root / "logs"
        try:
            assert rec.stdout is not None and "recording" in rec.stdout.readline()
            cmd = [sys.executable, "-m", "firmware_bridge", "run", "--connect", sitl.daemon_url,
                   "--flavor", sitl.flavor, "--time-scale", f"{time_scale:g}", "--log-dir",
                   str(logs), *_daemon_args(way)]  # fmt: skip
            t0 = time.monotonic()
            d = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            wall = time.monotonic() - t0
        finally:
            rec.send_signal(signal.SIGTERM)
            rec.wait(30)
            sitl.stop()
        summary = json.loads((logs / "bridge.json").read_text())
        recorded = dict(np.load(rec_out))
    row = analyse(summary, recorded, time_scale)
    row.update(exit=d.returncode, wall_s=round(wall, 1))
    return row


def _trajectory_time(clock: dict, vehicle_s: np.ndarray) -> np.ndarray:
    """The trajectory time of each vehicle time, from the flight's clock at its first and last
    tick (the vehicle's clock may run at another rate than ours: lockstep simulation)."""
    a, b = clock["start"], clock["end"]
    rate = (b["trajectory_s"] - a["trajectory_s"]) / (b["vehicle_s"] - a["vehicle_s"])
    return a["trajectory_s"] + (vehicle_s - a["vehicle_s"]) * rate


def analyse(summary: dict, recorded: dict[str, np.ndarray], time_scale: float) -> dict:
    """Tracking over the window and per segment, commanded tilt and thrust, and the checks that
    the targets went out on time and the positions came in full."""
    out: dict[str, Any] = {
        "outcome": summary["outcome"],
        "vehicle_state": summary["vehicle_state"],
        "failsafe": summary["failsafe_reason"],
    }
    clock = summary.get("trajectory_clock")
    pos = recorded["position"]
    if not clock or clock.get("end") is None or clock["start"]["vehicle_s"] is None:
        return {**out, "error": "no trajectory clock (the flight did not start)"}
    traj = ScaledTrajectory(paper_trajectory(), time_scale, 1.0 / time_scale**2)
    t = _trajectory_time(clock, pos[:, 0] * 1e-3)
    world = np.column_stack([pos[:, 1], -pos[:, 2], -pos[:, 3]])  # NED -> the paper's NWU
    origin, ref0 = np.array(clock["origin_world_m"]), np.array(clock["reference_origin_m"])
    lo, hi = (w / time_scale for w in WINDOW)
    inside = (t >= lo) & (t <= hi)
    if inside.sum() < 10:
        return {**out, "error": f"{int(inside.sum())} recorded samples in the window"}
    ref = np.array([traj.sample(float(v))[:3] for v in t[inside]]) - ref0 + origin
    err = np.linalg.norm(world[inside] - ref, axis=1)
    out["rms_m"] = round(float(np.sqrt(np.mean(err**2))), 3)
    out["max_m"] = round(float(err.max()), 3)
    ts_in = t[inside]
    out["segments"] = {}
    for name, (a, b) in SEGMENTS.items():
        m = (ts_in >= a / time_scale) & (ts_in <= b / time_scale)
        if m.any():
            out["segments"][name] = {
                "rms_m": round(float(np.sqrt(np.mean(err[m] ** 2))), 3),
                "max_m": round(float(err[m].max()), 3),
            }
    # The positions in full: samples in the window against the stream's rate, largest gap.
    stamps = pos[inside, 0] * 1e-3
    out["positions"] = {
        "samples": int(inside.sum()),
        "expected": int((hi - lo) * STREAM_HZ),
        "largest_gap_ms": round(float(np.diff(stamps).max()) * 1e3, 1),
    }
    # The targets on time: the daemon's own figures.
    gaps = summary.get("setpoint_gaps_in_flight") or {}
    loop = summary.get("loop") or {}
    out["targets"] = {
        "gap_p99_ms": gaps.get("p99_ms"),
        "gap_max_ms": gaps.get("max_ms"),
        "missed_ticks": loop.get("missed"),
    }
    out.update(_commanded(recorded["attitude_target"], clock, lo, hi))
    return out


def _commanded(att: np.ndarray, clock: dict, lo: float, hi: float) -> dict:
    """The largest tilt and thrust the autopilot's attitude loop was asked for in the window
    (its ATTITUDE_TARGET; None where it does not send one)."""
    if len(att) == 0:
        return {"tilt_max_deg": None, "thrust_max": None}
    t = _trajectory_time(clock, att[:, 0] * 1e-3)
    m = (t >= lo) & (t <= hi)
    if not m.any():
        return {"tilt_max_deg": None, "thrust_max": None}
    x, y = att[m, 2], att[m, 3]
    tilt = np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))
    return {
        "tilt_max_deg": round(float(tilt.max()), 1),
        "thrust_max": round(float(att[m, 5].max()), 3),
    }


def _cells(args: argparse.Namespace) -> list[tuple[str, float, str, float]]:
    cells = [
        (ap, ts, way, 0.0) for ap in args.autopilots for ts in args.time_scales for way in args.ways
    ]
    if "ardupilot" in args.autopilots and 1.0 in args.time_scales:
        for wind in args.wind:
            cells += [("ardupilot", 1.0, way, wind) for way in ("sqp", "autopilot")]
    return cells


def _spread(rows: list[dict], key: str) -> str:
    vals = [r[key] for r in rows if isinstance(r.get(key), float)]
    if not vals:
        return "-"
    mean = sum(vals) / len(vals)
    return f"{mean:.3f}" if len(vals) == 1 else f"{mean:.3f} ({min(vals):.3f}-{max(vals):.3f})"


def table(results: list[dict]) -> str:
    lines = [
        "| autopilot | time scale | wind [m/s] | way | done | RMS [m] | max [m] | "
        "straight 1 RMS | circle RMS | tilt max [deg] | thrust max |",
        "|---|---:|---:|---|---:|---|---|---|---|---|---|",
    ]
    for cell in results:
        rows = cell["flights"]
        done = sum(r["outcome"] == "trajectory done" for r in rows)

        def seg(name: str, rows: list[dict] = rows) -> str:
            seg_rows = [r["segments"][name] for r in rows if name in r.get("segments", {})]
            return _spread(seg_rows, "rms_m")

        lines.append(
            f"| {cell['autopilot']} | {cell['time_scale']:g} | {cell['wind']:g} | {cell['way']} "
            f"| {done}/{len(rows)} | {_spread(rows, 'rms_m')} | {_spread(rows, 'max_m')} "
            f"| {seg('straight 1')} | {seg('circle')} | {_spread(rows, 'tilt_max_deg')} "
            f"| {_spread(rows, 'thrust_max')} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", type=int, default=3, help="flights per cell")
    ap.add_argument("--autopilots", type=lambda s: s.split(","), default=["px4", "ardupilot"])
    ap.add_argument("--time-scales", type=lambda s: [float(v) for v in s.split(",")],
                    default=[1.0, 2.0])  # fmt: skip
    ap.add_argument("--ways", type=lambda s: s.split(","), default=list(WAYS))
    ap.add_argument("--wind", type=lambda s: [float(v) for v in s.split(",") if v],
                    default=[3.0, 6.0], help="ArduCopter, time scale 1 ('': none)")  # fmt: skip
    args = ap.parse_args()
    results = []
    flown = 0
    for autopilot, ts, way, wind in _cells(args):
        cell: dict[str, Any] = {"autopilot": autopilot, "time_scale": ts, "way": way,
                                "wind": wind, "flights": []}  # fmt: skip
        for _ in range(args.flights):
            # PX4 SITL's onboard port is 14540 + its instance up to instance 9 only; two
            # instances in turn keep a port that was just closed out of the next flight's way.
            flown += 1
            row = fly(autopilot, ts, way, wind, 5 + flown % 2)
            cell["flights"].append(row)
            print(json.dumps({k: cell[k] for k in ("autopilot", "time_scale", "way", "wind")}
                             | row), flush=True)  # fmt: skip
        results.append(cell)
    print(table(results))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=HERE).stdout.strip()  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "commit": commit, "window_paper_s": WINDOW, "cells": results}
    (RESULTS / "vs_autopilot.json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    if any(math.isnan(r.get("rms_m", math.nan)) for c in results for r in c["flights"]):
        print("some flights have no tracking figure: see their 'error' or outcome")


if __name__ == "__main__":
    main()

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
Writes ``bench/results/vs_autopilot.json``, and each flight's row as it lands to
``bench/results/vs_autopilot.jsonl`` (appended).

    python bench/bench_vs_autopilot.py                       # the whole table, 3 flights a cell
    python bench/bench_vs_autopilot.py --parallel 2          # the same, two flights side by side
    python bench/bench_vs_autopilot.py --flights 1 --autopilots px4 --time-scales 2
    python bench/bench_vs_autopilot.py --autopilots ardupilot --time-scales 1 --ways sqp \
        --wind '' --tilt-max 21       # the SQP with the autopilot's tilt instead of Table II's
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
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


def _daemon_args(way: str, root: Path, tilt_max: float | None) -> list[str]:
    """The daemon's options for ``way``; a roll/pitch bound other than Table II's goes in a
    config file (``tilt_max``)."""
    if way == "autopilot":
        return ["--control", "position"]
    if tilt_max is None:
        return ["--allocator", way]
    config = root / "bridge.toml"
    config.write_text(f"[bridge]\ntilt_max = {tilt_max!r}\n")
    return ["--allocator", way, "--config", str(config)]


def way_label(way: str, tilt_max: float | None) -> str:
    """The table's name of a way: the daemon's with its tilt bound when not Table II's."""
    return way if tilt_max is None or way == "autopilot" else f"{way} (tilt {tilt_max:g} deg)"


#: The SITLs of the flights in the air: stopped by their PIDs when the run is interrupted, even
#: by a second Ctrl-C that cuts the wait for the flights to end.
_LIVE: dict[int, Any] = {}
_LIVE_LOCK = threading.Lock()


def _stop_live() -> None:
    with _LIVE_LOCK:
        live = list(_LIVE.values())
    for sitl in live:
        sitl.stop()


def _listening(url: str, timeout: float) -> bool:
    """A TCP URL's port listens (ArduCopter's serial 1 does only once serial 0 has a client:
    it boots then); a UDP one is taken as there."""
    if not url.startswith("tcp:"):
        return True
    port = int(url.rsplit(":", 1)[1])
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.2)
    return False


def fly(
    autopilot: str,
    time_scale: float,
    way: str,
    wind: float,
    instance: int,
    keep: Path | None,
    tilt_max: float | None = None,
) -> dict:
    """One flight in a fresh SITL: the daemon's summary and the recorder's samples, analysed
    (and both kept in ``keep``, when given, for a later look). The recorder starts once the
    daemon has connected (ArduCopter boots only then) and well before take-off (the set-up
    takes seconds), and sets the wind parameters before the flight."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        start = start_px4 if autopilot == "px4" else start_arducopter
        sitl = start(root, instance=instance)
        with _LIVE_LOCK:
            _LIVE[id(sitl)] = sitl
        rec_out, logs = root / "recorded.npz", root / "logs"
        params = [] if wind == 0 else [f"SIM_WIND_SPD={wind:g}", "SIM_WIND_TURB=1"]
        cmd = [sys.executable, "-m", "firmware_bridge", "run", "--connect", sitl.daemon_url,
               "--flavor", sitl.flavor, "--time-scale", f"{time_scale:g}", "--log-dir",
               str(logs), *_daemon_args(way, root, tilt_max)]  # fmt: skip
        t0 = time.monotonic()
        d = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        rec, err = None, ""
        try:
            if not _listening(sitl.observer_url, 60.0):
                return {"error": f"{sitl.observer_url} not listening", "exit": None}
            rec = subprocess.Popen(
                [sys.executable, str(HERE / "position_recorder.py"), sitl.observer_url,
                 str(rec_out), *params],
                stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            assert rec.stdout is not None
            started = "recording" in rec.stdout.readline()
            _, err = d.communicate(timeout=600)
            wall = time.monotonic() - t0
        finally:
            if d.poll() is None:
                d.send_signal(signal.SIGINT)
                d.wait(120)
            if rec is not None:
                rec.send_signal(signal.SIGTERM)
                rec.wait(30)
            sitl.stop()
            with _LIVE_LOCK:
                _LIVE.pop(id(sitl), None)
        if not started or not rec_out.exists():
            return {"error": "the recorder did not record", "exit": d.returncode}
        summary = json.loads((logs / "bridge.json").read_text())
        recorded = dict(np.load(rec_out))
        if keep is not None:
            keep.mkdir(parents=True, exist_ok=True)
            (keep / "bridge.json").write_text(json.dumps(summary))
            np.savez(keep / "recorded.npz", **recorded)
    row = analyse(summary, recorded, time_scale)
    row.update(exit=d.returncode, wall_s=round(wall, 1))
    if d.returncode != 0:
        row["stderr_tail"] = err[-600:]
    return row


def _vehicle_clock_rate(clock: dict) -> float:
    """Vehicle seconds per host (trajectory) second over the flight, from its clock at the first
    and the last tick: lockstep SITLs run slower than the host when the machine is busy."""
    a, b = clock["start"], clock["end"]
    return (b["vehicle_s"] - a["vehicle_s"]) / (b["trajectory_s"] - a["trajectory_s"])


def _trajectory_time(clock: dict, vehicle_s: np.ndarray) -> np.ndarray:
    """The trajectory time of each vehicle time (the vehicle's clock may run at another rate
    than ours: :func:`_vehicle_clock_rate`)."""
    a = clock["start"]
    return a["trajectory_s"] + (vehicle_s - a["vehicle_s"]) / _vehicle_clock_rate(clock)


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
    if (
        not clock
        or clock.get("end") is None
        or None in (clock["start"]["vehicle_s"], clock["end"]["vehicle_s"])
    ):
        return {**out, "error": "no trajectory clock (the flight did not start)"}
    traj = ScaledTrajectory(paper_trajectory(), time_scale, 1.0 / time_scale**2)
    out["vehicle_clock_rate"] = round(_vehicle_clock_rate(clock), 4)
    t = _trajectory_time(clock, pos[:, 0] * 1e-3)
    world = np.column_stack([pos[:, 1], -pos[:, 2], -pos[:, 3]])  # NED -> the paper's NWU
    origin, ref0 = np.array(clock["origin_world_m"]), np.array(clock["reference_origin_m"])
    lo, hi = (w / time_scale for w in WINDOW)
    hi = min(hi, clock["end"]["trajectory_s"])  # a flight ended early: what it flew
    inside = (t >= lo) & (t <= hi)
    if inside.sum() < 10:
        return {**out, "error": f"{int(inside.sum())} recorded samples in the window"}
    ref = np.array([traj.sample(float(v))[:3] for v in t[inside]]) - ref0 + origin
    diff = world[inside] - ref
    err = np.linalg.norm(diff, axis=1)
    out["rms_m"] = round(float(np.sqrt(np.mean(err**2))), 3)
    out["max_m"] = round(float(err.max()), 3)
    # Split: a height estimate that drifts (PX4 SIH) shows in the vertical part, a lag on the
    # path in the horizontal one.
    out["rms_horizontal_m"] = round(float(np.sqrt(np.mean(np.sum(diff[:, :2] ** 2, axis=1)))), 3)
    out["rms_vertical_m"] = round(float(np.sqrt(np.mean(diff[:, 2] ** 2))), 3)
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
    if args.wind_only:
        cells = []
    if "ardupilot" in args.autopilots and 1.0 in args.time_scales:
        for wind in args.wind:
            cells += [("ardupilot", 1.0, w, wind) for w in ("sqp", "autopilot") if w in args.ways]
    return cells


def _spread(rows: list[dict], key: str, digits: int = 3) -> str:
    """The mean over the rows, and the range where there are several."""
    vals = [r[key] for r in rows if isinstance(r.get(key), float)]
    if not vals:
        return "-"
    mean, f = sum(vals) / len(vals), f".{digits}f"
    return f"{mean:{f}}" if len(vals) == 1 else f"{mean:{f}} ({min(vals):{f}}-{max(vals):{f}})"


def table(results: list[dict]) -> str:
    lines = [
        "| autopilot | time scale | wind [m/s] | way | done | RMS [m] | max [m] | "
        "straight 1 RMS | circle RMS | tilt max [deg] | thrust max |",
        "|---|---:|---:|---|---:|---|---|---|---|---|---|",
    ]
    for cell in results:
        # The figures are the flights flown to the end (a failsafe's landing is not tracking).
        every = cell["flights"]
        rows = [r for r in every if r.get("outcome") == "trajectory done"]
        done = len(rows)

        def seg(name: str, rows: list[dict] = rows) -> str:
            seg_rows = [r["segments"][name] for r in rows if name in r.get("segments", {})]
            return _spread(seg_rows, "rms_m")

        lines.append(
            f"| {cell['autopilot']} | {cell['time_scale']:g} | {cell['wind']:g} | {cell['way']} "
            f"| {done}/{len(every)} | {_spread(rows, 'rms_m')} | {_spread(rows, 'max_m')} "
            f"| {seg('straight 1')} | {seg('circle')} | {_spread(rows, 'tilt_max_deg', 1)} "
            f"| {_spread(rows, 'thrust_max')} |"
        )
    return "\n".join(lines)


def cells_of(rows: list[dict]) -> list[dict]:
    """Rows (of ``vs_autopilot.jsonl``) grouped into cells, in the order they first appear."""
    cells: dict[tuple, dict] = {}
    for r in rows:
        key = (r["autopilot"], r["time_scale"], r["way"], r["wind"])
        cell = cells.setdefault(key, dict(zip(("autopilot", "time_scale", "way", "wind"), key,
                                              strict=True), flights=[]))  # fmt: skip
        cell["flights"].append(r)
    return list(cells.values())


#: The SITL instances of each side-by-side slot, used in turn: a port that was just closed is
#: kept out of the next flight's way. PX4's onboard port is 14540 + its instance up to
#: instance 9 only.
SLOT_INSTANCES = ((5, 6), (7, 8), (1, 2), (3, 4))


#: A flight's wall time beyond the trajectory's own (100 s / time scale) [s], with the SITL's
#: boot: PX4 about 10 s to "Ready for takeoff" and 14 s of set-up, take-off and landing;
#: ArduCopter about 40 s for its EKF, then the same. Measured 2026-12-24 over the 60 flights of
#: the whole table at --parallel 2 (59.2 min, against 59.8 estimated).
OVERHEAD_S = {"px4": 24.0, "ardupilot": 50.0}


def estimated_minutes(plan: list[tuple[str, float, str, float]], parallel: int) -> float:
    """The run's expected wall time: each flight's trajectory and overhead, ``parallel`` at a
    time."""
    return sum(OVERHEAD_S[ap] + 100.0 / ts for ap, ts, _, _ in plan) / parallel / 60.0


def fly_cells(args: argparse.Namespace, commit: str) -> list[dict]:
    """Every flight of every cell, ``args.parallel`` at a time (each in its own SITL instances
    and ports), in the cells' order; each row is printed and appended to
    ``vs_autopilot.jsonl`` as it lands."""
    plan = [cell for cell in _cells(args) for _ in range(args.flights)]
    print(f"{len(plan)} flights, {args.parallel} at a time: about "
          f"{estimated_minutes(plan, args.parallel):.0f} min", flush=True)  # fmt: skip
    slots: queue.Queue[int] = queue.Queue()
    for slot in range(args.parallel):
        slots.put(slot)
    turns = [0] * args.parallel  # a slot's flights so far (only its holder touches it)
    lock = threading.Lock()  # the printed and appended rows

    def one(n: int, cell: tuple[str, float, str, float]) -> dict:
        autopilot, ts, way, wind = cell
        slot = slots.get()
        try:
            turns[slot] += 1
            instance = SLOT_INSTANCES[slot][turns[slot] % 2]
            keep = None
            if args.keep is not None:
                keep = args.keep / f"{autopilot}-{ts:g}-{way}-{wind:g}-{n + 1}"
            try:
                row = fly(autopilot, ts, way, wind, instance, keep, args.tilt_max)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # one flight's failure is its row (the rig's pytest.fail)
                row = {"error": f"{type(exc).__name__}: {exc}"[:600], "exit": None}
        finally:
            slots.put(slot)
        line = {"autopilot": autopilot, "time_scale": ts,
                "way": way_label(way, args.tilt_max), "wind": wind} | row  # fmt: skip
        with lock:
            print(json.dumps(line), flush=True)
            with (RESULTS / "vs_autopilot.jsonl").open("a") as f:  # kept whatever comes next
                f.write(json.dumps({"commit": commit, **line}) + "\n")
        return line

    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        futures = [pool.submit(one, n, cell) for n, cell in enumerate(plan)]
        try:
            lines = [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            try:
                pool.shutdown(wait=True)  # the flights in the air end first (their finally)
            finally:
                _stop_live()  # also after a second Ctrl-C: no SITL is left running
            raise
    return cells_of(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", type=int, default=3, help="flights per cell")
    ap.add_argument("--autopilots", type=lambda s: s.split(","), default=["px4", "ardupilot"])
    ap.add_argument("--time-scales", type=lambda s: [float(v) for v in s.split(",")],
                    default=[1.0, 2.0])  # fmt: skip
    ap.add_argument("--ways", type=lambda s: s.split(","), default=list(WAYS))
    ap.add_argument("--wind", type=lambda s: [float(v) for v in s.split(",") if v],
                    default=[3.0, 6.0], help="ArduCopter, time scale 1 ('': none)")  # fmt: skip
    ap.add_argument("--wind-only", action="store_true",
                    help="only the wind cells (of --ways among sqp and autopilot)")  # fmt: skip
    ap.add_argument("--tilt-max", type=float, default=None,
                    help="the daemon's roll/pitch bound [deg] (default Table II's 14)")  # fmt: skip
    ap.add_argument("--parallel", type=int, choices=range(1, len(SLOT_INSTANCES) + 1),
                    default=1, metavar="N",
                    help="flights side by side, each in its own SITL (default 1)")  # fmt: skip
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep each flight's bridge.json and recording here")  # fmt: skip
    ap.add_argument(
        "--table-from",
        type=Path,
        default=None,
        metavar="JSONL",
        help="print the table of the rows in JSONL (vs_autopilot.jsonl) and exit",
    )
    args = ap.parse_args()
    if args.table_from is not None:
        rows = [json.loads(x) for x in args.table_from.read_text().splitlines() if x.strip()]
        print(table(cells_of(rows)))
        return
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=HERE).stdout.strip()  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    t0 = time.monotonic()
    results = fly_cells(args, commit)
    elapsed = time.monotonic() - t0
    flights = sum(len(c["flights"]) for c in results)
    print(table(results))
    print(f"{flights} flights, {args.parallel} at a time: {elapsed / 60:.1f} min")
    out = {"machine": machine(), "commit": commit, "window_paper_s": WINDOW,
           "parallel": args.parallel, "elapsed_s": round(elapsed, 1), "cells": results}  # fmt: skip
    (RESULTS / "vs_autopilot.json").write_text(json.dumps(out, indent=2, default=float) + "\n")
    if any(math.isnan(r.get("rms_m", math.nan)) for c in results for r in c["flights"]):
        print("some flights have no tracking figure: see their 'error' or outcome")


if __name__ == "__main__":
    main()

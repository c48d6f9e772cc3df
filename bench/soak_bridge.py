"""Soak of the bridge daemon in service mode against the SITL peer: memory, descriptors, logs.

Two soaks, both flown by a planner that closes a position loop on the vehicle's
LOCAL_POSITION_NED (read on the peer's monitor port) and sends acceleration setpoints
(SET_POSITION_TARGET_LOCAL_NED, 20 Hz) along a slow circle at 1.5 m, as an upstream planner
would:

* ``--hour``: one service-mode flight of ``--minutes`` (default 60). Every 10 s the daemon's
  and the peer's resident memory (VmRSS) and open descriptors (``/proc/PID/fd``) and the size
  of the daemon's log folder are sampled; the table gives the start (the first sample in
  flight), the middle and the end (the last sample before the flight's time limit).
* ``--flights N``: N consecutive service-mode flights of ``--seconds`` each (default 30 of
  8 s), the peer restarted before every ``--restart-every``-th flight (default 5). Each must
  exit 0 with the vehicle landed and disarmed; per flight: the daemon's peak memory and
  descriptors in flight, and the peer's after it.

Writes ``bench/results/soak_bridge_hour.json`` or ``soak_bridge_flights.json``.

    python bench/soak_bridge.py --hour [--minutes 60]        # long run: the time given
    python bench/soak_bridge.py --flights 30 [--seconds 8]   # long run: about 12 min for 30
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from machine_info import machine
from process_figures import folder_bytes, proc_figures
from pymavlink.dialects.v20 import common as M

from firmware_bridge.link import MavLink

RESULTS = Path(__file__).resolve().parent / "results"
#: Planner: PD gains on position [1/s^2, 1/s], the circle's radius [m] and period [s].
KP, KD, RADIUS, PERIOD, ALTITUDE = 1.0, 1.6, 1.0, 60.0, 1.5
#: SET_POSITION_TARGET_LOCAL_NED type mask: accelerations only.
ACCELERATION_ONLY = 0xC3F


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bridge(*args: str, log: Path) -> subprocess.Popen:
    with open(log, "a") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "firmware_bridge", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )


class Peer:
    """The SITL peer with the daemon's port and a monitor port for the planner."""

    def __init__(self, tmp: Path) -> None:
        self.port, self.monitor_port = _port(), _port()
        log = tmp / f"peer-{self.port}.log"
        self.proc = _bridge(
            "sitl",
            "--connect",
            f"udpin:127.0.0.1:{self.port}",
            "--connect",
            f"udpin:127.0.0.1:{self.monitor_port}",
            "--flavor",
            "px4",
            log=log,
        )
        end = time.monotonic() + 30
        while "SITL peer" not in log.read_text():
            if time.monotonic() > end or self.proc.poll() is not None:
                raise RuntimeError(f"the SITL peer did not start: {log.read_text()[-500:]}")
            time.sleep(0.1)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


class Planner(threading.Thread):
    """Acceleration setpoints from a PD loop on the vehicle's position along a slow circle."""

    def __init__(self, setpoint_port: int, monitor_port: int) -> None:
        super().__init__(daemon=True)
        self.out = MavLink(f"udpout:127.0.0.1:{setpoint_port}", 1, 195)
        self.monitor = MavLink(f"udpout:127.0.0.1:{monitor_port}", 1, 190)
        self.stop = threading.Event()
        self.sent = 0
        self.highest = 0.0  # the highest altitude seen [m]

    def run(self) -> None:
        t0 = time.monotonic()
        pos = vel = (0.0, 0.0, 0.0)
        next_beat = 0.0
        while not self.stop.wait(0.05):
            now = time.monotonic()
            if now >= next_beat:  # the monitor link is a GCS: heartbeats keep it served
                self.monitor.mav.heartbeat_send(M.MAV_TYPE_GCS, 8, 0, 0, 4)
                next_beat = now + 1.0
            for m in self.monitor.poll():
                if m.get_type() == "LOCAL_POSITION_NED":
                    pos, vel = (m.x, m.y, m.z), (m.vx, m.vy, m.vz)
                    self.highest = max(self.highest, -m.z)
            w = 2.0 * math.pi / PERIOD
            t = now - t0
            # NED: the circle around the start, ALTITUDE up (z negative).
            ref = (RADIUS * (math.cos(w * t) - 1.0), RADIUS * math.sin(w * t), -ALTITUDE)
            vref = (-RADIUS * w * math.sin(w * t), RADIUS * w * math.cos(w * t), 0.0)
            acc = [KP * (ref[i] - pos[i]) + KD * (vref[i] - vel[i]) for i in range(3)]
            self.out.mav.set_position_target_local_ned_send(
                0,
                1,
                191,
                M.MAV_FRAME_LOCAL_NED,
                ACCELERATION_ONLY,
                0,
                0,
                0,
                0,
                0,
                0,
                acc[0],
                acc[1],
                acc[2],
                0,
                0,
            )
            self.sent += 1

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.out.close()
        self.monitor.close()


def start_flight(
    peer: Peer, logs: Path, seconds: float, tmp: Path
) -> tuple[subprocess.Popen, Planner]:
    sport = _port()
    daemon = _bridge(
        "run",
        "--connect",
        f"udpout:127.0.0.1:{peer.port}",
        "--flavor",
        "px4",
        "--setpoints",
        f"udpin:127.0.0.1:{sport}",
        "--duration",
        f"{seconds:g}",
        "--log-dir",
        str(logs),
        log=tmp / "daemon.log",
    )
    planner = Planner(sport, peer.monitor_port)
    planner.start()
    return daemon, planner


def stage(logs: Path) -> str | None:
    try:
        return json.loads((logs / "bridge.json").read_text()).get("stage")
    except (OSError, ValueError):
        return None


def wait_flying(daemon: subprocess.Popen, logs: Path, timeout: float = 90.0) -> float:
    """Seconds until the daemon reports the flying stage."""
    t0 = time.monotonic()
    while stage(logs) != "flying":
        if daemon.poll() is not None or time.monotonic() - t0 > timeout:
            raise RuntimeError(f"the daemon did not fly (stage {stage(logs)})")
        time.sleep(0.2)
    return time.monotonic() - t0


def hour(minutes: float) -> dict:
    seconds = 60.0 * minutes
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        logs = tmp / "logs"
        peer = Peer(tmp)
        daemon, planner = start_flight(peer, logs, seconds, tmp)
        samples = []
        try:
            wait_flying(daemon, logs)
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds - 5.0 and daemon.poll() is None:
                rss, fds = proc_figures(daemon.pid)
                peer_rss, peer_fds = proc_figures(peer.proc.pid)
                samples.append(
                    {
                        "t_s": round(time.monotonic() - t0, 1),
                        "rss_mib": round(rss, 2),
                        "fds": fds,
                        "log_bytes": folder_bytes(logs),
                        "peer_rss_mib": round(peer_rss, 2),
                        "peer_fds": peer_fds,
                    }
                )
                print(f"  {samples[-1]}", flush=True)
                time.sleep(10.0)
            code = daemon.wait(seconds + 120)
        finally:
            planner.close()
            if daemon.poll() is None:
                daemon.terminate()
                daemon.wait(30)
            peer.stop()
        summary = json.loads((logs / "bridge.json").read_text())
        return {
            "minutes": minutes,
            "exit": code,
            "outcome": summary["outcome"],
            "vehicle": summary.get("vehicle_state"),
            "setpoints_sent": planner.sent,
            "highest_m": round(planner.highest, 2),
            "final_log_bytes": folder_bytes(logs),
            "samples": samples,
        }


def flights(n: int, seconds: float, restart_every: int) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        peer: Peer | None = None
        try:
            for i in range(n):
                if peer is None or i % restart_every == 0:
                    if peer is not None:
                        peer.stop()
                    peer = Peer(tmp)
                logs = tmp / f"flight{i:02d}"
                t0 = time.monotonic()
                daemon, planner = start_flight(peer, logs, seconds, tmp)
                peak_rss, peak_fds = 0.0, 0
                try:
                    wait_flying(daemon, logs)
                    while daemon.poll() is None:
                        try:
                            rss, fds = proc_figures(daemon.pid)
                        except (FileNotFoundError, ProcessLookupError):
                            break
                        peak_rss, peak_fds = max(peak_rss, rss), max(peak_fds, fds)
                        time.sleep(0.5)
                    code = daemon.wait(120)
                finally:
                    planner.close()
                summary = json.loads((logs / "bridge.json").read_text())
                peer_rss, peer_fds = proc_figures(peer.proc.pid)
                row = {
                    "flight": i + 1,
                    "exit": code,
                    "outcome": summary["outcome"],
                    "vehicle": summary.get("vehicle_state"),
                    "wall_s": round(time.monotonic() - t0, 1),
                    "daemon_peak_rss_mib": round(peak_rss, 2),
                    "daemon_peak_fds": peak_fds,
                    "peer_rss_mib": round(peer_rss, 2),
                    "peer_fds": peer_fds,
                    "peer_restarted": i % restart_every == 0,
                    "highest_m": round(planner.highest, 2),
                }
                rows.append(row)
                print(f"  {row}", flush=True)
        finally:
            if peer is not None:
                peer.stop()
    return {"seconds": seconds, "restart_every": restart_every, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--hour", action="store_true", help="one long service-mode flight")
    what.add_argument("--flights", type=int, help="this many consecutive flights")
    ap.add_argument("--minutes", type=float, default=60.0, help="the long flight [min]")
    ap.add_argument("--seconds", type=float, default=8.0, help="each short flight [s]")
    ap.add_argument("--restart-every", type=int, default=5, help="peer restarts (flights)")
    args = ap.parse_args(argv)
    RESULTS.mkdir(exist_ok=True)
    stamp = time.strftime("%Y-%m-%d")
    if args.hour:
        out = {"machine": machine(), "date": stamp, **hour(args.minutes)}
        s = out["samples"]
        picks = {"start": s[0], "middle": s[len(s) // 2], "end": s[-1]}
        print(f"\nmachine: {machine()}; one service-mode flight of {args.minutes:g} min\n")
        print(
            "| point | t [s] | daemon RSS [MiB] | daemon fds | log folder [MB] "
            "| peer RSS [MiB] | peer fds |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|")
        for name, p in picks.items():
            print(
                f"| {name} | {p['t_s']:.0f} | {p['rss_mib']:.1f} | {p['fds']} | "
                f"{p['log_bytes'] / 1e6:.1f} | {p['peer_rss_mib']:.1f} | {p['peer_fds']} |"
            )
        ratio = picks["end"]["rss_mib"] / picks["middle"]["rss_mib"]
        out["end_over_middle_rss"] = round(ratio, 4)
        print(
            f"\nexit {out['exit']}, {out['outcome']}, vehicle {out['vehicle']}, "
            f"highest {out['highest_m']} m; "
            f"daemon RSS end / middle {ratio:.3f}"
        )
        name = "soak_bridge_hour.json"
    else:
        out = {
            "machine": machine(),
            "date": stamp,
            **flights(args.flights, args.seconds, args.restart_every),
        }
        rows = out["rows"]
        good = sum(
            r["exit"] == 0 and r["vehicle"] == "landed and disarmed" and r["highest_m"] > 1.0
            for r in rows
        )
        print(f"\nmachine: {machine()}; {len(rows)} service-mode flights of {args.seconds:g} s\n")
        print(
            "| flight | exit | vehicle | highest [m] | daemon peak RSS [MiB] | daemon fds "
            "| peer RSS [MiB] | peer fds |"
        )
        print("|---:|---:|---|---:|---:|---:|---:|---:|")
        for r in rows:
            print(
                f"| {r['flight']}{' (peer restarted)' if r['peer_restarted'] else ''} | "
                f"{r['exit']} | {r['vehicle']} | {r['highest_m']:.2f} | "
                f"{r['daemon_peak_rss_mib']:.1f} | "
                f"{r['daemon_peak_fds']} | {r['peer_rss_mib']:.1f} | {r['peer_fds']} |"
            )
        print(f"\n{good} of {len(rows)} flights climbed above 1 m and exited 0 landed and disarmed")
        name = "soak_bridge_flights.json"
    (RESULTS / name).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The bridge under attack: parser cost per hostile datagram, and the daemon's CPU and outcome
while a flood hits its port during a flight.

Part 1 (in process): the cost of :func:`firmware_bridge.framing.scan` and of the link's
datagram path for each kind of datagram, p50/p99/max over many repetitions, against a valid
frame in the same run. Part 2 (processes on loopback): the SITL peer flies a 16 s hop with the
daemon listening on ``udpin``, its kernel filter on (the socket connected to the vehicle once
heard: the kernel drops other senders) and off (every datagram read and dropped in user space);
during 10 s of the flight a flooder sends one kind of traffic to
the daemon's port; the daemon's CPU time over that window (from /proc) is compared with a
window of the same flight without traffic, and the flight's outcome and failsafe are read from
``bridge.json``. Targets: 50,000 junk datagrams/s for 10 s with no failsafe; 64 KB datagrams at
100/s under 10 % of one core. Writes ``bench/results/bridge_attacks.json``.

    python bench/bench_bridge_attacks.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine_info import machine

from firmware_bridge import framing
from firmware_bridge.link import MavLink, mavlink2

RESULTS = Path(__file__).resolve().parent / "results"
HOP = "t,x,y,z\n0,0,0,0\n3,0,0,1\n13,1,0,1\n16,0,0,0\n"


def _valid_frame() -> bytes:
    mav = mavlink2.MAVLink(None, 1, 1)
    return bytes(mav.local_position_ned_encode(1, 0, 0, -1, 0, 0, 0).pack(mav))


def datagrams() -> dict[str, bytes]:
    rng = random.Random(1)
    fake = bytes([0xFD, 149, 0, 0, 0, 1, 1]) + (322).to_bytes(3, "little")
    return {
        "valid frame": _valid_frame(),
        "junk (21 B)": bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0]) + bytes(11),
        "0xFE x 1472 (MTU)": b"\xfe" * 1472,
        "0xFE 0xFD alternating 1472 B": b"\xfe\xfd" * 736,
        "random 1472 B": rng.randbytes(1472),
        "crafted headers 1472 B": (fake + b"\x00\x00") * 122,
        "0xFE x 4096 (largest parsed)": b"\xfe" * 4096,
    }


def time_scans(reps: int) -> dict[str, dict[str, float]]:
    out = {}
    for name, d in datagrams().items():
        t = np.empty(reps)
        for i in range(reps):
            t0 = time.perf_counter()
            framing.scan(d, final=True)
            t[i] = time.perf_counter() - t0
        us = t * 1e6
        out[name] = {
            "bytes": len(d),
            "p50_us": float(np.percentile(us, 50)),
            "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()),
        }
    return out


def time_oversize(reps: int) -> dict[str, float]:
    """A 64 KB datagram through the link: received and dropped unread."""
    rx = MavLink("udpin:127.0.0.1:0", 1, 191)
    port = rx.local_address[1]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    big = b"\xfe" * 65000
    t = np.empty(reps)
    for i in range(reps):
        tx.sendto(big, ("127.0.0.1", port))
        time.sleep(0.0005)
        t0 = time.perf_counter()
        rx.poll(budget=0.01)
        t[i] = time.perf_counter() - t0
    assert rx.counters["oversize"] >= reps * 0.9
    rx.close()
    tx.close()
    us = t * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}  # fmt: skip


FLOODER = """
import socket, sys, time
port, rate, seconds, kind = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
payload = {"junk": bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0]) + bytes(11),
           "mtu": b"\\xfe" * 1472, "64k": b"\\xfe" * 65000,
           "frames": bytes.fromhex(sys.argv[5]) if len(sys.argv) > 5 else b""}[kind]
start = time.monotonic(); sent = 0
while (now := time.monotonic()) - start < seconds:
    due = int((now - start) * rate)
    while sent < due:
        try:
            s.sendto(payload, ("127.0.0.1", port)); sent += 1
        except OSError:
            sent += 1
    time.sleep(0.0005)
print(sent)
"""


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stage(log_dir: Path) -> str | None:
    try:
        return json.loads((log_dir / "bridge.json").read_text())["stage"]
    except (OSError, ValueError, KeyError):
        return None


def _foreign_frame() -> str:
    """A valid HEARTBEAT from another system (sysid 200): CRC-checked and decoded in user
    space, then dropped as not the vehicle's."""
    mav = mavlink2.MAVLink(None, 200, 1)
    return bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)).hex()


def flood_flight(
    kind: str | None, rate: float, seconds: float, kernel_filter: bool = True
) -> dict[str, object]:
    """One flight with ``kind`` traffic at ``rate``/s for ``seconds`` into the daemon's port
    (None: no traffic), the daemon's kernel filter on or off. CPU of the daemon over the
    window, outcome of the flight."""
    tmp = Path(tempfile.mkdtemp(prefix="rtalloc-attack-"))
    (tmp / "hop.csv").write_text(HOP)
    config = tmp / "bridge.toml"
    config.write_text(f"[bridge]\nudp_kernel_filter = {str(kernel_filter).lower()}\n")
    port = _free_port()
    py = [sys.executable, "-m", "firmware_bridge"]
    daemon = subprocess.Popen(
        [*py, "run", "--connect", f"udpin:127.0.0.1:{port}", "--trajectory",
         str(tmp / "hop.csv"), "--log-dir", str(tmp / "logs"), "--config", str(config)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(0.5)
    peer = subprocess.Popen(
        [*py, "sitl", "--connect", f"udpout:127.0.0.1:{port}", "--flavor", "px4"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        end = time.monotonic() + 30
        while _stage(tmp / "logs") != "flying" and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.0)
        c0, t0 = _cpu_seconds(daemon.pid), time.monotonic()
        sent = 0
        if kind is not None:
            flood = subprocess.run(
                [sys.executable, "-c", FLOODER, str(port), str(rate), str(seconds), kind,
                 _foreign_frame()],
                capture_output=True, text=True, check=True,
            )  # fmt: skip
            sent = int(flood.stdout)
        else:
            time.sleep(seconds)
        c1, t1 = _cpu_seconds(daemon.pid), time.monotonic()
        daemon.communicate(timeout=60)
    finally:
        for p in (daemon, peer):
            if p.poll() is None:
                p.kill()
            p.wait()
    s = json.loads((tmp / "logs" / "bridge.json").read_text())
    link = s["link"]
    return {
        "traffic": kind or "none",
        "kernel_filter": kernel_filter,
        "rate_per_s": rate if kind else 0.0,
        "sent": sent,
        "daemon_cpu_percent": 100.0 * (c1 - c0) / (t1 - t0),
        "outcome": s["outcome"],
        "failsafe_reason": s["failsafe_reason"],
        "vehicle_state": s["vehicle_state"],
        "dropped_other_source": link.get("other_source", 0),
        "dropped_oversize": link.get("oversize", 0),
        "bad_frame": link.get("bad_frame", 0),
        "loop_missed": s["loop"]["missed"] if s["loop"] else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, 4 s floods")
    args = ap.parse_args()
    reps = 2000 if args.quick else 20000
    seconds = 4.0 if args.quick else 10.0
    print(f"machine: {machine()}")
    scans = time_scans(reps)
    print(f"\nframing.scan per datagram ({reps} repetitions)")
    print(f"{'datagram':<30} {'bytes':>6} {'p50 us':>8} {'p99 us':>8} {'max us':>8}")
    for name, r in scans.items():
        print(
            f"{name:<30} {r['bytes']:>6} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:8.1f}"
        )
    over = time_oversize(min(reps, 2000))
    print(f"{'64 KB datagram, link poll':<30} {65000:>6} {over['p50_us']:8.1f} "
          f"{over['p99_us']:8.1f} {over['max_us']:8.1f}  (dropped unread)")  # fmt: skip
    flights = [
        flood_flight(None, 0.0, seconds),
        *(flood_flight(kind, rate, seconds, kf) for kind, rate in
          (("junk", 50_000.0), ("frames", 50_000.0), ("mtu", 1_400_000 / 1472), ("64k", 100.0))
          for kf in (True, False)),
    ]  # fmt: skip
    print(f"\nflights with traffic into the daemon's port for {seconds:.0f} s")
    print(f"{'traffic':<8} {'filter':<7} {'rate/s':>9} {'sent':>8} {'daemon CPU %':>12} "
          f"{'outcome':<16} {'failsafe':<10} {'vehicle':<20} {'missed':>6}")  # fmt: skip
    for f in flights:
        flt = "kernel" if f["kernel_filter"] else "user"
        print(f"{f['traffic']:<8} {flt:<7} {f['rate_per_s']:>9.0f} {f['sent']:>8} "
              f"{f['daemon_cpu_percent']:>12.1f} {f['outcome']:<16} "
              f"{f['failsafe_reason']!s:<10} {f['vehicle_state']:<20} "
              f"{f['loop_missed']:>6}")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "bridge_attacks.json"
    out.write_text(json.dumps({"machine": machine(), "scan": scans, "oversize_poll": over,
                               "flights": flights}, indent=2) + "\n")  # fmt: skip
    print(f"\nwritten {out}")


if __name__ == "__main__":
    main()

"""What the daemon's receive path costs per flight-loop tick on PX4's onboard link.

The PX4 v1.15 SITL session of ``tests/data/px4-offboard-flight.pcap.gz`` (about 24 kB/s in 30
kinds of message, of which the daemon reads a few) is replayed over loopback UDP into a
:class:`~firmware_bridge.link.MavLink`, tick by tick of the daemon's 50 Hz loop (the datagrams
PX4 sent in each 20 ms of the capture), and each tick's ``poll()`` plus the
:class:`~firmware_bridge.vehicle.StateFilter`'s digest of what it returned is timed. Two ways in
one run, interleaved tick by tick so that the machine's noise falls on both alike: every frame
decoded (as before), and only the ids the daemon reads decoded
(:attr:`~firmware_bridge.link.MavLink.decode_ids`; the others CRC-checked, counted and logged).
The counters of both are compared: they must be equal. Writes ``bench/results/receive.json``.

    python bench/bench_receive.py [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from machine_info import machine

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from captures import PX4_PCAP, read_pcap  # noqa: E402  (the tests' capture reader)

from firmware_bridge.link import MavLink  # noqa: E402
from firmware_bridge.vehicle import StateFilter  # noqa: E402

RESULTS = HERE / "results"
logging.getLogger("firmware_bridge").setLevel(logging.ERROR)  # the replay's EVENTs
TICK = 0.02


def _ticks() -> list[list[bytes]]:
    pk = [p for p in read_pcap(PX4_PCAP) if p.proto == 17 and p.src[1] == 14580]
    t0 = pk[0].time
    ticks: list[list[bytes]] = [[] for _ in range(int((pk[-1].time - t0) / TICK) + 1)]
    for p in pk:
        ticks[int((p.time - t0) / TICK)].append(p.payload)
    return ticks


class _Side:
    def __init__(self, decode_ids: frozenset[int] | None, clock: list[float]) -> None:
        self.link = MavLink("udpin:127.0.0.1:0", 1, 191, kernel_filter=False)
        self.link.decode_ids = decode_ids
        self.state = StateFilter(lambda: clock[0])
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = self.link.local_address
        self.times: list[float] = []

    def tick(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.sender.sendto(d, self.addr)
        t = time.perf_counter()
        for m in self.link.poll(budget=1.0):
            self.state.digest(m, self.link.last_source)
        self.times.append(time.perf_counter() - t)

    def close(self) -> None:
        self.link.close()
        self.sender.close()


def run(repeat: int) -> dict:
    ticks = _ticks()
    clock = [0.0]
    every, wanted = _Side(None, clock), _Side(StateFilter.message_ids(), clock)
    for _ in range(repeat):
        for k, tick in enumerate(ticks):
            clock[0] += TICK
            pair = (every, wanted) if k % 2 else (wanted, every)
            for side in pair:
                side.tick(tick)
    counters = {n: dict(s.link.counters) for n, s in (("every", every), ("wanted", wanted))}
    for side in (every, wanted):
        side.close()

    def row(side: _Side) -> dict:
        us = np.array(side.times) * 1e6
        return {
            "p50_us": round(float(np.percentile(us, 50)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
            "max_us": round(float(us.max()), 1),
        }

    a, b = row(every), row(wanted)
    datagrams = sum(len(t) for t in ticks)
    return {
        "machine": machine(),
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
        ).stdout.strip(),
        "ticks": len(ticks) * repeat,
        "datagrams_per_tick": round(datagrams / len(ticks), 1),
        "decode_every_frame": a,
        "decode_read_ids_only": b,
        "p99_ratio": round(a["p99_us"] / b["p99_us"], 2),
        "counters_equal": counters["every"] == counters["wanted"],
        "counters": counters["wanted"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="replays of the whole capture")
    args = ap.parse_args()
    r = run(args.repeat)
    print(f"{r['machine']}; {r['ticks']} ticks, {r['datagrams_per_tick']} datagrams a tick")
    print("| receive path per 50 Hz tick | p50 [us] | p99 [us] | max [us] |")
    print("|---|---:|---:|---:|")
    for name, key in (("every frame decoded", "decode_every_frame"),
                      ("only the ids read decoded", "decode_read_ids_only")):  # fmt: skip
        x = r[key]
        print(f"| {name} | {x['p50_us']} | {x['p99_us']} | {x['max_us']} |")
    print(f"p99 ratio {r['p99_ratio']}x; counters equal: {r['counters_equal']}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "receive.json").write_text(json.dumps(r, indent=2) + "\n")
    if not r["counters_equal"]:
        raise SystemExit("counters differ between the two ways")


if __name__ == "__main__":
    main()

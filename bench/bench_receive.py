"""What the daemon's receive path costs per flight-loop tick on PX4's onboard link.

The PX4 v1.15 SITL session of ``tests/data/px4-offboard-flight.pcap.gz`` (about 24 kB/s in 30
kinds of message, of which the daemon reads a few) is replayed over loopback UDP into a
:class:`~firmware_bridge.link.MavLink`, tick by tick of the daemon's 50 Hz loop (the datagrams
PX4 sent in each 20 ms of the capture), and each tick's ``poll()`` plus the
:class:`~firmware_bridge.vehicle.StateFilter`'s digest of what it returned is timed. Three ways
in one run, interleaved tick by tick so that the machine's noise falls on all alike: every frame
decoded, only the ids the daemon reads decoded
(:attr:`~firmware_bridge.link.MavLink.decode_ids`; the others CRC-checked, counted and logged),
both with the Python frame scan (``framing.scan_python``), and the daemon's way: only the ids
read decoded, with the compiled scan (``firmware_bridge._framing_native``). The counters of all
three are compared: they must be equal. Writes ``bench/results/receive.json``.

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

from firmware_bridge import framing  # noqa: E402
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
    def __init__(
        self, decode_ids: frozenset[int] | None, clock: list[float], compiled: bool
    ) -> None:
        self.compiled = compiled
        self.link = MavLink("udpin:127.0.0.1:0", 1, 191, kernel_filter=False)
        self.link.decode_ids = decode_ids
        self.state = StateFilter(lambda: clock[0])
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = self.link.local_address
        self.times: list[float] = []

    def tick(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.sender.sendto(d, self.addr)
        framing._scanner = _COMPILED if self.compiled else None  # framing.scan's choice
        t = time.perf_counter()
        for m in self.link.poll(budget=1.0):
            self.state.digest(m, self.link.last_source)
        self.times.append(time.perf_counter() - t)

    def close(self) -> None:
        self.link.close()
        self.sender.close()


#: The compiled scanner (the tick of a side that scans in Python sets framing's to None).
_COMPILED = framing._compiled


def run(repeat: int) -> dict:
    if _COMPILED is None:
        raise SystemExit(framing._NOT_BUILT)
    ticks = _ticks()
    clock = [0.0]
    ids = StateFilter.message_ids()
    sides = {
        "every": _Side(None, clock, compiled=False),
        "wanted": _Side(ids, clock, compiled=False),
        "compiled": _Side(ids, clock, compiled=True),
    }
    order = list(sides.values())
    try:
        for _ in range(repeat):
            for k, tick in enumerate(ticks):
                clock[0] += TICK
                for side in order[k % 3 :] + order[: k % 3]:  # each first in turn
                    side.tick(tick)
    finally:
        framing._scanner = framing._compiled if framing.NATIVE_SCAN else None
    counters = {n: dict(s.link.counters) for n, s in sides.items()}
    for side in order:
        side.close()

    def row(side: _Side) -> dict:
        us = np.array(side.times) * 1e6
        return {
            "p50_us": round(float(np.percentile(us, 50)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
            "max_us": round(float(us.max()), 1),
        }

    a, b, c = (row(sides[n]) for n in ("every", "wanted", "compiled"))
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
        "decode_read_ids_only_compiled_scan": c,
        "p99_ratio": round(a["p99_us"] / b["p99_us"], 2),
        "p99_ratio_compiled_scan": round(b["p99_us"] / c["p99_us"], 2),
        "counters_equal": counters["every"] == counters["wanted"] == counters["compiled"],
        "counters": counters["compiled"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="replays of the whole capture")
    args = ap.parse_args()
    r = run(args.repeat)
    print(f"{r['machine']}; {r['ticks']} ticks, {r['datagrams_per_tick']} datagrams a tick")
    print("| receive path per 50 Hz tick | p50 [us] | p99 [us] | max [us] |")
    print("|---|---:|---:|---:|")
    for name, key in (("every frame decoded, Python scan", "decode_every_frame"),
                      ("only the ids read decoded, Python scan", "decode_read_ids_only"),
                      ("only the ids read decoded, compiled scan",
                       "decode_read_ids_only_compiled_scan")):  # fmt: skip
        x = r[key]
        print(f"| {name} | {x['p50_us']} | {x['p99_us']} | {x['max_us']} |")
    print(f"p99 ratios: read ids only {r['p99_ratio']}x, then the compiled scan "
          f"{r['p99_ratio_compiled_scan']}x; counters equal: {r['counters_equal']}")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "receive.json").write_text(json.dumps(r, indent=2) + "\n")
    if not r["counters_equal"]:
        raise SystemExit("counters differ between the two ways")


if __name__ == "__main__":
    main()

"""How ArduCopter SITL dates its TIMESYNC answers, by what the request is sent with.

ArduPilot's answer (tc1) is the request's estimated arrival: the port's last read less the
request's nominal 30 bytes and every byte still buffered after it, at the port's nominal baud
(SERIAL0_BAUD, 115,200 on SITL's TCP port, where bytes take no time). A request is sent alone,
2 ms before a setpoint (the daemon's order before this benchmark), right after a setpoint (the
daemon's order now), and followed by 150 bytes at once, in turn, on one ArduCopter SITL over
TCP. For each answer, its lower bound on the offset (``sent - tc1``) against the median of the
requests sent alone, and whether it is provably wrong: above the smallest upper bound
(``received - tc1``) of the answers within 0.5 s, bare and with the flavor's allowance
(:attr:`firmware_bridge.flavors.Flavor.timesync_early`, 2.6 ms). A wrong lower bound makes the
daemon's ages read younger than they are, or the answer refused. Writes
``bench/results/timesync_dating.json``.

    python bench/bench_timesync_dating.py [--requests 200]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from machine_info import machine
from pymavlink.dialects.v20 import common as mavlink

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from autopilot_rig import start_arducopter  # noqa: E402  (the tests' rig)

from firmware_bridge.flavors import ARDUPILOT  # noqa: E402

RESULTS = HERE / "results"
#: How far apart answers may be to compare their bounds (the clock's rate aside) [s].
NEIGHBOURS = 0.5


class Link:
    """A TCP client of SITL's serial 0, sending frames and collecting TIMESYNC answers."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink.MAVLink(None, 1, 191)
        self.rx = mavlink.MAVLink(None, 255, 190)
        self.rx.robust_parsing = True
        #: ts1 -> (kind, sent, received, tc1 [s])
        self.requests: dict[int, list] = {}

    def frame(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256  # each frame its own sequence number
        return buf

    def setpoint(self, times: int = 1) -> None:
        msg = self.mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.3)
        self.sock.sendall(b"".join(self.frame(msg) for _ in range(times)))

    def request(self, kind: str) -> None:
        now = time.monotonic()
        ts1 = int(now * 1e9)
        self.requests[ts1] = [kind, now]
        self.sock.sendall(self.frame(self.mav.timesync_encode(0, ts1)))

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                time.sleep(0.0002)
                continue
            now = time.monotonic()
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 in self.requests:
                    self.requests[m.ts1] += [now, m.tc1 * 1e-9]


def _patterns(link: Link) -> dict[str, Callable[[], None]]:
    def before() -> None:
        link.request("2 ms before a setpoint (before)")
        time.sleep(0.002)
        link.setpoint()

    def after() -> None:
        link.setpoint()
        link.request("right after a setpoint (now)")

    def followed() -> None:
        link.request("150 bytes after it")
        link.setpoint(3)

    return {
        "alone": lambda: link.request("alone"),
        "2 ms before a setpoint (before)": before,
        "right after a setpoint (now)": after,
        "150 bytes after it": followed,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--requests", type=int, default=200, help="of each kind")
    args = ap.parse_args()
    early = ARDUPILOT.timesync_early
    with tempfile.TemporaryDirectory() as tmp:
        sitl = start_arducopter(Path(tmp), instance=7)
        try:
            link = Link(int(sitl.daemon_url.rpartition(":")[2]))
            link.pump(8.0)  # booted, streaming
            patterns = _patterns(link)
            for i in range(args.requests * len(patterns)):
                list(patterns.values())[i % len(patterns)]()
                link.pump(0.02 + 0.01 * (i % 7) / 7)  # about a 50 Hz tick, not in step
            link.pump(0.2)
        finally:
            sitl.stop()
    answered = [r for r in link.requests.values() if len(r) == 4]
    bounds = [(kind, sent - tc1, received - tc1, sent) for kind, sent, received, tc1 in answered]

    def smallest_upper(t: float) -> float:
        return min(hi for _, _, hi, s in bounds if abs(s - t) <= NEIGHBOURS)

    ref = statistics.median(lo for kind, lo, _, _ in bounds if kind == "alone")
    rows = []
    for kind in patterns:
        mine = [(lo, smallest_upper(s)) for k, lo, _, s in bounds if k == kind]
        above = [1e3 * (lo - ref) for lo, _ in mine]
        rows.append({
            "request": kind,
            "answers": len(mine),
            "above_alone_p50_ms": round(statistics.median(above), 2),
            "above_alone_max_ms": round(max(above), 2),
            "wrong_bare": sum(lo > hi for lo, hi in mine),
            "wrong_with_allowance": sum(lo - early > hi for lo, hi in mine),
        })  # fmt: skip
    print(f"{'request':34s} {'n':>4s}  lower bound above alone p50 / max [ms]  "
          f"wrong: bare / with {early * 1e3:.1f} ms")  # fmt: skip
    for r in rows:
        print(f"{r['request']:34s} {r['answers']:4d}  {r['above_alone_p50_ms']:+14.2f} / "
              f"{r['above_alone_max_ms']:+6.2f}  {r['wrong_bare']:13d} / "
              f"{r['wrong_with_allowance']}")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": machine(), "allowance_ms": early * 1e3, "rows": rows}
    (RESULTS / "timesync_dating.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()

"""The vehicle's own positions and attitude targets, read on another port of the autopilot by a
process of their own (``bench/bench_vs_autopilot.py`` starts one per flight).

A reader inside the process that streams the targets fell seconds behind PX4's onboard link and
received ArduCopter's positions in bursts seconds late, which reads as tracking error that is
not there; this one only reads. It asks its own link for LOCAL_POSITION_NED and ATTITUDE_TARGET
at 50 Hz (SET_MESSAGE_INTERVAL, every 5 s), keeps each sample with the vehicle's own
``time_boot_ms``, and on SIGTERM or SIGINT writes them to ``OUT`` (npz: ``position`` rows of
``time_boot_ms, x, y, z`` in NED [ms, m]; ``attitude_target`` rows of ``time_boot_ms, w, x, y,
z, thrust``) and exits 0. Parameters given as ``NAME=VALUE`` after ``OUT`` (ArduCopter's
``SIM_WIND_*``) are set first, each until the autopilot echoes its value.

    python bench/position_recorder.py URL OUT.npz [NAME=VALUE ...]
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil

M = mavutil.mavlink
#: The messages asked for, and their rate [Hz].
STREAMS = ((M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0), (M.MAVLINK_MSG_ID_ATTITUDE_TARGET, 50.0))
#: How often the streams are asked for again [s] (a reboot or another client may change them).
ASK_EVERY = 5.0


def _set_params(conn: mavutil.mavfile, params: dict[str, float]) -> None:
    """PARAM_SET until each is echoed with its value (ArduCopter answers with PARAM_VALUE)."""
    for name, value in params.items():
        for _ in range(20):
            conn.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None and m.param_id == name and abs(m.param_value - value) < 1e-4:
                break
        else:
            sys.exit(f"parameter {name} not set")


def main(argv: list[str]) -> int:
    url, out = argv[0], Path(argv[1])
    params = {k: float(v) for k, v in (a.split("=", 1) for a in argv[2:])}
    conn = mavutil.mavlink_connection(url, source_system=254, source_component=190)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    if params:
        _set_params(conn, params)
    print("recording", flush=True)
    pos: list[tuple[float, ...]] = []
    att: list[tuple[float, ...]] = []
    asked = beat = 0.0
    while not stop:
        now = time.monotonic()
        if now - beat >= 1.0:
            conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            beat = now
        if now - asked >= ASK_EVERY:
            for msg_id, hz in STREAMS:
                conn.mav.command_long_send(
                    1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0
                )
            asked = now
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is None or m.get_srcComponent() != 1:
            continue
        kind = m.get_type()
        if kind == "LOCAL_POSITION_NED":
            pos.append((m.time_boot_ms, m.x, m.y, m.z))
        elif kind == "ATTITUDE_TARGET":
            att.append((m.time_boot_ms, *m.q, m.thrust))
    np.savez(
        out,
        position=np.array(pos, dtype=np.float64).reshape(-1, 4),
        attitude_target=np.array(att, dtype=np.float64).reshape(-1, 6),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The daemon as a process under a hostile world: signal bursts, SIGKILL, a full disk, an
unwritable log folder and a junk flood at 50,000 datagrams/s. Floods are bounded in count and
time and go to loopback only."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_rig import HOP, M, expect, finish, read_tlog, stage_of, start_hop, start_udpin_hop

from firmware_bridge.flavors import PX4
from firmware_bridge.flightlog import read_flight_log

pytestmark = pytest.mark.e2e


def _summary(tmp):
    return json.loads((tmp / "logs" / "bridge.json").read_text())


def test_a_burst_of_signals_cannot_cut_the_landing_or_the_logs(rig) -> None:
    d, mon, tmp = start_hop(rig, "px4")
    expect(mon, d, lambda m: stage_of(tmp) == "flying" and m.altitude() > 0.5, tmp)
    for _ in range(25):  # the operator leans on Ctrl-C, a supervisor sends SIGTERMs
        d.send_signal(signal.SIGTERM if _ % 2 else signal.SIGINT)
        time.sleep(0.004)
    code, out = finish(d, 40)
    assert code == 0, out  # not -15: the handlers stayed until the logs were written
    s = _summary(tmp)
    assert s["outcome"] == "signal" and s["stage"] == "done"
    assert s["vehicle_state"] in ("landing", "landed and disarmed")
    assert np.load(tmp / "logs" / "bridge.npz")["t"].size > 50
    assert mon.wait_until(lambda m: m.in_mode(PX4.land_mode), 5)


def test_sigkill_leaves_readable_logs_up_to_the_kill_and_the_next_flight_its_own(rig) -> None:
    d, mon, tmp = start_hop(rig, "px4")
    expect(mon, d, lambda m: stage_of(tmp) == "flying", tmp)
    time.sleep(3.2)
    killed_at = time.time()
    d.kill()
    d.wait(5)
    log = read_flight_log(tmp / "logs")  # bridge.npz was never written: the chunks
    assert not (tmp / "logs" / "bridge.npz").exists()
    # A chunk a second, written a step per tick (about 22 ticks, 0.44 s at 50 Hz): on disk,
    # all but the last second and a half.
    assert log["t"].size >= 80 and log["t"][-1] > 3.2 - 1.5
    assert _summary(tmp)["stage"] == "flying"  # bridge.json says how far it got
    msgs = read_tlog(tmp / "logs" / "bridge.tlog")
    last = max(m._timestamp for m in msgs)
    assert killed_at - last < 0.5  # the tlog is flushed every 0.1 s
    # A service restarted into the same folder (systemd, /var/log/rtalloc): the next flight's
    # log holds its own rows only, and the killed flight's chunks stay readable.
    d2, _, _ = start_hop(rig, "px4")
    code, out = finish(d2, 60)
    assert code == 0, out
    second, s = read_flight_log(tmp / "logs"), _summary(tmp)
    steps = s["loop"]["steps"]
    assert second["t"].size == steps and np.all(np.diff(second["t"]) > 0)
    assert second["t"][0] < 0.05  # from this flight's start, not the killed one's
    aside = tmp / "logs" / "bridge.chunks.1"
    assert any(str(aside) in e for _, e in s["events"])
    earlier = read_flight_log(aside)
    assert earlier["t"].size >= log["t"].size and np.array_equal(
        earlier["t"][: log["t"].size], log["t"]
    )
    assert json.loads((aside / "bridge.json").read_text())["stage"] == "flying"


def test_full_disk_degrades_logging_and_the_flight_goes_on(rig) -> None:
    """RLIMIT_FSIZE makes every write past 64 KB fail with EFBIG, as a full disk would."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))

    peer, daemon, _, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    _, port, _ = peer("px4")
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--trajectory", str(tmp / "hop.csv"),
               preexec_fn=limit)  # fmt: skip
    code, out = finish(d, 60)
    assert code == 0, out
    s = _summary(tmp)
    assert s["outcome"] == "trajectory done" and s["vehicle_state"] == "landed and disarmed"
    assert s["link"]["log_error"] >= 1  # the tlog hit the limit and was disabled
    assert (tmp / "logs" / "bridge.tlog").stat().st_size <= 64_000


@pytest.mark.parametrize("where", ["under a file", "under /proc", "a file"])
def test_unusable_log_folder_is_refused_at_start(rig, tmp_path, where) -> None:
    """A wrong setting at start: one line, exit 2, and the vehicle never hears from us."""
    peer, _, monitor, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    _, port, mport = peer("px4")
    mon = monitor(mport)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    log_dir = {"under a file": blocker / "logs", "under /proc": Path("/proc/rtalloc-logs"),
               "a file": blocker}[where]  # fmt: skip
    d = subprocess.Popen(
        [sys.executable, "-m", "firmware_bridge", "run", "--connect", f"udpout:127.0.0.1:{port}",
         "--trajectory", str(tmp / "hop.csv"), "--log-dir", str(log_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    code, out = finish(d, 30)
    assert code == 2, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: log folder"), out
    assert "Traceback" not in out
    assert mon.wait_until(lambda m: "HEARTBEAT" in m.last, timeout=5.0)  # 1 Hz heartbeats
    assert mon.last["HEARTBEAT"].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED == 0


FLOOD = """
import socket, sys, time
port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
junk = [bytes([0xFD, 9, 0, 0, i, 1, 1, 0, 0, 0]) + bytes(11) for i in range(256)]
start = time.monotonic(); sent = 0
while (now := time.monotonic()) - start < seconds:
    due = int((now - start) * rate)
    while sent < due:
        s.sendto(junk[sent & 255], ("127.0.0.1", port)); sent += 1
    time.sleep(0.0005)
print(sent)
"""


def test_junk_flood_at_50k_datagrams_per_second_does_not_disturb_the_flight(rig) -> None:
    d, _, _, tmp, dport = start_udpin_hop(rig)
    # From the moment the vehicle is heard (the set-up starts right after): before it, nothing
    # filters a flood, and a flood then can only delay the connection (a safe refusal).
    end = time.monotonic() + 60.0
    while stage_of(tmp) in (None, "connecting") and time.monotonic() < end and d.poll() is None:
        time.sleep(0.02)
    assert stage_of(tmp) not in (None, "connecting")
    flood = subprocess.Popen(
        [sys.executable, "-c", FLOOD, str(dport), "50000", "10"], stdout=subprocess.PIPE, text=True
    )
    try:
        code, out = finish(d, 90)
    finally:
        sent = int(flood.communicate(timeout=30)[0])
    assert sent > 100_000  # the flood ran (its speed is the flooder's, not under test)
    assert code == 0, out
    s = _summary(tmp)
    assert s["outcome"] == "trajectory done" and s["failsafe_reason"] is None
    # The guarantee: once the vehicle is heard, the socket is connected to it and the kernel
    # drops every other sender's datagrams, so the daemon reads (almost) none of the flood:
    # only what was queued before the lock could reach it, and it drops those itself.
    read = s["link"].get("other_source", 0) + s["link"].get("bad_frame", 0)
    assert read < 0.01 * sent, (read, sent)

"""End to end over loopback: the SITL peer and the bridge daemon as separate processes.

Each test starts ``python -m firmware_bridge sitl`` and ``... run`` and watches the vehicle
through a third, monitoring link to the peer, as a ground station would.
"""

from __future__ import annotations

import json
import random
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import premise
import pytest
from bridge_rig import (
    DEG,
    HOP,
    M,
    MavLink,
    assert_tracking,
    check_setpoints,
    expect,
    finish,
    free_port,
    read_tlog,
    spawn,
    stage_of,
    start_hop,
    start_udpin_hop,
)

from firmware_bridge.flavors import ARDUPILOT, PX4

pytestmark = pytest.mark.e2e


def test_px4_flies_the_time_scaled_paper_trajectory(rig) -> None:
    peer, daemon, _, tmp = rig
    _, port, _ = peer("px4")
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--time-scale", "5")
    code, out = finish(d)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    assert summary["hover_fraction"] == pytest.approx(0.3186, abs=1e-3)
    log = np.load(tmp / "logs" / "bridge.npz")
    err = log["position_ref"] - log["position"]
    # Measured here: RMS 0.017 m in x on the 1/25-size path (peak acceleration unchanged).
    assert_tracking(err, 0.06)
    worst = float(np.max(np.abs(err)))
    if premise.bounded("paper path max error < 0.2 m", worst < 0.2, f"{worst:.3f} m"):
        assert worst < 0.2
    assert np.abs(log["zeta"][:, 1]).max() == pytest.approx(14 * DEG)  # the bound was active
    msgs = read_tlog(tmp / "logs" / "bridge.tlog")
    assert check_setpoints(msgs) > 900
    assert any(m.get_type() == "COMMAND_LONG" and m.command == 21 for m in msgs)  # LAND


def test_px4_flies_the_tilt_limited_baseline(rig) -> None:
    """The PX4-style baseline through the same daemon: every setpoint inside Table II, the tilt
    of every reference within 14 deg, the flight summary naming the allocator."""
    peer, daemon, _, tmp = rig
    _, port, _ = peer("px4")
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--time-scale", "5", "--allocator",
               "tilt-limited")  # fmt: skip
    code, out = finish(d)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    assert any(e.startswith("allocator ready: tilt-limited") for _, e in summary["events"])
    metrics = json.loads((tmp / "logs" / "metrics.json").read_text())
    entry = next(iter(metrics["methods"].values())) if "methods" in metrics else metrics
    assert "tilt-limited" in json.dumps(entry)
    log = np.load(tmp / "logs" / "bridge.npz")
    z = log["zeta"]
    tilt = np.arccos(np.cos(z[:, 0]) * np.cos(z[:, 1]))
    assert tilt.max() <= 14 * DEG + 1e-9 and tilt.max() > 13 * DEG  # the limit was reached
    err = log["position_ref"] - log["position"]
    assert_tracking(err, 0.1)
    assert check_setpoints(read_tlog(tmp / "logs" / "bridge.tlog")) > 900


def test_ardupilot_sets_raw_thrust_and_flies(rig) -> None:
    peer, daemon, _, tmp = rig
    _, port, _ = peer("ardupilot")
    d = daemon("ardupilot", f"udpout:127.0.0.1:{port}", "--time-scale", "10")
    code, out = finish(d)
    assert code == 0, out
    msgs = read_tlog(tmp / "logs" / "bridge.tlog")
    sets = [m for m in msgs if m.get_type() == "PARAM_SET"]
    assert sets and str(sets[0].param_id) == "GUID_OPTIONS" and int(sets[0].param_value) & 8
    modes = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert modes and int(modes[0].param2) == 20  # GUIDED_NOGPS
    assert check_setpoints(msgs) > 400
    log = np.load(tmp / "logs" / "bridge.npz")
    err = log["position_ref"] - log["position"]
    assert_tracking(err, 0.06)


def test_daemon_killed_px4_peer_lands(rig) -> None:
    d, mon, tmp = start_hop(rig, "px4")
    expect(mon, d, lambda m: m.in_mode(PX4.offboard_mode) and m.altitude() > 0.5, tmp)
    d.kill()
    mon.modes.clear()
    mon.pump(2.5)  # COM_OF_LOSS_T is 1 s
    assert mon.modes[-1] == PX4.land_mode
    mon.pump(4.0)
    hb = mon.last["HEARTBEAT"]
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # landed and disarmed
    assert mon.last["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_daemon_killed_ardupilot_peer_levels_and_holds(rig) -> None:
    d, mon, tmp = start_hop(rig, "ardupilot")
    expect(mon, d, lambda m: m.altitude() > 0.8, tmp)
    d.kill()
    mon.pump(4.5)  # GUID_TIMEOUT is 3 s
    att = mon.last["ATTITUDE"]
    assert mon.modes[-1] == ARDUPILOT.offboard_mode  # stays in GUIDED_NOGPS
    assert abs(att.roll) < 1 * DEG and abs(att.pitch) < 1 * DEG
    assert abs(mon.last["LOCAL_POSITION_NED"].vz) < 0.2 and mon.altitude() > 0.3


def test_position_stream_stopped_triggers_the_daemon_failsafe(rig) -> None:
    d, mon, tmp = start_hop(rig, "px4")
    expect(mon, d, lambda m: m.in_mode(PX4.offboard_mode), tmp)
    mon.pump(1.0)
    # The peer's fault injection (like the real SITLs' SIM_* parameters): no more positions.
    mon.link.mav.param_set_send(1, 1, b"SIM_POS_BLOCK", 1, M.MAV_PARAM_TYPE_INT32)
    assert mon.wait_until(lambda m: m.in_mode(PX4.land_mode))  # handed over to LAND
    code, out = finish(d, 40)
    assert code == 3, out  # flight aborted, vehicle secured
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "failsafe"
    # The age bound (max_state_age 0.25 s) fires before the arrival timeout (0.5 s), within
    # one tick of the last position growing older than it.
    reason = summary["failsafe_reason"]
    assert reason.startswith("state unusable: state 0.2"), reason
    assert "bound 0.25 s; age by timesync" in reason, reason
    assert summary["vehicle_state"] == "landed and disarmed"


def test_sigterm_stops_streaming_lands_and_exits_cleanly(rig) -> None:
    peer, daemon, monitor, tmp = rig
    _, port, mport = peer("px4")
    mon = monitor(mport)
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--time-scale", "5")
    expect(mon, d, lambda m: m.in_mode(PX4.offboard_mode), tmp)
    # 2.5 s in OFFBOARD: about 1 s of spool-up, then the logged flight (50 Hz). With 2 s the
    # log held 50 +- 1 samples, so a loaded machine could miss the bar below.
    mon.pump(2.5)
    d.send_signal(signal.SIGTERM)
    code, out = finish(d, 10)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "signal"
    msgs = read_tlog(tmp / "logs" / "bridge.tlog")
    assert msgs and any(m.get_type() == "COMMAND_LONG" and m.command == 21 for m in msgs)
    assert np.load(tmp / "logs" / "bridge.npz")["t"].size > 50  # flown and logged
    mon.pump(1.5)  # the mode shows in the next 1 Hz heartbeat
    assert mon.modes[-1] == PX4.land_mode


def fuzzer(ports: list[int], stop: threading.Event, seed: int) -> None:
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = M.MAVLink(None, 1, 1)
    valid = bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))
    while not stop.is_set():
        for port in ports:
            if rng.random() < 0.5:
                junk = rng.randbytes(rng.randint(1, 300))
            else:
                b = bytearray(valid)
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                junk = bytes(b)
            sock.sendto(junk, ("127.0.0.1", port))
        time.sleep(0.002)
    sock.close()


def test_fuzzed_links_do_not_disturb_the_flight(rig) -> None:
    d, p, mport, tmp, dport = start_udpin_hop(rig)
    stop = threading.Event()
    t = threading.Thread(target=fuzzer, args=([dport, mport], stop, 5), daemon=True)
    t.start()
    try:
        code, out = finish(d)
    finally:
        stop.set()
        t.join()
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    assert summary["vehicle_state"] == "landed and disarmed"
    # Junk from before the vehicle was identified was parsed and dropped (bad_frame); after
    # that the socket is connected to the vehicle and the kernel drops other senders before
    # they are read (other_source counts only what was queued at the lock).
    assert summary["link"]["bad_frame"] > 0
    assert summary["link"]["received"] > 500  # the vehicle's own frames all the while
    log = np.load(tmp / "logs" / "bridge.npz")
    err = log["position_ref"] - log["position"]
    assert_tracking(err, 0.1)
    p.send_signal(signal.SIGINT)
    _, pout = finish(p, 10)
    counters = json.loads(pout.strip().splitlines()[-1])["counters"]
    assert counters["bad_frame"] > 100 and counters.get("received", 0) > 100


def test_signing_on_both_ends_ignores_unsigned_commands(rig) -> None:
    peer, daemon, monitor, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    key = tmp / "key"
    key.write_text("rtalloc test key\n")
    p, port, mport = peer("px4", key=key)
    unsigned = monitor(mport)
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--trajectory", str(tmp / "hop.csv"),
               "--signing-key", str(key))  # fmt: skip
    # In flight and airborne (not after a fixed sleep, which could land before take-off):
    # an unsigned forced DISARM must be ignored.
    end = time.monotonic() + 90.0
    while stage_of(tmp) != "flying" and time.monotonic() < end and d.poll() is None:
        time.sleep(0.05)
    assert stage_of(tmp) == "flying"
    time.sleep(1.0)  # the HOP path is climbing by now
    for _ in range(5):
        unsigned.link.mav.command_long_send(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)
        unsigned.pump(0.2)
    assert "HEARTBEAT" not in unsigned.last  # the peer ignores the unsigned link entirely
    assert stage_of(tmp) == "flying"  # still flying: the DISARM did nothing
    code, out = finish(d)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    assert summary["link"]["received"] > 100 and summary["link"].get("bad_signature", 0) == 0
    p.send_signal(signal.SIGINT)
    _, pout = finish(p, 10)
    counters = json.loads(pout.strip().splitlines()[-1])["counters"]
    assert counters["bad_signature"] >= 5


def test_service_mode_allocates_upstream_accelerations(rig) -> None:
    peer, daemon, monitor, tmp = rig
    _, port, mport = peer("px4")
    mon = monitor(mport)
    sport = free_port()
    d = daemon("px4", f"udpout:127.0.0.1:{port}", "--setpoints", f"udpin:127.0.0.1:{sport}",
               "--duration", "6")  # fmt: skip
    planner = MavLink(f"udpout:127.0.0.1:{sport}", 1, 195)
    send = planner.mav.set_position_target_local_ned_send
    # Nothing arms before the planner speaks: the daemon waits in its own stage.
    expect(mon, d, lambda m: stage_of(tmp) == "waiting for setpoints", tmp)
    mon.pump(1.5)
    assert stage_of(tmp) == "waiting for setpoints" and not mon.modes.count(PX4.offboard_mode)
    hold = threading.Event()

    def zero_accelerations() -> None:
        while not hold.wait(0.05):
            send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, 0xC3F, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    idle = threading.Thread(target=zero_accelerations, daemon=True)
    idle.start()
    expect(mon, d, lambda m: m.in_mode(PX4.offboard_mode), tmp)
    # bridge.json is rewritten at every stage: start once the spool-up is over.
    expect(mon, d, lambda m: stage_of(tmp) in ("flying", "securing", "done"), tmp)
    hold.set()
    idle.join(2)
    t0 = time.monotonic()
    refused = 0
    while time.monotonic() - t0 < 3.0:
        up = -1.0 if time.monotonic() - t0 < 1.5 else 1.0  # NED: up, then brake
        send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, 0xC3F, 0, 0, 0, 0, 0, 0, 0, 0, up, 0, 0)
        send(0, 1, 191, M.MAV_FRAME_LOCAL_NED, 0x0, 0, 0, 0, 0, 0, 0, 0, 0, 5, 0, 0)  # refused
        refused += 1
        mon.pump(0.02)
    z_up = -mon.last["LOCAL_POSITION_NED"].z
    code, out = finish(d, 30)
    planner.close()
    assert code == 0, out
    assert z_up > 0.5  # 1.5 s at 1 m/s^2 up, then braking: about 1.1 m
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    # Every mask-0 setpoint sent was refused (however many a loaded machine managed to send).
    assert refused > 10 and summary["counts"]["rejected_setpoints"] == refused


def test_tcp_link_as_ardupilot_sitl_offers(rig, tmp_path: Path) -> None:
    """ArduPilot SITL's serial 0 is a TCP server; the daemon connects with tcp:HOST:PORT."""
    _, daemon, _, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    port = free_port()
    p = spawn(
        "sitl", "--connect", f"tcpin:127.0.0.1:{port}", "--flavor", "ardupilot", "--duration", "30"
    )
    try:
        assert "SITL peer" in p.stdout.readline()
        d = daemon("ardupilot", f"tcp:127.0.0.1:{port}", "--trajectory", str(tmp / "hop.csv"))
        code, out = finish(d, 40)
    finally:
        p.send_signal(signal.SIGINT)
        finish(p, 10)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    log = np.load(tmp / "logs" / "bridge.npz")
    err = log["position_ref"] - log["position"]
    assert_tracking(err, 0.06)


def setpoint_gaps_after_arming(msgs: list) -> tuple[float, list[float]]:
    """(time from the vehicle's first armed heartbeat to the next setpoint, the gaps between
    consecutive SET_ATTITUDE_TARGETs from then until the daemon's LAND command) [s]."""
    armed_at = next(
        m._timestamp
        for m in msgs
        if m.get_type() == "HEARTBEAT"
        and m.get_srcComponent() == 1
        and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    )
    land_at = next(m._timestamp for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 21)
    times = [
        m._timestamp
        for m in msgs
        if m.get_type() == "SET_ATTITUDE_TARGET" and armed_at <= m._timestamp < land_at
    ]
    return times[0] - armed_at, list(np.diff(times))


def test_cold_first_flight_with_a_slow_compiler_has_no_setpoint_gap(rig, tmp_path: Path) -> None:
    """A first flight on a fresh machine: an empty cache and a compiler that takes 3 s. The
    engine is built at install, so nothing compiles; the allocator is made and warmed before
    arming, so after the vehicle arms the setpoint stream never pauses (before: 8.3 s)."""
    marker = tmp_path / "compiler-ran"
    cc = tmp_path / "slow-cc"
    cc.write_text(f'#!/bin/sh\ntouch {marker}\nsleep 3\nexec gcc "$@"\n')
    cc.chmod(0o755)
    env = {"CC": str(cc), "RTALLOC_CACHE_DIR": str(tmp_path / "empty-cache")}
    d, _, tmp = start_hop(rig, "px4", env=env)
    code, out = finish(d)
    assert code == 0, out
    summary = json.loads((tmp / "logs" / "bridge.json").read_text())
    assert summary["outcome"] == "trajectory done"
    ready = [t for t, e in summary["events"] if e.startswith("allocator ready")]
    armed = [t for t, e in summary["events"] if e == "armed"]
    assert ready and armed and ready[0] < armed[0]
    first, gaps = setpoint_gaps_after_arming(read_tlog(tmp / "logs" / "bridge.tlog"))
    period = 1.0 / 50.0  # the default rate
    assert first < 0.25  # the stream goes on through arming (bounds as below)
    # The daemon's own longest gap, on the monotonic clock, from the last setpoint before the
    # ARM command to the hand-over to LAND. The bound is what this test is about: the 3 s
    # compiler (or any load of the allocator after arming, 8.3 s before) never stalls the
    # stream, with a 4x margin to PX4's 1 s offboard-loss timeout; it is not the scheduling
    # jitter of a loaded 2-core CI machine (tens of ms with three workers and two CPU burners).
    gap, stage = summary["max_setpoint_gap_s"], summary["max_setpoint_gap_stage"]
    assert 0.5 * period < gap < 0.25, (gap, stage, summary["events"], summary["loop"])
    assert f"longest setpoint gap while armed: {1e3 * gap:.0f} ms" in out
    # From the tlog (wall-clock stamps, pymavlink's format: an NTP step would look like a gap,
    # so no maximum here): a steady stream at the configured rate. Its p99 is the machine's
    # scheduling jitter, not the stall this test is about: not asserted here (the serial and
    # real-time benchmarks report it).
    assert 0.9 * period < float(np.median(gaps)) < 1.1 * period
    assert not marker.exists()

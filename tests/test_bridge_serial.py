"""End to end over a serial line: the SITL peer and the daemon as separate processes joined by
two pseudo-terminal pairs and a relay that carries bytes at a baud rate (tests/serial_rig.py),
with the corruption, unplugging and a router that shares the port. A ground-station-like
monitor watches the peer over UDP. Python processes; the engines are whatever ``auto`` picks,
which does not change what is asserted (link and safety behaviour, not numerics)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import premise
import pytest
from bridge_rig import (
    HOP,
    M,
    Monitor,
    assert_tracking,
    check_setpoints,
    finish,
    free_port,
    read_tlog,
    spawn,
    stage_of,
)
from serial_rig import PacedRelay

from firmware_bridge import budget

# One xdist group: each flight here is three busy processes (peer, daemon, and the relay in
# this one) whose bounds are this machine's figures when it gives them their CPU; two at once
# on a 2-core machine starve each other's relay (seen: 25 % of its time in gaps over 5 ms,
# state ages p99 101 ms against 97 alone).
pytestmark = [pytest.mark.e2e, pytest.mark.xdist_group("serial-flights")]


@dataclass
class Flight:
    code: int
    output: str
    summary: dict[str, Any]
    relay: dict[str, dict[str, int]]
    max_altitude: float
    logs: Path
    events: list[str] = field(default_factory=list)


def _fly(
    tmp: Path,
    baud: int,
    flavor: str,
    *daemon_args: str,
    bit_error: float = 0.0,
    during: Callable[[PacedRelay, Monitor, Path], None] | None = None,
    timeout: float = 150.0,
) -> Flight:
    """Peer on ``ttyB``, daemon on ``ttyA`` at ``baud``; ``during`` runs while the daemon does
    (it may unplug the line or inject bytes); the monitor keeps watching the altitude."""
    logs = tmp / "logs"
    with PacedRelay(tmp, baud, bit_error=bit_error, seed=7) as relay:
        mport = free_port()
        peer = spawn("sitl", "--connect", str(relay.b_path), "--baud", str(baud),
                     "--connect", f"udpin:127.0.0.1:{mport}", "--flavor", flavor)  # fmt: skip
        assert "SITL peer" in peer.stdout.readline()
        mon = Monitor(mport)
        daemon = spawn("run", "--connect", str(relay.a_path), "--baud", str(baud), "--flavor",
                       flavor, "--log-dir", str(logs), *daemon_args)  # fmt: skip
        top = [0.0]
        stop = threading.Event()

        def watch() -> None:
            while not stop.is_set():
                mon.pump(0.1)
                top[0] = max(top[0], mon.altitude())

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            if during is not None:
                during(relay, mon, logs)
            code, out = finish(daemon, timeout)
        finally:
            stop.set()
            watcher.join(5)
            mon.close()
            peer.terminate()
            peer.wait(10)
        stats = relay.stats()
    summary = json.loads((logs / "bridge.json").read_text())
    return Flight(code, out, summary, stats, top[0], logs, [e[1] for e in summary["events"]])


def _wait_for_stage(logs: Path, stage: str, timeout: float = 90.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and stage_of(logs.parent) != stage:
        time.sleep(0.05)
    assert stage_of(logs.parent) == stage, stage_of(logs.parent)


def _assert_budgeted_flight(f: Flight, state_rate: float) -> None:
    """Landed and disarmed; setpoint gaps and state ages within 2 of their periods; the
    budget, the bytes and the utilisation in bridge.json; nothing lost inside the daemon."""
    s = f.summary
    # The timing figures' premise: the flight got its CPU (tests/premise.py, measured on the
    # flight's processes). Starved, the vehicle, the relay and the daemon all run late (seen:
    # 851 ms between two setpoints beside two CPU burners); a failsafe on the state's age is
    # then the premise failing, excused and counted, and the safe ending still asserted.
    done = f.code == 0 and s["outcome"] == "trajectory done"
    ending = f"exit {f.code}, {s['outcome']!r}, failsafe {s['failsafe_reason']!r}"
    if not premise.bounded("budgeted flight done", done, ending):
        assert s["failsafe_reason"].startswith(("state", "vehicle heartbeat")), s
        assert s["vehicle_state"] == "landed and disarmed"
        return
    assert f.code == 0, f.output[-3000:]
    assert s["outcome"] == "trajectory done" and s["vehicle_state"] == "landed and disarmed"
    budget = s["link_budget"]
    assert budget["refusal"] is None and budget["state_rate_hz"] == pytest.approx(state_rate)
    assert s["state"]["age_source"] == "timesync"
    gaps, ages = s["setpoint_gaps_in_flight"]["p99_ms"], s["state"]["ages_in_flight"]["p99_ms"]
    age_bound = 2 * 1e3 / state_rate
    loop = s["loop"] or {}
    missed, waiting = loop.get("missed", 0), loop.get("missed_waiting")
    # Judged tick by tick: a miss the daemon's own wait for a CPU does not explain is its own
    # (a clean-clone run missed 6 of 994 ticks, 20 ms stalls, on a flight that got its CPU).
    if premise.ticks_missed("no tick missed", missed, waiting):
        assert missed == 0, loop
    if premise.bounded("setpoint gap p99 < 40 ms", gaps < 2 * 20.0, f"{gaps} ms"):
        assert gaps < 2 * 20.0
    if premise.bounded(f"state age p99 < {age_bound:.0f} ms", ages < age_bound, f"{ages} ms"):
        assert ages < age_bound
    used = s["link_in_flight"]
    assert 0.0 < used["rx_utilisation"] <= budget["margin"] * 1.05
    assert 0.0 < used["tx_utilisation"] <= budget["margin"]
    sent = used["tx_by_message"]["SET_ATTITUDE_TARGET"]
    if premise.bounded("setpoints at 50 Hz (51 B)", abs(sent / 2550 - 1) < 0.05, f"{sent} B/s"):
        assert sent == pytest.approx(50 * 51, rel=0.05)
    # (A port opened while the vehicle talks starts mid-frame: only bad frames before the flight.)
    assert used["bad_frames"] == 0 and s["link"].get("send_error", 0) == 0
    # The daemon's own uplink never overflowed the line (the budget keeps it below); the
    # vehicle's downlink may have at start-up, before the daemon lowered its streams.
    assert f.relay["a->b"]["overflowed"] == 0 and f.relay["a->b"]["lost"] == 0
    assert "Traceback" not in f.output


def _tracking_error(logs: Path) -> np.ndarray:
    """The flight's position error (n, 3) [m], for ``assert_tracking`` (whose bound holds when
    the machine gives the flights their CPU, like every tracking bound of the e2e tests)."""
    log = np.load(logs / "bridge.npz")
    return log["position_ref"] - log["position"]


def test_paper_path_at_57600_baud_flies_on_slower_state_within_the_budget(tmp_path) -> None:
    """5,760 B/s each way: 50 Hz setpoints (2.6 kB/s) fit the uplink; beside what the peer
    sends on its own (about 2.4 kB/s), the state streams fit at 50/3 Hz."""
    f = _fly(tmp_path, 57600, "px4", "--time-scale", "5")
    _assert_budgeted_flight(f, 50.0 / 3)
    assert "each sample used for 3 loop tick(s)" in " ".join(f.events)
    # Measured here: RMS 0.02-0.03 m (0.017 m over UDP at 50 Hz state) on the 1/25-size path.
    assert_tracking(_tracking_error(f.logs), 0.06)
    assert check_setpoints(read_tlog(f.logs / "bridge.tlog")) > 900


def test_paper_path_at_921600_baud_is_a_udp_flight(tmp_path) -> None:
    """921,600 baud: state at the loop rate and the figures of the UDP flight of
    test_bridge_e2e (RMS < 0.06 m, gaps and ages within 2 periods)."""
    f = _fly(tmp_path, 921600, "ardupilot", "--time-scale", "5")
    _assert_budgeted_flight(f, 50.0)
    assert f.summary["link_in_flight"]["rx_utilisation"] < 0.15
    assert_tracking(_tracking_error(f.logs), 0.06)


def test_one_percent_corrupted_bytes_is_refused_before_arming_with_the_numbers(tmp_path):
    """1 % of bytes corrupted: about 30 % of the frames fail their CRC (every one rejected);
    at the state rate the link can carry, the state would outgrow its bound every second or
    so, so the daemon refuses before arming and says so."""
    f = _fly(tmp_path, 57600, "px4", "--time-scale", "5", bit_error=0.01, timeout=60)
    s = f.summary
    assert f.code == 1, f.output[-2000:]
    assert s["outcome"].startswith("link budget: the link loses ")
    assert "of the vehicle's frames" in s["outcome"] and "older than 0.25 s" in s["outcome"]
    # Corruption alone loses 15-50 % of the frames; the relay's own buffer adds to that only
    # when a starved machine let the peer's output outrun the line (bytes it had to drop).
    loss = s["link_budget"]["frame_loss"]
    overflowed = f.relay["b->a"]["overflowed"]
    assert 0.15 < loss, (loss, f.relay)
    within, what = loss < 0.5 and overflowed == 0, f"{loss:.1%} lost, {overflowed} overflowed"
    if premise.bounded("1 % corruption loses < 50 % of frames", within, what):
        assert loss < 0.5 and overflowed == 0, (loss, f.relay)
    assert s["vehicle_state"] == "never armed" and s["counts"]["setpoints_sent"] == 0
    assert s["link"]["bad_frame"] > 20
    assert f.relay["b->a"]["corrupted"] > 0 and "Traceback" not in f.output


def test_corrupted_bytes_on_a_faster_line_fly_and_every_setpoint_is_in_bounds(tmp_path):
    """0.3 % of bytes corrupted at 115,200 baud (about 12 % of frames): the budget flies at the
    loop rate, commands are retried more, each corrupted frame is rejected by its CRC (none
    decoded as a command or a state), and every setpoint sent is finite and inside Table II."""
    (tmp_path / "hop.csv").write_text(HOP)
    f = _fly(tmp_path, 115200, "ardupilot", "--trajectory", str(tmp_path / "hop.csv"),
             bit_error=0.003)  # fmt: skip
    s = f.summary
    # 12 % of frames lost does not age a 50 Hz state past 0.25 s (that takes 12 in a row):
    # the flight is flown, unless the flight's processes were starved (counted).
    done = f.code == 0 and s["outcome"] == "trajectory done"
    ending = f"exit {f.code}, {s['outcome']!r}, failsafe {s['failsafe_reason']!r}"
    if premise.bounded("0.3 % corrupted flight done", done, ending):
        assert f.code == 0, f.output[-3000:]
    else:
        assert f.code == 3 and s["failsafe_reason"].startswith("state"), s
    assert s["vehicle_state"] == "landed and disarmed"
    assert s["link"]["bad_frame"] > 10 and s["counts"]["unsafe_setpoints"] == 0
    assert s["counts"].get("bad_state", 0) == 0 and s["counts"].get("bad_content", 0) == 0
    assert check_setpoints(read_tlog(f.logs / "bridge.tlog")) > 100
    assert f.max_altitude < 1.5  # the HOP path climbs 1 m


def test_unplugged_for_a_second_in_flight_is_a_lost_link_then_secured(tmp_path) -> None:
    """The line goes (both pseudo-terminals close, the device nodes vanish) 2 s into the
    flight and comes back 1 s later: no traceback, the loop keeps its rate, the state-age
    failsafe levels the vehicle, the LAND is confirmed once the line is back."""
    (tmp_path / "hop.csv").write_text(HOP)

    def unplug(relay: PacedRelay, _mon: Monitor, logs: Path) -> None:
        _wait_for_stage(logs, "flying")
        time.sleep(2.0)
        relay.unplug()
        time.sleep(1.0)
        relay.plug()

    f = _fly(tmp_path, 57600, "ardupilot", "--trajectory", str(tmp_path / "hop.csv"),
             during=unplug)  # fmt: skip
    s = f.summary
    # Arming on the default bound (0.25 s) needs the flight's processes to get their CPU.
    if not premise.bounded("57,600 flight armed", f.code != 1, s["outcome"]):
        assert s["vehicle_state"] == "never armed"
        return
    assert f.code == 3, f.output[-3000:]
    # The age bound (0.25 s) passes before the arrival timeout (0.5 s): within a tick of it.
    reason = s["failsafe_reason"]
    assert " s old (bound 0.25 s" in reason, reason
    assert float(reason.split("state ")[2].split(" s old")[0]) < 0.25 + 2 * 0.02, reason
    assert s["vehicle_state"] == "landed and disarmed"
    assert s["link"]["serial_disconnect"] >= 1 and s["link"]["serial_connect"] >= 1
    assert "Traceback" not in f.output
    late, top = s["loop"]["lateness_us"]["max"], f.max_altitude
    within = late < 50e3 and top < 1.5
    if premise.bounded("unplugged: on time, below 1.5 m", within, f"{late:.0f} us, {top:.2f} m"):
        assert late < 50e3 and top < 1.5, (late, top)
    else:
        assert top < 3.0  # starved, the level hover coasts longer; a climb-away never stops


class Router:
    """A third party on the vehicle's port (a MAVProxy-style router) that keeps asking for the
    state streams at 4 Hz, as the one in the issue did, from its own system id."""

    def __init__(self, relay: PacedRelay, period: float = 0.5, interval_us: int = 250000) -> None:
        self.relay, self.period, self.interval_us = relay, period, interval_us
        self.mav = M.MAVLink(None, 255, 190)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def frames(self) -> bytes:
        out = b""
        for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            cmd = self.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               msg_id, self.interval_us, 0, 0, 0, 0, 0)  # fmt: skip
            out += bytes(cmd.pack(self.mav))
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.relay.inject("a->b", self.frames())

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)


def test_a_router_that_lowers_the_streams_is_refused_before_arming(tmp_path) -> None:
    """The router's 2 Hz requests win over the daemon's re-requests: the daemon never arms,
    and says how rare (and how old) the state was."""
    routers: list[Router] = []

    def route(relay: PacedRelay, _mon: Monitor, _logs: Path) -> None:
        # 2 Hz, asked for every 0.2 s: the daemon's re-requests never lift the rate for long.
        routers.append(Router(relay, period=0.2, interval_us=500000))
        routers[0].start()

    try:
        f = _fly(tmp_path, 57600, "px4", "--time-scale", "5", during=route, timeout=90)
    finally:
        for r in routers:
            r.stop()
    s = f.summary
    assert f.code == 1, f.output[-3000:]
    assert s["outcome"].startswith("refusing to arm: ")
    assert "Hz over the last second (the loop needs 10 Hz)" in s["outcome"]
    assert s["vehicle_state"] == "never armed" and s["counts"]["stream_rerequests"] >= 1
    assert not any(e == "armed" for e in f.events)


def test_a_router_that_lowers_the_streams_in_flight_fails_safe_at_once(tmp_path) -> None:
    """In flight, the router stops the state streams on a 57,600 line (the daemon's
    re-requests start them again now and then): the failsafe fires the moment the state is
    older than its bound (within one loop tick of it), long before the tracking error, or the
    rate over the last second, would; the vehicle levels and lands, never climbs away."""
    (tmp_path / "hop.csv").write_text(HOP)
    routers: list[Router] = []

    def route(relay: PacedRelay, _mon: Monitor, logs: Path) -> None:
        _wait_for_stage(logs, "flying")
        time.sleep(1.5)
        routers.append(Router(relay, period=0.2, interval_us=-1))
        routers[0].start()

    try:
        f = _fly(tmp_path, 57600, "px4", "--trajectory", str(tmp_path / "hop.csv"),
                 during=route)  # fmt: skip
    finally:
        for r in routers:
            r.stop()
    s = f.summary
    assert f.code == 3, f.output[-3000:]
    reason = s["failsafe_reason"]
    assert reason.startswith("state unusable: "), reason
    # Caught by age, reported within a tick of passing the bound (the rate over the last
    # second is still above 8 Hz then: 0.75 s of 16.7 Hz).
    assert " s old (bound 0.25 s" in reason, reason
    age = float(reason.split("state ")[2].split(" s old")[0])
    # The reason prints milliseconds: an age just past the bound reads "0.250" (CI run of
    # 2026-12-23), so the printed value is at least the bound, not above it.
    assert 0.25 <= age < 0.25 + 2 * 0.02, reason
    assert s["vehicle_state"] == "landed and disarmed"
    # Caught while climbing at about 0.5 m/s: the level hover that precedes LAND holds the
    # hover thrust without position feedback (the state is too old to use), so it coasts up
    # some tenths of a metre; measured 1.51 m against the path's 1 m. A climb-away would not stop.
    assert f.max_altitude < 2.0


def _check_over(tmp: Path, baud: int, *args: str, **line: Any) -> tuple[int, dict, Monitor]:
    """``check`` as a process against the ArduPilot peer over the paced line (``line``: the
    relay's options); its exit code, its JSON report and the monitor that watched the peer."""
    with PacedRelay(tmp, baud, seed=7, **line) as relay:
        mport = free_port()
        peer = spawn("sitl", "--connect", str(relay.b_path), "--baud", str(baud),
                     "--connect", f"udpin:127.0.0.1:{mport}", "--flavor", "ardupilot")  # fmt: skip
        assert "SITL peer" in peer.stdout.readline()
        mon = Monitor(mport)
        try:
            check = spawn("check", "--connect", str(relay.a_path), "--baud", str(baud), "--json",
                          *args)  # fmt: skip
            out, err = check.communicate(timeout=90)
            mon.pump(1.5)
        finally:
            mon.close()
            peer.terminate()
            peer.wait(10)
    assert out, err
    return check.returncode, json.loads(out), mon


def _untouched(mon: Monitor) -> None:
    hb = mon.last["HEARTBEAT"]
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 0  # STABILIZE


@pytest.mark.parametrize("radio", [False, True], ids=["uart", "radio"])
def test_check_over_the_57600_line_reports_the_budget_run_would_use(tmp_path, radio) -> None:
    """``check`` as a process over the paced line: the ArduPilot peer identified, the state
    streams planned at 50/3 Hz and measured, exit 0; nothing armed, no mode changed. The same
    behind a radio whose air link carries 5,760 B/s on a 115,200-baud UART, once
    ``--link-capacity`` says so."""
    baud, args = (115200, ("--link-capacity", "5760")) if radio else (57600, ())
    code, r, mon = _check_over(tmp_path, baud, *args, air_rate=5760.0)
    if not premise.bounded("check over 57,600 exit 0", code == 0, "; ".join(r["reasons"])):
        assert code == 1 and all("old" in x for x in r["reasons"]), r["reasons"]
    else:
        assert code == 0, r["reasons"]
    assert r["flavor"]["name"] == "ardupilot" and r["link"]["kind"] == "serial"
    assert r["link"]["capacity_bytes_per_s"] == 5760.0
    assert r["budget"]["state_rate_hz"] == pytest.approx(50.0 / 3)
    assert r["state"]["rate_hz"] > 12 and r["state"]["age_source"] == "timesync"
    _untouched(mon)


def test_a_radio_slower_than_its_uart_is_refused_on_the_states_age(tmp_path) -> None:
    """The same radio (5,760 B/s in the air) without ``--link-capacity``: the daemon sees a
    115,200-baud UART and plans 50 Hz state, which the air link cannot carry; the radio's
    buffer fills and every state sample arrives later than the one before, so ``check``
    refuses on the state's age (exit 1, the age measured by TIMESYNC), and touches nothing."""
    code, r, mon = _check_over(tmp_path, 115200, air_rate=5760.0)
    assert code == 1, r
    assert r["link"]["capacity_bytes_per_s"] == 11520.0 and r["budget"]["state_rate_hz"] == 50.0
    assert any(" s old (bound 0.25 s; age by timesync)" in x for x in r["reasons"]), r["reasons"]
    _untouched(mon)


def test_a_line_whose_errors_come_in_bursts_is_refused_with_their_runs(tmp_path) -> None:
    """2 % of the bytes flipped at 115,200 baud, in spells of 500 bytes (a frame is about 50)
    that come every 25,000 bytes (periodic interference; about 10 s apart at what the peer
    sends before its streams are asked for): 1.7 % of the frames lost in a 12 s window holding
    one spell (measured; about twice that with two), which as independent loss would fly at
    50 Hz; in one run of about 10 frames a spell, the state would be older than 0.25 s every
    second or two, and the budget refuses with the runs measured
    (tests/test_bridge_serial_units.py checks the budget's chance against a line's).

    ``--link-window 12`` measures the line longer than the spells' spacing, so the window holds
    one or two of them whatever its phase. With run's default 2 s it holds one only now and
    then, and ``check`` then sees a clean line: random spells (a mean of one in 10 s) made this
    test depend on where the window fell, and it failed on the CI machine when none fell in."""
    code, r, mon = _check_over(tmp_path, 115200, "--link-window", "12", bit_error=0.02,
                               burst_bytes=500.0, periodic=True)  # fmt: skip
    assert code == 1, r
    loss, run = r["link"]["frame_loss"], r["link"]["loss_run_frames"]
    assert 0.002 < loss < 0.1 and run > 2.0, r["link"]
    assert 12.0 <= r["link"]["measured_s"] < 13.0, r["link"]
    independent = budget.plan(11520.0, 0.8, 50.0, 10.0, r["link"]["vehicle_sends_bytes_per_s"],
                              frame_loss=loss, max_state_age=0.25)  # fmt: skip
    assert independent.refusal is None  # the same share, independent: it would fly
    assert any(x.startswith("link budget: ") and "in runs of" in x for x in r["reasons"]), r
    _untouched(mon)


@pytest.mark.parametrize("capacity", [None, "5760"])
def test_behind_a_router_the_line_speed_is_given_by_link_capacity(tmp_path, capacity) -> None:
    """A router owns the 57,600-baud port (the usual companion set-up) and forwards to the
    daemon over UDP, asking for nothing itself (MAVProxy's ``--streamrate=-1``). The daemon
    cannot see the line's speed there: without ``--link-capacity`` it plans 50 Hz state, the
    line queues and it refuses to arm on the state's age (safe, and says so); with
    ``--link-capacity 5760`` (57,600 baud / 10) it plans the line and flies."""
    from serial_rig import ForwardingRouter

    logs = tmp_path / "logs"
    (tmp_path / "hop.csv").write_text(HOP)
    with PacedRelay(tmp_path, 57600) as relay:
        peer = spawn("sitl", "--connect", str(relay.b_path), "--baud", "57600", "--flavor", "px4")
        assert "SITL peer" in peer.stdout.readline()
        port = free_port()
        extra = [] if capacity is None else ["--link-capacity", capacity]
        daemon = spawn("run", "--connect", f"udpin:127.0.0.1:{port}", "--flavor", "px4",
                       "--trajectory", str(tmp_path / "hop.csv"), "--log-dir", str(logs),
                       *extra)  # fmt: skip
        time.sleep(0.5)
        try:
            with ForwardingRouter(relay.a_path, 57600, ("127.0.0.1", port)) as router:
                code, out = finish(daemon, 120)
        finally:
            peer.terminate()
            peer.wait(10)
    s = json.loads((logs / "bridge.json").read_text())
    assert router.carried["down"] > 10_000 and router.carried["up"] > 100
    if capacity is None:
        assert code == 1, out[-2000:]
        assert s["outcome"].startswith("refusing to arm: state") and " old " in s["outcome"], s
        assert s["vehicle_state"] == "never armed"
        assert s["link_budget"]["measured_for"] == 0.0  # no capacity: nothing to plan
    else:
        assert code == 0, out[-2000:]
        assert s["outcome"] == "trajectory done" and s["vehicle_state"] == "landed and disarmed"
        assert s["link_budget"]["capacity"] == 5760 and s["link_budget"]["refusal"] is None
        assert 2.0 <= s["link_budget"]["measured_for"] <= 11.0  # run's window, in bridge.json
        assert s["link_budget"]["state_rate_hz"] < 50.0

"""The daemon against real autopilots: PX4 v1.15 SITL (SIH) and ArduCopter 4.7 SITL, from
``../shared/sitl`` (:mod:`autopilot_rig`). ``pytest -m sitl`` runs these alone.

Every flight is judged by what the autopilot itself reports on another port (its HEARTBEAT's
armed flag, its EXTENDED_SYS_STATE), as well as by the daemon's own log: the paper path ends
"trajectory done", landed and disarmed, with no failsafe and no unsafe setpoint; ``check``
exits 0 for a ready vehicle and 1, with its reasons, for one that is not; SIGTERM in flight
ends in a confirmed LAND and a disarmed vehicle on the ground.

The tracking bounds are this machine's measured figures with a margin (the daemon's position
loop against these autopilots is the subject of its own benchmark, not of these tests):
PX4 SIH at time scale 2, RMS 0.31 m and max 0.50 m (one axis) on an idle machine; ArduCopter
over TCP likewise (see ``docs/guides/bridge.md``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import premise
import pytest
from autopilot_rig import (
    MAV_LANDED_STATE_ON_GROUND,
    Autopilot,
    LandRefusingRelay,
    Observer,
    Rig,
    autopilots,
)
from bridge_rig import HOP, free_port, read_tlog, spawn
from serial_rig import PacedRelay

from firmware_bridge.arming import climb_end
from firmware_bridge.flavors import PX4
from firmware_bridge.link import MavLink
from firmware_bridge.securing import LANDED_BY_DAEMON
from rtalloc.sim.trajectory import load_waypoints

# One xdist group with the serial flights: a real autopilot's simulation takes most of a core,
# and beside it the serial flights' processes waited 25-42 % of their flights (tests/premise.py,
# clean-clone CI runs).
pytestmark = [pytest.mark.sitl, pytest.mark.e2e, pytest.mark.xdist_group("serial-flights")]
__all__ = ["autopilots"]  # the fixture, imported for the tests below

#: Tracking bounds [m]: RMS of the position error's norm and the largest error on one axis.
RMS_BOUND, MAX_BOUND = 0.5, 0.9
#: State age in flight (the daemon's bound is 0.25 s): p99 [ms], at least two periods of the
#: state stream (60 ms at 57,600 baud, where the budget plans it at 50/3 Hz).
AGE_P99_MS = 100.0
#: What PX4 SIH prints when its own simulated sensors stop (seen in 2 of about 16 clean-clone
#: runs, right after take-off: "Preflight Fail: No valid data from Baro 0", Compass 0, then its
#: own failsafe): a fault of the autopilot's own (tests/premise.py: unless the project's
#: processes were the load).
OWN_FAULT = "No valid data from"


def _age_bound(s: dict) -> float:
    return max(AGE_P99_MS, 2e3 / s["link_budget"]["state_rate_hz"])


def _run(ap: Autopilot, tmp: Path, *extra: str) -> subprocess.Popen:
    return spawn(
        "run", "--connect", ap.daemon_url, "--flavor", ap.flavor, "--log-dir", str(tmp), *extra
    )


def _finish(d: subprocess.Popen, ap: Autopilot, timeout: float) -> tuple[int, str]:
    try:
        out, err = d.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        d.send_signal(signal.SIGINT)
        out, err = d.communicate(timeout=60)
        pytest.fail(f"daemon still running after {timeout:g} s\n{err[-3000:]}")
    return d.returncode, f"{out[-2000:]}\n{err[-4000:]}\nautopilot: {ap.output()[-1500:]}"


def _summary(tmp: Path) -> dict:
    return json.loads((tmp / "bridge.json").read_text())


def _stage(tmp: Path) -> str | None:
    try:
        return _summary(tmp)["stage"]
    except (OSError, ValueError, KeyError):  # not written yet, or being rewritten
        return None


def _metrics(tmp: Path) -> dict:
    return json.loads((tmp / "metrics.json").read_text())["methods"]["bridge"]


def _armed(code: int, s: dict, check: str) -> bool:
    """Whether the daemon armed; a starved flight may refuse on the state's age alone (an
    excused check, counted), never anything else."""
    if premise.bounded(check, code != 1, s["outcome"]):
        return True
    assert " old (bound " in s["outcome"] and s["vehicle_state"] == "never armed", s
    return False


def _assert_landed_and_disarmed(obs: Observer) -> None:
    """As the autopilot reports it: it was armed, and now is not, on the ground."""
    assert obs.ever_armed, obs.heartbeats[-3:]
    assert obs.wait(lambda o: o.armed is False, 20.0), obs.heartbeats[-3:]
    assert obs.wait(lambda o: o.landed_state == MAV_LANDED_STATE_ON_GROUND, 10.0), obs.landed_state


def _own_fault(ap: Autopilot, since: int) -> str | None:
    """The first line in which the autopilot reported a fault of its own since character
    ``since`` of its console (None: none)."""
    for line in ap.output()[since:].splitlines():
        if OWN_FAULT in line:
            return line.strip()
    return None


def _assert_paper_flight(
    code: int, out: str, logs: Path, obs: Observer, fault: str | None = None
) -> dict:
    """The paper flight's outcome, tracking, setpoints and clock; ``fault``, one the autopilot
    reported of its own (:func:`_own_fault`), may excuse the outcome and the tracking, never
    the vehicle's safety (tests/premise.py)."""
    s = _summary(logs)
    done = code == 0 and s["outcome"] == "trajectory done"
    ending = f"exit {code}, {s['outcome']!r}, failsafe {s['failsafe_reason']!r}"
    if not premise.bounded("SITL paper flight done", done, ending, fault):
        # Starved (the autopilot's own simulation late too): refused on the state's age, or
        # a failsafe on it. The autopilot's own fault: whatever failsafe it led to. Either
        # way never an unsafe setpoint, and the vehicle secured, as the autopilot says too.
        if fault is None:
            assert "state" in s["outcome"] or str(s["failsafe_reason"]).startswith("state"), s
        # Landed by the autopilot, or by the daemon when it refused LAND (PX4 SIH without its
        # sensors: "Switching to Land is currently not available").
        landed = ("landed and disarmed", LANDED_BY_DAEMON)
        assert s["vehicle_state"] in (*landed, "never armed"), s
        assert s["counts"]["unsafe_setpoints"] == 0
        if s["vehicle_state"] in landed:
            _assert_landed_and_disarmed(obs)
        return s
    assert code == 0, out
    assert s["vehicle_state"] == "landed and disarmed"
    assert s["failsafe_reason"] is None and s["counts"]["unsafe_setpoints"] == 0
    _assert_landed_and_disarmed(obs)
    m = _metrics(logs)
    rms, worst = m["rms_position_error_norm_m"], max(m["max_abs_position_error_m"])
    if premise.bounded(f"SITL RMS < {RMS_BOUND} m", rms < RMS_BOUND, f"{rms:.3f} m", fault):
        assert rms < RMS_BOUND, rms
    if premise.bounded(f"SITL max < {MAX_BOUND} m", worst < MAX_BOUND, f"{worst:.3f} m", fault):
        assert worst < MAX_BOUND, m["max_abs_position_error_m"]
    assert m["samples_outside_bounds"] == 0
    st = s["state"]
    assert st["age_source"] == "timesync"
    # A lockstep simulation starved of its CPU stalls its clock, then runs ahead to catch up
    # (ArduPilot's SITL makes up to 0.1 s of lag): a step to the estimator, and replies that
    # contradict the samples. With its CPU: no step, and few replies refused. ArduPilot dates
    # an answer at the request's estimated arrival, less every byte buffered after it at
    # 115,200 baud: sent 2 ms before each setpoint, 20 of 200 requests got answers provably
    # wrong beyond the daemon's allowance (a clean-clone run refused 4 of 170); sent right
    # after it, 1 of 200 (bench/bench_timesync_dating.py, idle).
    steps = st["clock_steps"]
    if premise.bounded("SITL clock without a step", steps == 0, f"{steps} steps"):
        assert steps == 0, st
    refused, taken = st["timesync_refused"], st["timesync_replies"]
    few = refused <= 0.02 * taken
    if premise.bounded("SITL TIMESYNC refused <= 2 %", few, f"{refused} of {taken} refused"):
        assert few, st
    p99, bound = st["ages_in_flight"]["p99_ms"], _age_bound(s)
    if premise.bounded(f"SITL state age p99 < {bound:.0f} ms", p99 < bound, f"{p99} ms"):
        assert p99 < bound, st
    return s


def _sigterm_in_flight(ap: Autopilot, obs: Observer, logs: Path) -> None:
    """SIGTERM once the vehicle is airborne: LAND confirmed, then disarmed on the ground.

    Airborne is 0.3 m above where it stood: the estimator's height on the ground is not 0
    (PX4 SIH read -0.7 m after boot, and it wanders between flights; the path at time scale 2
    climbs 1.25 m)."""
    ground = obs.altitude or 0.0
    d = _run(ap, logs, "--time-scale", "2")
    stage = None
    end = time.monotonic() + 120
    while time.monotonic() < end and d.poll() is None:
        stage = _stage(logs)
        if stage == "flying" and (obs.altitude or ground) - ground > 0.3:
            break
        time.sleep(0.1)
    if stage != "flying":
        code, _ = _finish(d, ap, 90)
        s = _summary(logs)
        refused = code == 1 and " old (bound " in s["outcome"]
        assert refused and not premise.bounded("SITL SIGTERM flight armed", False, s["outcome"]), (
            stage, code, s["outcome"], f"ground {ground:.2f} m, highest {obs.max_altitude:.2f} m",
        )  # fmt: skip
        assert s["vehicle_state"] == "never armed"
        return
    time.sleep(1.0)
    d.send_signal(signal.SIGTERM)
    code, out = _finish(d, ap, 90)
    assert code == 0, out
    s = _summary(logs)
    assert s["vehicle_state"] == "landed and disarmed", s["events"][-8:]
    land = [c for c in s["commands"] if c["name"] == "land"]
    assert land and land[-1]["confirmed"], s["commands"]
    _assert_landed_and_disarmed(obs)


def _assert_ready(code: int, report: dict) -> None:
    """check exit 0; on a starved flight also exit 1 for the state's age alone (counted)."""
    reasons = report.get("reasons", [report])
    if premise.bounded("SITL check exit 0", code == 0, "; ".join(map(str, reasons))):
        assert code == 0, report
    else:
        assert code == 1 and all(" old (bound " in r for r in reasons), report


def _check(ap: Autopilot, *extra: str, timeout: float = 90) -> tuple[int, dict]:
    p = spawn("check", "--connect", ap.daemon_url, "--json", *extra)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, json.loads(out) if out.strip().startswith("{") else {"raw": out + err}


def test_px4_check_fly_and_sigterm_over_udp(autopilots: Rig, tmp_path: Path) -> None:
    """PX4 SITL: check with the wrong and the right flavor, the paper path at time scale 2,
    then a flight stopped by SIGTERM, on one booted autopilot (service mode: its own below)."""
    ap = autopilots.start("px4")
    obs = autopilots.observe(ap)
    code, report = _check(ap, "--flavor", "ardupilot")
    assert code == 1, report
    assert any("flavor" in r or "autopilot" in r for r in report["reasons"]), report["reasons"]
    code, report = _check(ap, "--flavor", "px4")
    _assert_ready(code, report)
    logs = tmp_path / "paper"
    since = len(ap.output())
    code, out = _finish(_run(ap, logs, "--time-scale", "2"), ap, 240)
    s = _assert_paper_flight(code, out, logs, obs, _own_fault(ap, since))
    # PX4's own TIMESYNC requests were answered, within its 10 ms acceptance window mostly.
    assert s["counts"]["timesync_answers"] > 20
    rtt = _answer_delays(logs / "bridge.tlog")
    assert sorted(rtt)[len(rtt) // 2] < 0.010, rtt[:20]
    # PX4 says so for each answer it refuses (seen 5 to 10 a flight while they were late)
    refused = ap.output().count("RTT too high for timesync")
    assert refused <= 0.1 * s["counts"]["timesync_answers"], refused
    _sigterm_in_flight(ap, obs, tmp_path / "sigterm")


def test_px4_service_mode_climbs_and_lands(autopilots: Rig, tmp_path: Path) -> None:
    """Service mode on a PX4 booted for it: as the fourth flight on one PX4, SIH reported no
    valid baro and compass data and refused LAND (a clean-clone CI run)."""
    ap = autopilots.start("px4")
    obs = autopilots.observe(ap)
    _service_mode_climbs_and_lands(ap, obs, tmp_path / "service")


def test_px4_flies_position_targets_through_its_own_controller(autopilots: Rig, tmp_path: Path):
    """``--control position`` on a PX4 booted for it: SIH's battery drains with the time since
    boot, and as the fifth flight on one PX4 (in a clean-clone run) PX4's own low-battery
    failsafe ended it ("Failsafe activated", "Disarmed by lockdown")."""
    ap = autopilots.start("px4")
    obs = autopilots.observe(ap)
    _position_targets_fly_the_hop(ap, obs, tmp_path / "position")


#: Up to 1.5 m and held there: the path ends in the air, for LAND.
HIGH_END = "t,x,y,z\n0,0,0,0\n3,0,0,1.5\n6,0,0,1.5\n"


def test_px4_refusing_land_is_flown_down_by_the_daemon(autopilots: Rig, tmp_path: Path) -> None:
    """A PX4 that answers LAND with TEMPORARILY_REJECTED (a relay answers for it,
    :class:`autopilot_rig.LandRefusingRelay`): the daemon flies it down itself and disarms it,
    and PX4 itself reports it disarmed on the ground, never having left OFFBOARD."""
    ap = autopilots.start("px4")
    obs = autopilots.observe(ap)
    logs = tmp_path / "refused"
    logs.mkdir()
    path = logs / "high.csv"
    path.write_text(HIGH_END)
    with LandRefusingRelay(ap) as relay:
        d = spawn("run", "--connect", relay.daemon_url, "--flavor", "px4", "--log-dir",
                  str(logs), "--trajectory", str(path))  # fmt: skip
        code, out = _finish(d, ap, 180)
    s = _summary(logs)
    if not _armed(code, s, "SITL LAND-refused flight armed"):
        return
    assert code == 0, out
    assert s["vehicle_state"] == LANDED_BY_DAEMON, s["events"]
    assert relay.refused >= 1 and s["counts"]["own_descents"] == 1
    assert s["counts"]["unsafe_setpoints"] == 0
    _assert_landed_and_disarmed(obs)
    assert obs.max_altitude - (obs.altitude or 0.0) > 1.0  # it did climb, and came down
    # From the switch to OFFBOARD until the disarm, PX4 stayed in OFFBOARD: LAND never entered.
    armed = [m for _, m, a in obs.heartbeats if a]
    after = armed[armed.index(PX4.offboard_mode) :]
    assert set(after) == {PX4.offboard_mode}, {PX4.mode_name(m) for m in after}


#: The autopilot's own position controller on the HOP path (1 m up, 1 m across, down, 8 s):
#: RMS bound [m] (the daemon's log, take-off included; measured 0.53 m on PX4 SIH, 0.29 m on
#: ArduCopter from the top of its own take-off).
POSITION_RMS_BOUND = 0.8


def _position_targets_fly_the_hop(ap: Autopilot, obs: Observer, logs: Path) -> None:
    """``--control position``: the HOP path as position, velocity and acceleration targets to
    the autopilot's own controller (PX4 OFFBOARD; ArduCopter GUIDED after its own take-off to
    the top of the path's climb), landed and disarmed as the autopilot reports it, every
    tick's target a SET_POSITION_TARGET_LOCAL_NED, and the flight's clock on the vehicle's
    recorded for the comparison benchmark (``bench/bench_vs_autopilot.py``)."""
    logs.mkdir(parents=True)
    hop = logs / "hop.csv"
    hop.write_text(HOP)
    code, out = _finish(_run(ap, logs, "--control", "position", "--trajectory", str(hop)), ap, 180)
    s = _summary(logs)
    done = code == 0 and s["outcome"] == "trajectory done"
    ending = f"exit {code}, {s['outcome']!r}, failsafe {s['failsafe_reason']!r}"
    if not premise.bounded("SITL position-target flight done", done, ending):
        assert str(s["failsafe_reason"]).startswith("state"), s
        assert s["vehicle_state"] in ("landed and disarmed", "never armed")
        return
    assert code == 0, out
    assert s["vehicle_state"] == "landed and disarmed" and s["counts"]["unsafe_setpoints"] == 0
    _assert_landed_and_disarmed(obs)
    events = [e[1] for e in s["events"]]
    assert any("autopilot's own position controller" in e for e in events), events
    sent = [m for m in read_tlog(logs / "bridge.tlog") if m.get_srcComponent() == 191]
    targets = [m for m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    ticks = s["loop"]["steps"]
    assert len(targets) >= ticks and all(m.type_mask == 2048 for m in targets), len(targets)
    clock = s["trajectory_clock"]
    start, end = clock["start"], clock["end"]
    if ap.flavor == "ardupilot":  # its own take-off first, to the top of the path's climb
        top = climb_end(load_waypoints(hop))  # 3.38 s, 1.34 m: the spline rises past 1 m
        assert any(e.startswith("taking off to ") for e in events), events
        assert start["trajectory_s"] == pytest.approx(top, abs=0.05)
    else:
        assert start["trajectory_s"] == pytest.approx(0.0, abs=0.05)
    span = end["trajectory_s"] - start["trajectory_s"]
    assert end["vehicle_s"] - start["vehicle_s"] == pytest.approx(span, rel=0.05)
    rms = _metrics(logs)["rms_position_error_norm_m"]
    within = rms < POSITION_RMS_BOUND
    if premise.bounded(f"SITL position targets RMS < {POSITION_RMS_BOUND} m", within, f"{rms}"):
        assert within, rms


def _service_mode_climbs_and_lands(ap: Autopilot, obs: Observer, logs: Path) -> None:
    """Service mode: a planner process's acceleration setpoints (SET_POSITION_TARGET_LOCAL_NED,
    accelerations only) are allocated; 2 s of 1 m/s^2 up, then braking, then the duration ends
    and the daemon lands."""
    planner_port = free_port()
    d = _run(ap, logs, "--setpoints", f"udpin:127.0.0.1:{planner_port}", "--duration", "8")
    planner = MavLink(f"udpout:127.0.0.1:{planner_port}", 1, 195)
    start = obs.altitude or 0.0
    t0 = time.monotonic()
    since: float | None = None  # when the daemon began flying
    try:
        while d.poll() is None and time.monotonic() - t0 < 120:
            t = time.monotonic()
            if since is None and _stage(logs) == "flying":
                since = t
            up = 0.0  # NED: -1 is 1 m/s^2 up
            if since is not None:
                up = -1.0 if t - since < 2.0 else (1.0 if t - since < 3.5 else 0.0)
            planner.mav.set_position_target_local_ned_send(
                0, 1, 191, 1, 0xC3F, 0, 0, 0, 0, 0, 0, 0, 0, up, 0, 0
            )
            time.sleep(0.05)
    finally:
        planner.close()
    code, out = _finish(d, ap, 60)
    s = _summary(logs)
    if not _armed(code, s, "SITL service flight armed"):
        return
    assert code == 0, out
    assert s["vehicle_state"] == "landed and disarmed" and s["failsafe_reason"] is None, s
    assert obs.max_altitude - start > 0.5, (obs.max_altitude, start)
    _assert_landed_and_disarmed(obs)


def _answer_delays(tlog: Path) -> list[float]:
    """Time from each of the vehicle's TIMESYNC requests to our answer, from the tlog."""
    asked: dict[int, float] = {}
    delays = []
    for m in read_tlog(tlog):
        if m.get_type() != "TIMESYNC":
            continue
        if m.tc1 == 0 and m.get_srcComponent() == 1:
            asked[int(m.ts1)] = m._timestamp
        elif m.tc1 != 0 and m.get_srcComponent() != 1 and int(m.ts1) in asked:
            delays.append(m._timestamp - asked.pop(int(m.ts1)))
    return delays


def test_arducopter_check_fly_and_sigterm_over_tcp(autopilots: Rig, tmp_path: Path) -> None:
    """ArduCopter SITL on serial 0 (TCP): check before its estimator is ready (exit 1), the
    paper path at time scale 2, then a flight stopped by SIGTERM, on one booted autopilot."""
    ap = autopilots.start("ardupilot")
    code, report = _check(ap, "--flavor", "ardupilot", "--timeout", "5")
    assert code == 1, report
    assert any("position" in r for r in report["reasons"]), report["reasons"]
    obs = autopilots.observe(ap)
    logs = tmp_path / "paper"
    code, out = _finish(_run(ap, logs, "--time-scale", "2"), ap, 300)
    _assert_paper_flight(code, out, logs, obs)
    code, report = _check(ap, "--flavor", "ardupilot")
    _assert_ready(code, report)
    _sigterm_in_flight(ap, obs, tmp_path / "sigterm")
    _position_targets_fly_the_hop(ap, obs, tmp_path / "position")


@pytest.mark.parametrize(("baud", "time_scale"), [(57600, "2"), (921600, "5")])
def test_arducopter_paper_path_over_a_serial_line(
    autopilots: Rig, tmp_path: Path, baud: int, time_scale: str
) -> None:
    """ArduCopter's serial 0 on a pseudo-terminal at ``baud`` (``--serial0 uart:PTY:BAUD``),
    through the serial rig's relay paced at that speed, the daemon on the other end (the fast
    line on the paper path at 1/25 size, 5x: the suite's time; the slow one at 2x)."""
    with PacedRelay(tmp_path, baud) as relay:
        ap = autopilots.start("ardupilot", serial0=f"uart:{relay.device('a')}:{baud}")
        obs = autopilots.observe(ap)
        logs = tmp_path / "logs"
        d = spawn(
            "run", "--connect", str(relay.b_path), "--baud", str(baud), "--flavor", "ardupilot",
            "--time-scale", time_scale, "--log-dir", str(logs),
        )  # fmt: skip
        code, out = _finish(d, ap, 300)
        stats = relay.stats()
    s = _assert_paper_flight(code, out, logs, obs)
    assert s["link_budget"]["refusal"] is None
    assert stats["b->a"]["overflowed"] == 0, stats  # the daemon's uplink never overflowed

"""The daemon's whole life against the SITL peer, in one process (threads, loopback UDP/TCP):
a stop at every stage, the real autopilots' quirks (spool-up, unanswered parameters, a 1 Hz
heartbeat, bytes lost on a TCP close), and flights that cannot succeed.

Each test flies real time but short: a 3 s hop and small timeouts.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import premise
import pytest
from bridge_rig import sample

from firmware_bridge import framing
from firmware_bridge.config import BridgeConfig
from firmware_bridge.daemon import BridgeDaemon
from firmware_bridge.flavors import ARDUPILOT, PX4, Flavor
from firmware_bridge.flightlog import read_flight_log
from firmware_bridge.link import mavlink2 as M
from firmware_bridge.sitl import SitlConfig, SitlPeer
from rtalloc.sim.trajectory import load_waypoints

pytestmark = pytest.mark.e2e

HOP = "t,x,y,z\n0,0,0,0\n1.5,0,0,0.6\n3,0.2,0,0\n"
DEG = math.pi / 180


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Flight:
    """A peer and a daemon, each in a thread."""

    def __init__(
        self,
        tmp: Path,
        flavor: Flavor,
        sitl: SitlConfig | None = None,
        tcp: bool = False,
        path: str = HOP,
        **cfg: object,
    ) -> None:
        port = free_port(socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM)
        peer_url = f"tcpin:127.0.0.1:{port}" if tcp else f"udpin:127.0.0.1:{port}"
        daemon_url = f"tcp:127.0.0.1:{port}" if tcp else f"udpout:127.0.0.1:{port}"
        self.peer = SitlPeer([peer_url], flavor, sitl)
        (tmp / "hop.csv").write_text(path)
        defaults = {"prestream_time": 0.3, "connect_timeout": 10.0, "landing_timeout": 15.0}
        config = BridgeConfig(**{**defaults, **cfg})  # type: ignore[arg-type]
        self.log_dir = tmp / "logs"
        self.daemon = BridgeDaemon(
            daemon_url, flavor, load_waypoints(tmp / "hop.csv"), config, log_dir=self.log_dir
        )
        self.code: int | None = None
        self._peer_thread = threading.Thread(target=self.peer.run, daemon=True)
        self._daemon_thread = threading.Thread(target=self._run_daemon, daemon=True)

    def _run_daemon(self) -> None:
        self.code = self.daemon.run()

    def start(self) -> Flight:
        sample(os.getpid())  # the peer and the daemon are threads of this process
        self._peer_thread.start()
        self._daemon_thread.start()
        return self

    def wait_stage(self, stage: str, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while self.daemon.stage != stage:
            if time.monotonic() > end or not self._daemon_thread.is_alive():
                return False
            time.sleep(0.002)
        return True

    def stop_at(self, stage: str, delay: float = 0.0) -> bool:
        """Request a stop (what SIGINT/SIGTERM do) ``delay`` s after ``stage`` begins."""
        if not self.wait_stage(stage):
            return False
        time.sleep(delay)
        self.daemon.request_stop()
        return True

    def finish(self, timeout: float = 60.0) -> int | None:
        self._daemon_thread.join(timeout)
        assert not self._daemon_thread.is_alive(), "daemon did not finish"
        self.peer.stop()
        self._peer_thread.join(5)
        return self.code


SECURED = ("never connected", "never armed", "disarmed", "disarmed on the ground",
           "landed and disarmed")  # fmt: skip
STAGES = ["connecting", "setup", "pre-stream", "arming", "mode switch", "spool-up", "flying"]


@pytest.mark.parametrize("stage", STAGES)
def test_a_stop_at_any_stage_never_leaves_the_vehicle_armed_on_the_ground(tmp_path, stage):
    f = Flight(tmp_path, PX4).start()
    delay = 1.0 if stage == "flying" else 0.0
    assert f.stop_at(stage, delay)
    code = f.finish()
    peer, d = f.peer, f.daemon
    assert code == 0, d.events  # a signal is the operator's stop: not a failure
    on_ground = peer.plant.on_ground
    # Disarmed on the ground, or landing (and then landed and disarmed) in the air.
    assert not peer.armed or (not on_ground and peer.custom_mode == PX4.land_mode)
    assert d.vehicle_state in SECURED
    if stage in ("connecting", "setup", "pre-stream"):
        assert d.vehicle_state in ("never connected", "never armed")
        assert all(c.name != "arm" for c in d.commander.history)  # no ARM after the stop


def test_ardupilot_stopped_while_spooling_up_is_disarmed(tmp_path):
    f = Flight(tmp_path, ARDUPILOT).start()
    assert f.stop_at("spool-up", 0.5)
    assert f.finish() == 0
    assert not f.peer.armed and f.daemon.vehicle_state == "disarmed on the ground"


def test_px4_flight_quirks_are_handled_and_reported(tmp_path):
    """Unanswered first parameter request, 1 Hz heartbeat, EVENT notifications, spool-up."""
    f = Flight(tmp_path, PX4).start()
    assert f.finish() == 0
    d = f.daemon
    assert d.outcome == "trajectory done" and d.vehicle_state == "landed and disarmed"
    assert d.session.setpoints.hover_fraction == pytest.approx(f.peer.param("MPC_THR_HOVER"))
    by_name = {c.name: c for c in d.commander.history}
    # The OFFBOARD switch is acknowledged at once and seen in the next 1 Hz heartbeat: one send.
    assert by_name["mode OFFBOARD"].attempts == 1 and by_name["mode OFFBOARD"].confirmed
    assert by_name["arm"].attempts == 1 and by_name["land"].confirmed
    events = [n for n in d.vehicle.notifications if n.source == "EVENT"]
    assert len(events) >= 2  # armed, disarmed after landing
    summary = (f.log_dir / "bridge.json").read_text()
    assert '"EVENT"' in summary
    log = read_flight_log(f.log_dir)
    # The trajectory started after the spool-up: the first reference is the start position.
    assert np.linalg.norm(log["position_ref"][0] - log["position"][0]) < 0.02
    # metrics.json in the schema of rtalloc simulate / run, from the same rows.
    doc = json.loads((f.log_dir / "metrics.json").read_text())
    assert doc["mode"] == "bridge" and doc["schema"].startswith("rtalloc.sim.metrics/")
    m = doc["methods"]["bridge"]
    err = log["position_ref"] - log["position"]
    assert m["rms_position_error_norm_m"] == pytest.approx(
        float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    )
    assert m["samples_outside_bounds"] == 0 and m["max_rotor_speed_rad_s"] is None


def test_ardupilot_over_tcp_lands_before_closing_and_restores_guid_options(tmp_path):
    """The peer drops bytes it has not parsed when the client closes (as ArduCopter SITL):
    LAND must be acknowledged and seen before the daemon closes the link."""
    f = Flight(tmp_path, ARDUPILOT, tcp=True).start()
    assert f.finish() == 0
    d, peer = f.daemon, f.peer
    assert d.vehicle_state == "landed and disarmed" and not peer.armed
    assert peer.param("GUID_OPTIONS") == 0.0  # restored
    assert d.session.setpoints.angle_boost  # ATC_ANG_BOOST = 1: the daemon undid the boost
    z = read_flight_log(f.log_dir)["position"][:, 2]
    top = float(z.max())  # the hop's 0.6 m: no overshoot from wound-up integrators
    if premise.bounded("TCP hop top 0.6 +- 0.1 m", abs(top - 0.6) <= 0.1, f"{top:.3f} m"):
        assert top == pytest.approx(0.6, abs=0.1)
    else:
        assert top < 0.7  # starved, it may fall short; overshoot is never excused


def test_heavier_vehicle_flies_with_thrust_bound_relative_to_hover(tmp_path):
    """mass = 3.0 kg (the ArduCopter SITL quad): U1 is bounded relative to its hover thrust."""
    f = Flight(tmp_path, PX4, mass=3.0).start()
    assert f.finish() == 0
    d = f.daemon
    assert d.flight.bounds is not None and d.flight.bounds.upper[3] > 1.5 * 3.0 * 9.81
    assert d.outcome == "trajectory done"
    assert read_flight_log(f.log_dir)["position"][:, 2].max() > 0.4


def test_no_lift_off_ends_in_failure_and_disarm(tmp_path):
    sitl = SitlConfig()
    f = Flight(tmp_path, PX4, sitl, liftoff_timeout=1.0)
    f.peer.param_values["SIM_ENGINE_MUL"] = f.peer.param_values["SIM_ENGINE_MUL"].with_value(0.3)
    f.start()
    code = f.finish()
    d = f.daemon
    assert code == 3 and d.outcome == "no lift-off"
    assert d.vehicle_state == "disarmed on the ground" and not f.peer.armed


def test_yaw_is_held_relative_to_the_start_heading(tmp_path):
    f = Flight(tmp_path, PX4, SitlConfig(initial_yaw=90 * DEG)).start()
    assert f.finish() == 0
    psi = read_flight_log(f.log_dir)["zeta"][:, 2]
    assert np.allclose(psi, 90 * DEG, atol=1e-3)


def test_free_yaw_stays_within_seven_degrees_of_the_start_heading(tmp_path):
    f = Flight(tmp_path, PX4, SitlConfig(initial_yaw=90 * DEG), yaw_mode="free").start()
    assert f.finish() == 0
    psi = read_flight_log(f.log_dir)["zeta"][:, 2]
    assert np.all(np.abs(psi - 90 * DEG) <= 7 * DEG + 1e-9)


def test_unreadable_hover_throttle_refuses_or_is_assumed_loudly(tmp_path):
    never = SitlConfig(unanswered_param_every=1)
    (tmp_path / "a").mkdir()
    f = Flight(tmp_path / "a", PX4, never, param_attempts=2).start()
    assert f.finish() == 1
    assert "MPC_THR_HOVER" in f.daemon.outcome and f.daemon.vehicle_state == "never armed"
    (tmp_path / "b").mkdir()
    g = Flight(tmp_path / "b", PX4, SitlConfig(unanswered_param_every=1), param_attempts=2,
               hover_fraction=0.32).start()  # fmt: skip
    assert g.finish() == 0
    assert g.daemon.counts["hover_assumed"] == 1
    assert any("ASSUMING hover throttle 0.32" in e for _, e in g.daemon.events)


def test_tcp_drop_mid_flight_never_blocks_the_loop(tmp_path):
    f = Flight(tmp_path, ARDUPILOT, tcp=True).start()
    assert f.wait_stage("flying")
    time.sleep(1.5)
    # The autopilot side drops the connection (as a USB-serial bridge or SITL restart would).
    tcp = f.peer.links[0].tcp
    assert tcp is not None and tcp.sock is not None
    tcp.sock.shutdown(socket.SHUT_RDWR)
    code = f.finish()
    d = f.daemon
    assert d.link.counters["tcp_disconnect"] >= 1 and d.link.counters["tcp_connect"] >= 2
    stats = d.flight.loop_stats
    # pymavlink's own reconnect slept ~5 s; a loaded CI machine may stall the loop a few tens of
    # ms, so the bound sits at 0.25 s, far below the stall it guards against (and below PX4's
    # 1 s offboard timeout).
    assert stats is not None and stats.lateness.max() < 0.25
    assert not f.peer.armed and code in (0, 3)


#: Allocations replaced by what no allocator may send: NaN, infinity, a roll past 90 deg, a
#: thrust past full (call number: zeta).
POISON = {
    30: [math.nan, 0.0, 0.0, 6.0],
    40: [0.0, math.inf, 0.0, 6.0],
    50: [2.0, 0.0, 0.0, 6.0],
    60: [0.0, 0.0, 0.0, 1e6],
}


class _Poisoned:
    """The flight's allocator, with the answers of :data:`POISON` replaced."""

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, 0

    def allocate(self, tau, zeta_prev, deadline=None):
        result = self.inner.allocate(tau, zeta_prev, deadline=deadline)
        self.calls += 1
        bad = POISON.get(self.calls)
        if bad is not None:
            result.zeta = np.array(bad)
        return result

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def test_a_setpoint_that_is_not_finite_or_out_of_range_is_never_sent(tmp_path):
    """The daemon's last guard (send_attitude): whatever the allocator answers, the vehicle
    gets a unit quaternion and a thrust in [0, 1]; the bad ones become level hover, counted."""
    f = Flight(tmp_path, PX4)
    d = f.daemon
    prepare = d.flight.prepare_allocator

    def poisoned(heading: float):
        d.flight.allocator = _Poisoned(prepare(heading))
        return d.flight.allocator

    d.flight.prepare_allocator = poisoned  # type: ignore[method-assign]
    f.start()
    assert f.finish() == 0, d.events
    assert d.counts["unsafe_setpoints"] == len(POISON)
    assert f.peer.rejected_targets == 0  # nothing non-unit, non-finite or out of range arrived
    assert d.vehicle_state == "landed and disarmed"


def _in_flight(f: Flight, seconds: float) -> None:
    assert f.wait_stage("flying"), f.daemon.events
    time.sleep(seconds)


def test_lost_vehicle_heartbeat_fails_safe_and_an_unconfirmed_landing_is_exit_4(tmp_path):
    """The vehicle's HEARTBEATs stop (its state keeps coming): the heartbeat failsafe, LAND
    sent blind, and since the vehicle never speaks again exit 4, "vehicle lost"."""
    long_hop = "t,x,y,z\n0,0,0,0\n2,0,0,0.6\n9,0,0,0.6\n10,0,0,0\n"
    f = Flight(tmp_path, PX4, path=long_hop, connect_timeout=3.0)
    link = f.peer.links[0]
    write = link.transport.write
    mute = threading.Event()

    def no_heartbeat(data: bytes) -> bool:
        if mute.is_set() and framing.message_id(data) == M.MAVLINK_MSG_ID_HEARTBEAT:
            return True  # "sent": the daemon never hears it
        return write(data)

    link.transport.write = no_heartbeat  # type: ignore[method-assign]
    f.start()
    _in_flight(f, 0.5)
    mute.set()
    code = f.finish()
    d = f.daemon
    assert d.failsafe_reason == "vehicle heartbeat lost", d.events
    assert code == 4 and d.vehicle_state.startswith("UNKNOWN: vehicle lost"), d.vehicle_state


def test_tracking_error_fails_safe_then_lands(tmp_path):
    """Thrust cut to 30 % after lift-off: the position error passes max_position_error and
    stays, the tracking failsafe fires after tracking_error_time, the vehicle is landed."""
    f = Flight(tmp_path, PX4, path="t,x,y,z\n0,0,0,0\n2,0,0,1\n8,0,0,1\n10,0,0,0\n",
               max_position_error=0.3, tracking_error_time=0.5)  # fmt: skip
    f.start()
    _in_flight(f, 2.5)
    values = f.peer.param_values
    values["SIM_ENGINE_MUL"] = values["SIM_ENGINE_MUL"].with_value(0.3)
    code = f.finish()
    d = f.daemon
    assert d.failsafe_reason == "tracking error above 0.3 m for 0.5 s", d.events
    assert code == 3 and d.outcome == "failsafe"
    assert d.vehicle_state in ("landed and disarmed", "disarmed on the ground"), d.vehicle_state


def test_a_pilot_taking_over_stops_the_commands_and_leaves_the_vehicle_to_them(tmp_path):
    f = Flight(tmp_path, PX4)
    f.start()
    _in_flight(f, 0.8)
    sent = f.daemon.counts["setpoints_sent"]
    f.peer._set_mode(PX4.hold_mode)  # the pilot's switch: the vehicle leaves OFFBOARD
    code = f.finish()
    d = f.daemon
    assert code == 3 and d.outcome == "pilot took over", d.events
    assert d.vehicle_state.startswith("in the pilot's hands"), d.vehicle_state
    assert f.peer.armed  # not disarmed, not landed by the daemon
    assert d.counts["setpoints_sent"] - sent < 0.5 * d.config.rate  # stopped within a tick or so
    assert not any(c.name == "land" for c in d.commander.history)


#: Ends 0.8 m up: the trajectory leaves the vehicle in the air for LAND.
HIGH_END = "t,x,y,z\n0,0,0,0\n1.5,0,0,0.8\n3,0.2,0,0.8\n"


def _refuse_land(f: Flight) -> None:
    values = f.peer.param_values
    values["SIM_LAND_REFUSE"] = values["SIM_LAND_REFUSE"].with_value(1.0)


def _sample_plant(f: Flight, out: list[list[float]]) -> threading.Thread:
    """The peer's true state every 10 ms until its thread ends (the descent's speed)."""

    def run() -> None:
        while f._peer_thread.is_alive():
            out.append(f.peer.plant.state_values())
            time.sleep(0.01)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("flavor", [PX4, ARDUPILOT], ids=["px4", "ardupilot"])
def test_land_refused_in_the_air_the_daemon_flies_down_and_disarms(tmp_path, flavor):
    """The autopilot answers every LAND with TEMPORARILY_REJECTED (PX4 SITL did, with no valid
    baro): the daemon descends on its own loop at own_descent_speed, and disarms on the ground.
    Without the own descent this flight exits 4 with the vehicle armed in the air."""
    f = Flight(tmp_path, flavor, path=HIGH_END, landing_timeout=10.0)
    _refuse_land(f)
    f.start()
    states: list[list[float]] = []
    sampler = _sample_plant(f, states)
    code = f.finish(timeout=90.0)
    sampler.join(2)
    d = f.daemon
    assert code == 0, d.events
    assert d.vehicle_state == "landed by the daemon (LAND refused) and disarmed", d.events
    assert not f.peer.armed and f.peer.plant.on_ground
    assert d.counts["own_descents"] == 1 and d.counts["unsafe_setpoints"] == 0
    assert f.peer.custom_mode in flavor.offboard_modes  # LAND was never entered
    lands = [c for c in d.commander.history if c.name == "land"]
    assert lands and not lands[0].ok and lands[0].result == M.MAV_RESULT_TEMPORARILY_REJECTED
    x = np.array(states)
    down = -x[:, 5].min()  # the fastest descent [m/s], z up
    # At most own_descent_speed (0.5) and the touchdown's, never a fall: 0.49 m/s measured.
    assert 0.3 < down < 0.7, down
    events = [e for _, e in d.events]
    assert any("the daemon flies the vehicle down itself" in e for e in events)
    assert "own descent ended: on the ground" in events


def test_land_refused_with_the_state_unusable_is_left_armed_and_said(tmp_path):
    """No own descent on stale state (flying blind is worse than the autopilot's failsafe): the
    daemon says the vehicle is armed and exits 4."""
    f = Flight(tmp_path, PX4, path="t,x,y,z\n0,0,0,0\n1.5,0,0,0.8\n8,0,0,0.8\n")
    _refuse_land(f)
    f.start()
    _in_flight(f, 2.5)
    values = f.peer.param_values
    values["SIM_POS_BLOCK"] = values["SIM_POS_BLOCK"].with_value(1.0)
    code = f.finish(timeout=90.0)
    d = f.daemon
    # Blocked positions: the age bound (0.25 s) or the timeout (0.5 s), whichever comes first.
    assert d.failsafe_reason is not None and d.failsafe_reason.startswith("state "), d.events
    assert code == 4 and d.vehicle_state.startswith("ARMED, LAND not confirmed"), d.vehicle_state
    assert "own_descents" not in d.counts
    assert any("no own descent: state " in e for _, e in d.events), d.events


def test_land_refused_without_own_descent_is_left_armed_and_said(tmp_path):
    f = Flight(tmp_path, PX4, path=HIGH_END, own_descent_speed=0.0)
    _refuse_land(f)
    f.start()
    code = f.finish(timeout=90.0)
    d = f.daemon
    assert code == 4 and d.vehicle_state.startswith("ARMED, LAND not confirmed"), d.vehicle_state
    assert any("no own descent: own_descent_speed is 0" in e for _, e in d.events), d.events

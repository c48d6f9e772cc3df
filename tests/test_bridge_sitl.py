"""The SITL peer in-process: modes, arming, thrust semantics, timeouts, parameters, messages.

The peer's loop is driven tick by tick on a simulated clock (each tick is 4 ms of plant time and
of peer time), so these tests run faster than real time and do not depend on machine load.
"""

from __future__ import annotations

import math
import socket
import time

import pytest

from firmware_bridge import frames
from firmware_bridge.flavors import ARDUPILOT, PX4, px4_custom_mode
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.sitl import SitlPeer

M = mavlink2


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    def __init__(self, flavor) -> None:
        port = free_port()
        self.k = 0
        self.peer = SitlPeer([f"udpin:127.0.0.1:{port}"], flavor, clock=self.clock)
        self.gcs = MavLink(f"udpout:127.0.0.1:{port}", 1, 191)
        self.inbox: list = []

    def clock(self) -> float:
        return self.k * 0.004

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            time.sleep(0.0002)  # let datagrams arrive
            self.peer.tick(self.k, 0.0)
            self.k += 1
            self.inbox.extend(self.gcs.poll())

    def settle(self, seconds: float = 0.1) -> None:
        """Receive what is still in flight, without advancing the peer."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.inbox.extend(self.gcs.poll())
            time.sleep(0.005)

    def take(self, kind: str) -> list:
        found = [m for m in self.inbox if m.get_type() == kind]
        self.inbox = [m for m in self.inbox if m.get_type() != kind]
        return found

    def command(self, cmd: int, *p: float) -> int:
        params = [*p, 0, 0, 0, 0, 0, 0, 0][:7]
        self.take("COMMAND_ACK")
        self.gcs.mav.command_long_send(1, 1, cmd, 0, *params)
        for _ in range(50):
            self.tick()
            acks = [a for a in self.take("COMMAND_ACK") if a.command == cmd]
            if acks:
                return int(acks[-1].result)
        raise AssertionError(f"no ACK for {cmd}")

    def spool(self) -> None:
        """Let the motors start after arming (the peer models each flavor's spool-up)."""
        self.tick(round(2.5 / 0.004))

    def attitude(self, phi: float, theta: float, psi: float, thrust: float, mask: int = 7):
        q = frames.attitude_quaternion_ned(phi, theta, psi)
        self.gcs.mav.set_attitude_target_send(0, 1, 1, mask, list(q), 0, 0, 0, thrust)

    def fly(self, seconds: float, thrust: float, angles=(0.0, 0.0, 0.0)) -> None:
        for _ in range(round(seconds / self.peer.period)):
            self.attitude(*angles, thrust)
            self.tick()

    def close(self) -> None:
        for link in self.peer.links:
            link.close()
        self.gcs.close()


@pytest.fixture
def px4():
    rig = Rig(PX4)
    yield rig
    rig.close()


@pytest.fixture
def apm():
    rig = Rig(ARDUPILOT)
    yield rig
    rig.close()


def test_heartbeat_identity_and_mode_encoding(px4: Rig) -> None:
    px4.gcs.mav.heartbeat_send(18, 8, 0, 0, 4)  # say hello so the peer knows where we are
    px4.tick(300)  # 1.2 s: the heartbeat is due at once, then at 1 Hz
    hb = px4.take("HEARTBEAT")
    assert hb, "no heartbeat"
    h = hb[-1]
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    assert h.type == M.MAV_TYPE_QUADROTOR and h.autopilot == M.MAV_AUTOPILOT_PX4
    assert h.custom_mode == px4_custom_mode(3) and not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    for kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"):
        assert px4.take(kind), kind


def test_px4_offboard_needs_prestream_then_follows_targets(px4: Rig) -> None:
    assert px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    px4.spool()
    p1, p2, p3 = PX4.set_mode_params(PX4.offboard_mode)
    assert px4.command(M.MAV_CMD_DO_SET_MODE, p1, p2, p3) == M.MAV_RESULT_DENIED
    px4.fly(0.2, 0.0)  # pre-stream
    assert px4.command(M.MAV_CMD_DO_SET_MODE, p1, p2, p3) == M.MAV_RESULT_ACCEPTED
    assert px4.peer.custom_mode == 0x60000 and px4.peer.in_offboard()
    hover = px4.peer.param("MPC_THR_HOVER")
    px4.fly(2.0, hover + 0.1)
    z = px4.peer.plant.state_values()[2]
    assert z > 0.5  # climbs with thrust above hover
    # A 10 deg roll target is followed (world frame: phi = roll).
    px4.fly(1.0, hover, (math.radians(10.0), 0.0, 0.0))
    assert px4.peer.plant.state_values()[6] == pytest.approx(math.radians(10.0), abs=0.02)


def test_targets_ignored_unless_armed_and_offboard(px4: Rig) -> None:
    px4.fly(0.5, 0.9)
    assert px4.peer.plant.state_values()[2] == 0.0  # disarmed: nothing happens
    px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    px4.fly(0.5, 0.9)
    assert px4.peer.plant.state_values()[2] < 0.05  # armed in POSCTL: holds on the ground


def test_non_unit_quaternion_is_rejected(px4: Rig) -> None:
    px4.gcs.mav.set_attitude_target_send(0, 1, 1, 7, [0.9, 0.1, 0.0, 0.0], 0, 0, 0, 0.5)
    px4.tick(5)
    assert px4.peer.rejected_targets == 1 and px4.peer.targets_received == 0


def test_px4_offboard_loss_lands(px4: Rig) -> None:
    px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    px4.spool()
    px4.fly(0.2, 0.0)
    p = PX4.set_mode_params(PX4.offboard_mode)
    px4.command(M.MAV_CMD_DO_SET_MODE, *p)
    hover = px4.peer.param("MPC_THR_HOVER")
    px4.fly(1.0, hover + 0.05)
    px4.fly(1.0, hover)
    assert px4.peer.plant.state_values()[2] > 0.3
    px4.tick(round(0.9 / 0.004))
    assert px4.peer.custom_mode == PX4.offboard_mode
    px4.tick(round(0.15 / 0.004))  # COM_OF_LOSS_T = 1 s without a target
    assert px4.peer.custom_mode == PX4.land_mode
    px4.tick(round(15 / 0.004))  # descends at 0.7 m/s and disarms
    assert px4.peer.plant.on_ground and not px4.peer.armed


def test_ardupilot_thrust_semantics(apm: Rig) -> None:
    apm.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    apm.spool()
    p = ARDUPILOT.set_mode_params(ARDUPILOT.offboard_mode)
    assert apm.command(M.MAV_CMD_DO_SET_MODE, *p) == M.MAV_RESULT_ACCEPTED  # no pre-stream
    # Default: thrust is a climb rate; 0.75 climbs at 1.25 m/s (half of WPNAV_SPEED_UP).
    apm.fly(3.0, 0.75)
    vz = apm.peer.plant.state_values()[5]
    assert vz == pytest.approx(1.25, abs=0.1)
    apm.fly(2.0, 0.5)
    assert abs(apm.peer.plant.state_values()[5]) < 0.1  # 0.5 holds altitude
    # GUID_OPTIONS bit 3: raw thrust. Hover throttle holds, more climbs.
    apm.gcs.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8, M.MAV_PARAM_TYPE_INT32)
    apm.tick(3)
    assert apm.take("PARAM_VALUE")[-1].param_value == 8
    hover = apm.peer.param("MOT_THST_HOVER")
    apm.fly(2.0, hover)
    assert abs(apm.peer.plant.state_values()[5]) < 0.3
    apm.fly(1.0, hover + 0.1)
    assert apm.peer.plant.state_values()[5] > 1.0


def test_ardupilot_guid_timeout_levels_and_holds(apm: Rig) -> None:
    apm.gcs.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 0.3, M.MAV_PARAM_TYPE_REAL32)
    apm.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    apm.spool()
    apm.command(M.MAV_CMD_DO_SET_MODE, *ARDUPILOT.set_mode_params(ARDUPILOT.offboard_mode))
    apm.fly(2.0, 0.8)
    apm.fly(0.5, 0.5, (math.radians(8.0), 0.0, math.radians(5.0)))
    apm.tick(600)  # 2.4 s without targets, timeout 0.3 s
    x = apm.peer.plant.state_values()
    assert apm.peer.custom_mode == ARDUPILOT.offboard_mode  # stays in GUIDED_NOGPS
    assert abs(x[6]) < math.radians(1.0) and abs(x[7]) < math.radians(1.0)  # levelled
    assert x[8] == pytest.approx(math.radians(5.0), abs=math.radians(1.0))  # yaw kept
    assert abs(x[5]) < 0.15 and x[2] > 0.5  # climb rate 0, still flying


def test_parameters_and_requested_messages(apm: Rig) -> None:
    apm.gcs.mav.param_request_list_send(1, 1)
    apm.tick(3)
    values = apm.take("PARAM_VALUE")
    names = {str(v.param_id) for v in values}
    assert {"GUID_OPTIONS", "MOT_THST_HOVER", "GUID_TIMEOUT"} <= names
    assert all(v.param_count == len(apm.peer.param_values) for v in values)
    apm.gcs.mav.param_request_read_send(1, 1, b"MOT_THST_HOVER", -1)
    apm.tick(3)
    (v,) = apm.take("PARAM_VALUE")
    assert v.param_value == pytest.approx(apm.peer.params.hover_thrust / apm.peer.params.max_thrust)
    assert apm.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    assert apm.take("AUTOPILOT_VERSION")
    assert apm.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert apm.take("HOME_POSITION")
    assert apm.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_UNSUPPORTED
    assert apm.command(12345) == M.MAV_RESULT_UNSUPPORTED


def test_set_message_interval(px4: Rig) -> None:
    px4.gcs.mav.heartbeat_send(18, 8, 0, 0, 4)
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert px4.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == 0
    px4.take("LOCAL_POSITION_NED")
    px4.tick(100)
    assert px4.take("LOCAL_POSITION_NED") == []
    assert px4.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 4000) == 0  # 250 Hz
    px4.take("LOCAL_POSITION_NED")
    px4.tick(50)
    px4.settle()
    assert len(px4.take("LOCAL_POSITION_NED")) >= 49  # one per tick


def test_takeoff_and_land_commands(px4: Rig) -> None:
    assert px4.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == M.MAV_RESULT_DENIED
    px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert px4.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == 0
    px4.tick(2500)
    assert px4.peer.plant.state_values()[2] == pytest.approx(2.0, abs=0.1)
    assert px4.command(M.MAV_CMD_NAV_LAND) == 0
    assert px4.peer.custom_mode == PX4.land_mode
    px4.tick(2500)
    assert px4.peer.plant.on_ground and not px4.peer.armed


def test_nan_command_parameters_do_not_stop_the_peer(px4: Rig) -> None:
    """MAVSDK sends NaN in unused COMMAND_LONG parameters; absurd content is never a crash."""
    nan = float("nan")
    px4.gcs.mav.command_long_send(
        1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, nan, nan, nan, nan, nan, nan
    )
    px4.gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, nan, 0, 0, 0, 0, 0)
    px4.gcs.mav.param_request_read_send(1, 1, b"\xff\xfe", 32000)
    px4.tick(10)
    assert px4.peer.armed
    assert px4.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0


def test_message_intervals_are_per_link() -> None:
    """A ground station that turns LOCAL_POSITION_NED off on its link leaves the companion's
    stream alone (before, one shared table starved the daemon into a failsafe)."""
    p1, p2 = free_port(), free_port()
    k = [0]
    peer = SitlPeer(
        [f"udpin:127.0.0.1:{p1}", f"udpin:127.0.0.1:{p2}"], PX4, clock=lambda: k[0] * 0.004
    )
    companion = MavLink(f"udpout:127.0.0.1:{p1}", 1, 191)
    gcs = MavLink(f"udpout:127.0.0.1:{p2}", 1, 190)
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    got = {"companion": 0, "gcs": 0}

    def run(n: int) -> None:
        for _ in range(n):
            time.sleep(0.0002)
            peer.tick(k[0], 0.0)
            k[0] += 1
            for name, link in (("companion", companion), ("gcs", gcs)):
                got[name] += sum(m.get_type() == "LOCAL_POSITION_NED" for m in link.poll())

    companion.mav.heartbeat_send(18, 8, 0, 0, 4)
    gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, lpn, -1, 0, 0, 0, 0, 0)
    run(10)
    got.update(companion=0, gcs=0)
    run(250)  # 1 s
    assert got["gcs"] == 0 and got["companion"] >= 25  # 30 Hz default on the companion link
    for link in (*peer.links, companion, gcs):
        link.close()


@pytest.mark.parametrize(
    ("name", "value"),
    [("COM_OF_LOSS_T", 1e9), ("COM_OF_LOSS_T", -1.0), ("MPC_THR_HOVER", 0.0),
     ("MPC_THR_HOVER", float("nan")), ("MPC_TILTMAX_AIR", 179.0)],
)  # fmt: skip
def test_out_of_range_parameters_are_refused_with_the_old_value(px4: Rig, name, value) -> None:
    old = px4.peer.param(name)
    px4.gcs.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    px4.tick(3)
    px4.settle(0.05)
    (reply,) = px4.take("PARAM_VALUE")
    assert reply.param_value == pytest.approx(old) and px4.peer.param(name) == old
    assert px4.peer.refused_params == 1


def _offboard(px4: Rig) -> None:
    px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    px4.spool()
    px4.fly(0.2, 0.0)
    assert px4.command(M.MAV_CMD_DO_SET_MODE, *PX4.set_mode_params(PX4.offboard_mode)) == 0


def test_tilt_limit_applies_to_any_unit_quaternion(px4: Rig) -> None:
    _offboard(px4)
    hover = px4.peer.param("MPC_THR_HOVER")
    px4.fly(1.5, hover + 0.1)
    px4.fly(1.0, hover, (math.radians(176.0), 0.0, 0.0))  # nearly upside down, asked for
    phi, theta = px4.peer.plant.state_values()[6:8]
    tilt = math.acos(math.cos(phi) * math.cos(theta))
    assert tilt <= math.radians(45.0) + math.radians(2.0)  # MPC_TILTMAX_AIR, PID overshoot


def test_body_rate_targets_are_limited_and_stay_bounded(px4: Rig) -> None:
    _offboard(px4)
    hover = px4.peer.param("MPC_THR_HOVER")
    px4.fly(1.5, hover + 0.1)
    for _ in range(50):  # 0.2 s of a 3e38 rad/s roll-rate target
        px4.gcs.mav.set_attitude_target_send(0, 1, 1, 128 | 6, [1, 0, 0, 0], 3e38, 0, 0, hover)
        px4.tick()
    phi = px4.peer.target[0]
    assert math.isfinite(phi) and abs(phi) <= math.radians(45.0) + 1e-9
    assert abs(phi) <= math.radians(220.0) * 0.2 + 1e-6  # MC_ROLLRATE_MAX for 0.2 s


def test_ardupilot_motors_stay_stopped_for_two_seconds_after_arming(apm: Rig) -> None:
    apm.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    apm.command(M.MAV_CMD_DO_SET_MODE, *ARDUPILOT.set_mode_params(ARDUPILOT.offboard_mode))
    apm.gcs.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8, M.MAV_PARAM_TYPE_INT32)
    apm.fly(1.8, 0.9)  # full raw thrust asked for: the motors are still stopped
    assert apm.peer.plant.state_values()[2] == 0.0
    apm.fly(1.0, 0.9)  # spooled up by 2.3 s
    assert apm.peer.plant.state_values()[2] > 0.1


def test_px4_leaves_a_parameter_request_unanswered(px4: Rig) -> None:
    for expect in (0, 1, 1, 1, 1, 0):  # the first, then every fifth
        px4.gcs.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
        px4.tick(3)
        px4.settle(0.03)
        assert len(px4.take("PARAM_VALUE")) == expect


def test_notifications_px4_events_and_ardupilot_statustext(px4: Rig, apm: Rig) -> None:
    px4.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    px4.settle(0.05)
    (ev,) = px4.take("EVENT")  # decoded although pymavlink's dialect lacks it
    assert ev.get_srcSystem() == 1 and (ev.log_levels & 0x0F) == M.MAV_SEVERITY_INFO
    apm.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    apm.settle(0.05)
    (st,) = apm.take("STATUSTEXT")
    assert "armed" in st.text


def test_ardupilot_tcp_link_loses_a_command_sent_just_before_closing() -> None:
    """ArduPilot SITL drops bytes it has not parsed when the client disconnects."""
    port = free_port()
    k = [0]
    peer = SitlPeer([f"tcpin:127.0.0.1:{port}"], ARDUPILOT, clock=lambda: k[0] * 0.004)

    def run(n: int) -> None:
        for _ in range(n):
            time.sleep(0.001)
            peer.tick(k[0], 0.0)
            k[0] += 1

    def client_arms(wait_before_close: float) -> None:
        c = MavLink(f"tcp:127.0.0.1:{port}", 1, 191)
        run(20)
        c.poll()
        c.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        end = time.monotonic() + wait_before_close
        while time.monotonic() < end:
            run(1)
            c.poll()
        c.close()
        run(20)

    client_arms(0.0)
    assert not peer.armed and peer.links[0].counters["lost_on_disconnect"] > 0
    client_arms(0.2)  # waiting (for the ACK) before closing: it arrives
    assert peer.armed
    peer.links[0].close()


@pytest.mark.parametrize("flavor", [ARDUPILOT, PX4], ids=["ardupilot", "px4"])
def test_timesync_answers_are_dated_as_each_autopilot_dates_them(flavor) -> None:
    """PX4 dates its TIMESYNC answer at the reply. ArduPilot dates it at the request's
    estimated arrival: the read less the request's nominal 30 bytes and every byte read after
    it, at SERIAL0_BAUD (115,200) whatever the link (measured on ArduCopter SITL over TCP:
    150 bytes after a request moved its answer 13 ms earlier)."""
    r = Rig(flavor)
    r.tick(5)
    enc = M.MAVLink(None, 1, 191)

    def frame(msg) -> bytes:  # its own sequence number (a repeated one is a duplicate)
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    setpoint = enc.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    three = b"".join(frame(setpoint) for _ in range(3))
    dated = {}
    for ts1, after in ((1111, b""), (2222, three)):
        r.gcs.write(frame(enc.timesync_encode(0, ts1)) + after)
        now = r.clock()
        r.tick()
        r.settle(0.05)
        (answer,) = [m for m in r.take("TIMESYNC") if m.ts1 == ts1]
        dated[ts1] = now - answer.tc1 * 1e-9
    if flavor is PX4:
        assert dated == pytest.approx({1111: 0.0, 2222: 0.0}, abs=1e-6)
    else:
        per_byte = 10 / 115_200
        expected = {1111: 30 * per_byte, 2222: (30 + len(three)) * per_byte}
        assert dated == pytest.approx(expected, abs=1e-6)
        assert dated[2222] > 0.012  # as ArduCopter's 13 ms

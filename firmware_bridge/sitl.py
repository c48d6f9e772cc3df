"""A SITL-style MAVLink autopilot around rtalloc's internal plant (``firmware-bridge sitl``).

It runs the 6-DOF plant in real time with the paper's attitude PID (eq 28) as its inner loop and
speaks enough MAVLink, in the dialect of either PX4 or ArduPilot Copter, for the bridge daemon,
MAVSDK (``offboard.set_attitude``) and MAVProxy to connect, arm, switch mode and fly it:

* HEARTBEAT at 1 Hz from sysid 1 / compid 1 with the flavor's mode encoding and the armed flag;
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, SYS_STATUS, EXTENDED_SYS_STATE,
  HOME_POSITION and ATTITUDE_TARGET at default rates, changed by SET_MESSAGE_INTERVAL (511);
  REQUEST_MESSAGE (512) for AUTOPILOT_VERSION, HOME_POSITION and every streamed message.
* COMMAND_LONG arm/disarm (400), DO_SET_MODE (176), takeoff (22), land (21), with COMMAND_ACK;
  SET_MODE; PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for its parameters.
* SET_ATTITUDE_TARGET (unit quaternion FRD->NED, optional body rates per type_mask, thrust 0..1)
  is followed only when armed and in the flavor's offboard mode (PX4 OFFBOARD; ArduPilot GUIDED
  or GUIDED_NOGPS). Thrust: PX4 and ArduPilot with GUID_OPTIONS bit 3 use the thrust model of
  :class:`~firmware_bridge.frames.ThrustModel` (linear through the published hover throttle);
  ArduPilot otherwise reads it as a climb rate (0.5 holds, 1.0 climbs at WPNAV_SPEED_UP, 0.0
  sinks at WPNAV_SPEED_DN). A non-unit quaternion (off by more than 1e-3) is rejected (counted)
  and the vehicle holds level.
* When targets stop: PX4 switches to AUTO.LAND after COM_OF_LOSS_T (1 s); ArduPilot levels roll
  and pitch, keeps yaw and holds climb rate 0 after GUID_TIMEOUT (3 s), staying in its mode.
* PX4 accepts OFFBOARD only while setpoints are streaming (the last one less than 0.5 s old).

Several links can be open at once; telemetry goes to all, replies to the asking link. The
vehicle starts landed and disarmed at the home position; ground contact as in the plant.
Internal position hold (AUTO.LOITER, GUIDED without targets, take-off, land) uses rtalloc's
position PID and the saturated closed form.
"""

from __future__ import annotations

import logging
import math
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from firmware_bridge import frames
from firmware_bridge.flavors import (
    GUID_OPTIONS_RAW_THRUST,
    INT32,
    SIM_ENGINE_MUL,
    SIM_POS_BLOCK,
    Flavor,
)
from firmware_bridge.link import MavLink, mavlink2
from rtalloc.core.analytic import ClosedFormAllocator
from rtalloc.core.params import QuadParams
from rtalloc.rt.realtime import FixedRateLoop
from rtalloc.sim.control import (
    AttitudeController,
    PositionController,
    default_attitude_gains,
    default_position_gains,
)
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant

log = logging.getLogger(__name__)

M = mavlink2
ACCEPTED = M.MAV_RESULT_ACCEPTED
DENIED = M.MAV_RESULT_DENIED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED

#: Default telemetry intervals [s] per message id.
DEFAULT_INTERVALS: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 0.1,
}
HOME_LAT, HOME_LON, HOME_ALT = 473977420, 85455940, 488000  # degE7, degE7, mm
#: Tilt limit of the autopilot's own position hold [rad].
_HOLD_TILT = math.radians(20.0)
#: Horizontal acceleration limit of the autopilot's own position hold [m/s^2].
_HOLD_ACCEL = 3.0


@dataclass
class SitlConfig:
    """Options of :class:`SitlPeer`.

    Attributes
    ----------
    rate : float
        Inner loop rate [Hz] (attitude PID and telemetry scheduling); the plant runs at 1 kHz.
    params : QuadParams
        The simulated vehicle.
    system_id, component_id : int
        MAVLink ids (1/1: what MAVSDK expects of an autopilot).
    signing_key : bytes, optional
        MAVLink 2 signing on every link.
    motor_time_constant : float
        Plant motor lag [s].
    spool_up : bool
        Model the motors' start after arming (ArduCopter: stopped for 2 s, then 0.3 s of ramp;
        PX4: a ramp over COM_SPOOLUP_TIME).
    unanswered_param_every : int, optional
        Leave one PARAM_REQUEST_READ in this many unanswered, starting with the first (PX4 SITL
        was seen to; default 5 for PX4, 0 = off for ArduPilot).
    initial_yaw : float
        Heading of the vehicle at boot [rad, paper frame].
    tcp_parse_delay : float, optional
        On a ``tcpin`` link, bytes wait this long before they are parsed, and bytes still
        waiting when the client disconnects are lost (ArduPilot SITL; default 20 ms for
        ArduPilot, None = off for PX4).
    """

    rate: float = 250.0
    params: QuadParams = field(default_factory=QuadParams)
    system_id: int = 1
    component_id: int = 1
    signing_key: bytes | None = None
    motor_time_constant: float = 0.0
    spool_up: bool = True
    initial_yaw: float = 0.0
    unanswered_param_every: int | None = None
    tcp_parse_delay: float | None = -1.0  # -1: the flavor's default

    def resolved(self, flavor: Flavor) -> SitlConfig:
        """The flavor's defaults where a field was left at its marker."""
        every = self.unanswered_param_every
        if every is None:
            every = flavor.unanswered_param_every
        delay = self.tcp_parse_delay
        if delay is not None and delay < 0:
            delay = flavor.tcp_parse_delay
        return replace(self, unanswered_param_every=every, tcp_parse_delay=delay)


#: Event ids the PX4-flavoured peer sends (its own: PX4's ids live in PX4's event metadata).
_EVENT_ARMED, _EVENT_DISARMED, _EVENT_FAILSAFE, _EVENT_LANDED = 0x1000, 0x1001, 0x1002, 0x1003


class SitlPeer:
    """The simulated autopilot (see the module docstring)."""

    def __init__(
        self,
        urls: Sequence[str],
        flavor: Flavor,
        config: SitlConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not urls:
            raise ValueError("the SITL peer needs at least one --connect URL")
        self.config = cfg = (config or SitlConfig()).resolved(flavor)
        self.flavor = flavor
        self.params = cfg.params
        self.links = [
            MavLink(u, cfg.system_id, cfg.component_id, signing_key=cfg.signing_key, link_id=i)
            for i, u in enumerate(urls)
        ]
        self.period = 1.0 / cfg.rate
        physics_dt = self.period / max(1, round(self.period / 1e-3))
        self.plant = QuadrotorPlant(
            self.params,
            PlantConfig(physics_dt=physics_dt, motor_time_constant=cfg.motor_time_constant),
        )
        self._n_phys = round(self.period / physics_dt)
        if cfg.initial_yaw:
            x0 = [0.0] * 12
            x0[8] = cfg.initial_yaw
            self.plant.reset(x0)
        hover_fraction = self.params.hover_thrust / self.params.max_thrust
        self.param_values = flavor.parameters(hover_fraction)
        self.attitude = AttitudeController(default_attitude_gains(), self.params, self.period)
        self.position = PositionController(default_position_gains(), self.period)
        self.hold_allocator = ClosedFormAllocator(self.params, 0.0)
        self.armed = False
        self.custom_mode = flavor.initial_mode
        self.clock = clock
        self.t_boot = clock()
        # Telemetry intervals and due times per link: a ground station that slows or stops a
        # stream on its link changes nothing on the companion's link.
        self.intervals: list[dict[int, float]] = [dict(DEFAULT_INTERVALS) for _ in self.links]
        self._next_due: list[dict[int, float]] = [
            dict.fromkeys(DEFAULT_INTERVALS, 0.0) for _ in self.links
        ]
        self.param_requests = 0
        self.refused_params = 0
        self.notifications_sent = 0
        self._event_seq = 0
        self.armed_time = -math.inf
        for link in self.links:
            if link.tcp is not None and link.tcp.listen:
                link.tcp.parse_delay = self.config.tcp_parse_delay
        # Last attitude target: world-frame angles, thrust 0..1, time received, type_mask.
        self.target: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.target_thrust = 0.0
        self.target_time = -math.inf
        self.target_mask = 0
        self.rejected_targets = 0
        self.targets_received = 0
        self._hold_point: tuple[float, float, float] | None = None
        self._land_start: tuple[float, float] | None = None
        self._ground_since: float | None = None
        self.target_rates: tuple[float, float, float] | None = None
        self._u1 = 0.0
        self._ref = (0.0, 0.0, 0.0)
        self._stop = False

    # -- helpers --------------------------------------------------------------------------------
    def now(self) -> float:
        """Seconds since boot on the peer's clock (wall time; injectable for tests)."""
        return self.clock() - self.t_boot

    def time_boot_ms(self) -> int:
        return int(self.now() * 1000) & 0xFFFFFFFF

    @property
    def thrust_model(self) -> frames.ThrustModel:
        hover = self.param(self.flavor.hover_param)
        return frames.ThrustModel(self.params.hover_thrust, min(max(hover, 0.05), 0.95))

    def in_offboard(self) -> bool:
        return self.custom_mode in self.flavor.offboard_modes

    def _set_mode(self, mode: int) -> int:
        """Change mode; returns the MAV_RESULT."""
        f = self.flavor
        if mode not in f.known_modes():
            return UNSUPPORTED
        stale = self.now() - self.target_time > 0.5
        if f.needs_prestream and mode in f.offboard_modes and stale:
            return DENIED  # PX4: no OFFBOARD without a setpoint stream
        if mode != self.custom_mode:
            log.info("mode %s -> %s", f.mode_name(self.custom_mode), f.mode_name(mode))
            self._enter_mode(mode)
        return ACCEPTED

    def _enter_mode(self, mode: int) -> None:
        self.custom_mode = mode
        self._capture_hold()
        self._land_start = None

    def _capture_hold(self) -> None:
        """Hold where the vehicle is, at its current yaw (autopilot modes)."""
        x = self.plant.state_values()
        self._hold_point = (x[0], x[1], x[2])
        self.hold_allocator = ClosedFormAllocator(self.params, x[8])
        self.position.reset()

    def _arm(self, arm: bool, force: bool = False) -> int:
        if arm:
            if not self.armed:
                self.armed_time = self.now()
                self.notify("armed", _EVENT_ARMED)
            self.armed = True
            self._ground_since = self.now()
            self._capture_hold()
            return ACCEPTED
        if not self.plant.on_ground and not force:
            return DENIED
        self._disarm("disarmed by command")
        return ACCEPTED

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.notify(why, _EVENT_DISARMED)
        self.armed = False

    def notify(self, text: str, event_id: int, severity: int = M.MAV_SEVERITY_INFO) -> None:
        """A user notification on every link: PX4 sends EVENT (its events interface; the id
        is what a ground station looks up in PX4's event metadata), ArduPilot STATUSTEXT."""
        self.notifications_sent += 1
        self._event_seq = (self._event_seq + 1) % 65536
        for link in self.links:
            self.flavor.notify(
                link.mav, text, event_id, severity, self._event_seq, self.time_boot_ms()
            )

    # -- messages in ----------------------------------------------------------------------------
    def handle(self, link: MavLink, msg: Any) -> None:
        t = msg.get_type()
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is None:
            return
        try:
            handler(link, msg)
        except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
            # A well-formed message with absurd content (NaN where an integer belongs...) must
            # not stop the autopilot: drop it and count it.
            link.counters["bad_content"] += 1
            log.warning("ignored %s: %s", t, exc)

    def _on_set_attitude_target(self, link: MavLink, msg: Any) -> None:
        mask = int(msg.type_mask)
        q = list(msg.q)
        self.target_rates = None
        if not mask & frames.IGNORE_ATTITUDE:
            n = math.sqrt(sum(v * v for v in q))
            if not (math.isfinite(n) and abs(n - 1.0) <= 1e-3):
                self.rejected_targets += 1
                return
            self.target = frames.world_euler_from_ned_quaternion(q)
        elif (mask & frames.IGNORE_BODY_RATES) != frames.IGNORE_BODY_RATES:
            # Rates only: integrated into the attitude reference each period (FRD -> FLU).
            rates = (msg.body_roll_rate, -msg.body_pitch_rate, -msg.body_yaw_rate)
            if not all(math.isfinite(v) for v in rates):
                self.rejected_targets += 1
                return
            self.target_rates = rates
        if not mask & frames.IGNORE_THRUST:
            thrust = float(msg.thrust)
            if not math.isfinite(thrust):
                self.rejected_targets += 1
                return
            self.target_thrust = min(max(thrust, 0.0), 1.0)
        self.target_mask = mask
        self.target_time = self.now()
        self.targets_received += 1

    def _on_set_mode(self, link: MavLink, msg: Any) -> None:
        self._set_mode(int(msg.custom_mode))

    def _on_command_long(self, link: MavLink, msg: Any) -> None:
        cmd = int(msg.command)
        result = UNSUPPORTED
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm(msg.param1 > 0.5, force=_as_int(msg.param2) == 21196)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(
                self.flavor.custom_mode_from_command(_as_int(msg.param2), _as_int(msg.param3))
            )
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(msg.param7)
        elif cmd == M.MAV_CMD_NAV_LAND:
            result = self._set_mode(self.flavor.land_mode)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(link, _as_int(msg.param1), msg.param2)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            result = ACCEPTED if self._send_message(_as_int(msg.param1), [link]) else UNSUPPORTED
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = (
                ACCEPTED
                if self._send_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, [link])
                else DENIED
            )
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            result = (
                ACCEPTED if self._send_message(M.MAVLINK_MSG_ID_HOME_POSITION, [link]) else DENIED
            )
        link.mav.command_ack_send(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _takeoff(self, altitude: float) -> int:
        if not self.armed:
            return DENIED
        alt = float(altitude) if math.isfinite(altitude) and altitude > 0.5 else 2.5
        f = self.flavor
        if f.takeoff_mode is not None:
            self._enter_mode(f.takeoff_mode)
        elif self.custom_mode != f.hold_mode:
            return DENIED  # ArduPilot takes off in GUIDED only
        x = self.plant.state_values()
        self._hold_point = (x[0], x[1], alt)
        return ACCEPTED

    def _set_interval(self, link: MavLink, msg_id: int, interval_us: float) -> int:
        if msg_id not in DEFAULT_INTERVALS or not math.isfinite(interval_us):
            return UNSUPPORTED
        i = self.links.index(link)
        intervals = self.intervals[i]
        if interval_us < 0:
            intervals.pop(msg_id, None)
        elif interval_us == 0:
            intervals[msg_id] = DEFAULT_INTERVALS[msg_id]
        else:
            intervals[msg_id] = max(interval_us * 1e-6, self.period)
        self._next_due[i][msg_id] = 0.0
        return ACCEPTED

    def param(self, name: str) -> float:
        return self.param_values[name].value

    def _on_param_request_list(self, link: MavLink, msg: Any) -> None:
        for i, name in enumerate(self.param_values):
            self._send_param(link, name, i)

    def _on_param_request_read(self, link: MavLink, msg: Any) -> None:
        self.param_requests += 1
        every = self.config.unanswered_param_every
        if every and self.param_requests % every == 1 % every:
            return  # as PX4 SITL did with one request in five: the client must retry
        names = list(self.param_values)
        name = _param_name(msg.param_id)
        index = int(msg.param_index)
        if 0 <= index < len(names):
            name = names[index]
        if name in self.param_values:
            self._send_param(link, name, names.index(name))

    def _on_param_set(self, link: MavLink, msg: Any) -> None:
        name = _param_name(msg.param_id)
        if name not in self.param_values:
            return
        p = self.param_values[name]
        value = float(msg.param_value)
        if p.ptype == INT32 and math.isfinite(value):
            value = float(round(value))
        if math.isfinite(value) and p.lo <= value <= p.hi:
            self.param_values[name] = p.with_value(value)
        else:
            # Refused: the reply carries the unchanged value, as the autopilots answer.
            self.refused_params += 1
            log.warning("PARAM_SET %s = %r refused (range %g..%g)", name, value, p.lo, p.hi)
        self._send_param(link, name, list(self.param_values).index(name))

    def _send_param(self, link: MavLink, name: str, index: int) -> None:
        p = self.param_values[name]
        link.mav.param_value_send(name.encode(), p.value, p.ptype, len(self.param_values), index)

    # -- messages out ---------------------------------------------------------------------------
    def _send_message(self, msg_id: int, links: Sequence[MavLink]) -> bool:
        builder = _BUILDERS.get(msg_id)
        if builder is None:
            return False
        for link in links:
            builder(self, link.mav)
        return True

    def _telemetry(self, now: float) -> None:
        # Due times advance by the interval from the previous due time (no drift), and a message
        # goes out at the tick nearest to its due time: an interval equal to the loop period
        # then means every tick despite rounding. A stream that fell behind restarts from now.
        half = 0.5 * self.period
        blocked = self.param(SIM_POS_BLOCK) != 0.0
        for link, intervals, next_due in zip(
            self.links, self.intervals, self._next_due, strict=True
        ):
            for msg_id, interval in intervals.items():
                due = next_due.get(msg_id, 0.0)
                if now >= due - half:
                    if not (blocked and msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
                        self._send_message(msg_id, [link])
                    due += interval
                    next_due[msg_id] = due if due > now - half else now + interval

    def heartbeat(self, mav: Any) -> None:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        mav.heartbeat_send(
            M.MAV_TYPE_QUADROTOR, self.flavor.autopilot, base, self.custom_mode, status
        )

    def _ned_state(self) -> tuple[tuple[float, ...], ...]:
        x = self.plant.state_values()
        pos = frames.world_to_ned(x[0], x[1], x[2])
        vel = frames.world_to_ned(x[3], x[4], x[5])
        eul = frames.euler_world_to_ned(x[6], x[7], x[8])
        rates = (x[9], -x[10], -x[11])  # FLU -> FRD body rates
        return pos, vel, eul, rates

    def attitude_msg(self, mav: Any) -> None:
        _, _, (r, p, y), (wr, wp, wy) = self._ned_state()
        mav.attitude_send(self.time_boot_ms(), r, p, y, wr, wp, wy)

    def attitude_quaternion(self, mav: Any) -> None:
        _, _, eul, (wr, wp, wy) = self._ned_state()
        q = frames.quaternion_from_euler(*eul)
        mav.attitude_quaternion_send(self.time_boot_ms(), *q, wr, wp, wy, [0.0] * 4)

    def local_position(self, mav: Any) -> None:
        pos, vel, _, _ = self._ned_state()
        mav.local_position_ned_send(self.time_boot_ms(), *pos, *vel)

    def sys_status(self, mav: Any) -> None:
        sensors = 0x3F
        mav.sys_status_send(sensors, sensors, sensors, 100, 12600, 100, 90, 0, 0, 0, 0, 0, 0)

    def extended_sys_state(self, mav: Any) -> None:
        if self.plant.on_ground:
            landed = M.MAV_LANDED_STATE_ON_GROUND
        elif self.custom_mode == self.flavor.land_mode:
            landed = M.MAV_LANDED_STATE_LANDING
        else:
            landed = M.MAV_LANDED_STATE_IN_AIR
        mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, landed)

    def home_position(self, mav: Any) -> None:
        mav.home_position_send(HOME_LAT, HOME_LON, HOME_ALT, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)

    def attitude_target(self, mav: Any) -> None:
        phi, theta, psi = self._ref
        q = frames.attitude_quaternion_ned(phi, theta, psi)
        thrust = self.thrust_model.to_normalised(self._u1)
        mav.attitude_target_send(self.time_boot_ms(), frames.IGNORE_BODY_RATES, q, 0, 0, 0, thrust)

    def autopilot_version(self, mav: Any) -> None:
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        )
        mav.autopilot_version_send(caps, 0x01000000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)

    # -- the inner loop -------------------------------------------------------------------------
    def _hold_references(
        self, now: float, x: list[float]
    ) -> tuple[tuple[float, float, float], float]:
        """Attitude and thrust references of the autopilot's own modes (hold, take-off, land)."""
        f = self.flavor
        if self._hold_point is None:
            self._hold_point = (x[0], x[1], x[2])
        hx, hy, hz = self._hold_point
        vz_ref = 0.0
        if self.custom_mode == f.land_mode:
            if self._land_start is None:
                self._land_start = (now, x[2])
            t0, z0 = self._land_start
            hz = max(z0 - 0.7 * (now - t0), -0.5)  # a little below ground: firm touchdown
            vz_ref = -0.7 if hz > 0.0 else 0.0
        ref = (hx, hy, hz, 0.0, 0.0, vz_ref, 0.0, 0.0, 0.0)
        ax, ay, az = self.position.update(ref, x[0:3], x[3:6])
        # Like an autopilot's position controller: bounded horizontal demand, and never more
        # downward acceleration than a reduced thrust gives (no flipping over to push down).
        h = math.hypot(ax, ay)
        if h > _HOLD_ACCEL:
            ax, ay = ax * _HOLD_ACCEL / h, ay * _HOLD_ACCEL / h
        az = min(max(az, -0.7 * self.params.g), 2.0 * _HOLD_ACCEL)
        phi, theta, psi, u1 = self.hold_allocator.allocate((ax, ay, az)).zeta.tolist()
        lim = _HOLD_TILT
        return (min(max(phi, -lim), lim), min(max(theta, -lim), lim), psi), u1

    def _climb_rate_thrust(self, thrust: float, x: list[float], angles: tuple[float, ...]) -> float:
        """ArduPilot's default semantics: thrust 0.5 holds altitude, above climbs, below sinks."""
        up = self.param("WPNAV_SPEED_UP") / 100.0
        dn = self.param("WPNAV_SPEED_DN") / 100.0
        d = 2.0 * (thrust - 0.5)
        vz_des = d * (up if d > 0 else dn)
        m, g = self.params.mass, self.params.g
        tilt = max(math.cos(angles[0]) * math.cos(angles[1]), 0.5)
        return m * (g + 2.0 * (vz_des - x[5])) / tilt

    def control_step(self, now: float) -> None:
        """One inner-loop period: choose references, attitude PID, fly the plant."""
        x = self.plant.state_values()
        f = self.flavor
        if not self.armed:
            self._ref, self._u1 = (0.0, 0.0, x[8]), 0.0
            self.plant.set_command(0.0, 0.0, 0.0, 0.0)
            for _ in range(self._n_phys):
                self.plant.step()
            return
        fresh = now - self.target_time <= self.param_timeout()
        if self.in_offboard() and fresh:
            if self.target_rates is not None:
                limits = self.flavor.rate_limits(self.param)
                a, w = self.target, self.target_rates
                dt = self.period
                self.target = (
                    a[0] + min(max(w[0], -limits[0]), limits[0]) * dt,
                    a[1] + min(max(w[1], -limits[1]), limits[1]) * dt,
                    a[2] + min(max(w[2], -limits[2]), limits[2]) * dt,
                )
            # The autopilot's own tilt limit applies to every target (and keeps an integrated
            # rate target bounded).
            self.target = angles = _limit_tilt(self.target, self.flavor.tilt_limit(self.param))
            raw_param = f.raw_thrust_param
            if raw_param is None or int(self.param(raw_param)) & GUID_OPTIONS_RAW_THRUST:
                u1 = self.thrust_model.to_newton(self.target_thrust)
                boost = f.angle_boost_param
                if boost is not None and self.param(boost):
                    # ArduCopter boosts raw thrust by 1/cos(tilt) of the measured attitude.
                    u1 /= min(max(math.cos(x[6]) * math.cos(x[7]), 0.5), 1.0)
            else:
                u1 = self._climb_rate_thrust(self.target_thrust, x, angles)
        elif self.in_offboard() and not f.lands_on_target_loss and self.target_time > -math.inf:
            # GUID_TIMEOUT: level, keep yaw, climb rate 0, stay in the mode.
            angles = (0.0, 0.0, self.target[2])
            u1 = self._climb_rate_thrust(0.5, x, angles)
        else:
            if self.in_offboard() and f.lands_on_target_loss:
                # COM_OF_LOSS_T without setpoints: PX4's failsafe lands.
                log.warning("offboard setpoints lost; switching to %s", f.mode_name(f.land_mode))
                self.notify(
                    "failsafe: offboard lost, landing", _EVENT_FAILSAFE, M.MAV_SEVERITY_WARNING
                )
                self._enter_mode(f.land_mode)
            # Autopilot modes, and GUIDED before the first target: hold, take off or land.
            angles, u1 = self._hold_references(now, x)
        u1 = min(max(u1, 0.0), self.params.max_thrust) * self._spool(now)
        u1 *= self.param(SIM_ENGINE_MUL)
        self._ref, self._u1 = angles, u1
        u2, u3, u4 = self.attitude.update(angles, x[6:9], x[9:12], self.plant.rotors_saturated)
        self.plant.set_command(u1, u2, u3, u4)
        for _ in range(self._n_phys):
            self.plant.step()
        self._auto_disarm(now)

    def _spool(self, now: float) -> float:
        """Share of the commanded thrust the motors give since arming (0 while stopped)."""
        if not self.config.spool_up:
            return 1.0
        return self.flavor.spool_factor(now - self.armed_time, self.param)

    def param_timeout(self) -> float:
        return self.param(self.flavor.timeout_param)

    def _auto_disarm(self, now: float) -> None:
        if not self.plant.on_ground:
            self._ground_since = None
            return
        if self._ground_since is None:
            self._ground_since = now
        landed_for = now - self._ground_since
        if self.custom_mode == self.flavor.land_mode and landed_for > 1.0:
            log.info("landed: disarming")
            self._disarm("landed: disarmed")
        elif "DISARM_DELAY" in self.param_values:  # ArduPilot's auto-disarm on the ground
            delay = self.param("DISARM_DELAY")
            if delay > 0 and landed_for > delay:
                log.info("armed on the ground for %.0f s (DISARM_DELAY): disarming", delay)
                self._disarm("disarming: DISARM_DELAY")

    def tick(self, k: int, deadline: float) -> bool | None:
        """The FixedRateLoop step: receive, control, telemetry."""
        for link in self.links:
            for msg in link.poll():
                self.handle(link, msg)
        now = self.now()
        self.control_step(now)
        self._telemetry(now)
        return not self._stop

    def stop(self, *_: object) -> None:
        self._stop = True

    def run(self, duration: float | None = None) -> None:
        """Serve until SIGINT/SIGTERM (or ``duration`` seconds)."""
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            signal.signal(signal.SIGTERM, self.stop)
            signal.signal(signal.SIGINT, self.stop)
        except ValueError:  # not the main thread
            old = {}
        try:
            FixedRateLoop(self.config.rate, self.tick, spin_threshold=0.0).run(duration=duration)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            for link in self.links:
                link.close()

    def counters(self) -> dict[str, int]:
        total: dict[str, int] = {"rejected_targets": self.rejected_targets}
        for link in self.links:
            for k, v in link.counters.items():
                total[k] = total.get(k, 0) + v
        return total


def _limit_tilt(angles: tuple[float, ...], limit: float) -> tuple[float, float, float]:
    """Roll and pitch scaled down together so that the tilt ``acos(cos phi cos theta)`` stays
    within ``limit``; yaw unchanged."""
    phi, theta, psi = angles[0], angles[1], angles[2]
    tilt = math.acos(min(1.0, math.cos(phi) * math.cos(theta)))
    if tilt <= limit:
        return phi, theta, psi
    k = limit / tilt
    for _ in range(3):  # the scaled tilt is a little below k * tilt; refine
        t = math.acos(min(1.0, math.cos(k * phi) * math.cos(k * theta)))
        if t <= 0.0:
            break
        k *= limit / t
    k = min(k, 1.0)
    return k * phi, k * theta, psi


def _as_int(v: float) -> int:
    """A COMMAND_LONG parameter as an integer; NaN (MAVSDK's "unused") and inf give 0."""
    return int(v) if math.isfinite(v) else 0


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")


_BUILDERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: SitlPeer.heartbeat,
    M.MAVLINK_MSG_ID_ATTITUDE: SitlPeer.attitude_msg,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: SitlPeer.attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: SitlPeer.local_position,
    M.MAVLINK_MSG_ID_SYS_STATUS: SitlPeer.sys_status,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: SitlPeer.extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: SitlPeer.home_position,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: SitlPeer.attitude_target,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: SitlPeer.autopilot_version,
}

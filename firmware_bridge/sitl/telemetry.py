"""What the SITL peer streams: message builders and per-link interval scheduling.

Builders read the peer's state (mode, armed flag, plant state, current references) and send one
message; :class:`TelemetryScheduler` decides which are due on which link (SET_MESSAGE_INTERVAL is
per link, as on the autopilots) and REQUEST_MESSAGE sends one at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from firmware_bridge import frames
from firmware_bridge.flavors import Flavor
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.sitl.traffic import PX4_ONBOARD, filler_builder

M = mavlink2


class PlantView(Protocol):
    """What the builders read of a plant (Python's or the native one)."""

    def state_values(self) -> list[float]: ...

    @property
    def on_ground(self) -> bool: ...


class TelemetrySource(Protocol):
    """What the builders read of a vehicle (the SITL peer is one): no import of the peer, so
    the dependency points one way (peer -> telemetry)."""

    armed: bool
    custom_mode: int
    flavor: Flavor
    reference: tuple[float, float, float]
    reference_thrust: float

    @property
    def plant(self) -> PlantView: ...

    @property
    def thrust_model(self) -> frames.ThrustModel: ...

    def time_boot_ms(self) -> int: ...

    def estimate(self) -> tuple[int, list[float]]: ...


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


class TelemetryScheduler:
    """Intervals and due times per link: a ground station that slows or stops a stream on its
    link changes nothing on the companion's link."""

    def __init__(
        self, links: Sequence[MavLink], period: float, defaults: dict[int, float] | None = None
    ) -> None:
        self.links = list(links)
        self.period = period
        #: The default interval of each message streamed (a traffic mix may add others).
        self.defaults = dict(DEFAULT_INTERVALS if defaults is None else defaults)
        self.intervals: list[dict[int, float]] = [dict(self.defaults) for _ in self.links]
        self.next_due: list[dict[int, float]] = [
            dict.fromkeys(self.defaults, 0.0) for _ in self.links
        ]

    def set_interval(self, link: MavLink, msg_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 stops, 0 restores the default, > 0 sets (never
        faster than the loop); False for a message this peer does not stream."""
        if msg_id not in self.defaults or not math.isfinite(interval_us):
            return False
        i = self.links.index(link)
        intervals = self.intervals[i]
        if interval_us < 0:
            intervals.pop(msg_id, None)
        elif interval_us == 0:
            intervals[msg_id] = self.defaults[msg_id]
        else:
            intervals[msg_id] = max(interval_us * 1e-6, self.period)
        self.next_due[i][msg_id] = 0.0
        return True

    def due(self, now: float) -> list[tuple[MavLink, int]]:
        """The (link, message id) pairs due at ``now``, advancing their due times.

        Due times advance by the interval from the previous due time (no drift), and a message
        goes out at the tick nearest to its due time: an interval equal to the loop period then
        means every tick despite rounding. A stream that fell behind restarts from now."""
        half = 0.5 * self.period
        out = []
        for link, intervals, next_due in zip(
            self.links, self.intervals, self.next_due, strict=True
        ):
            for msg_id, interval in intervals.items():
                due = next_due.get(msg_id, 0.0)
                if now >= due - half:
                    out.append((link, msg_id))
                    due += interval
                    next_due[msg_id] = due if due > now - half else now + interval
        return out


def send_message(peer: TelemetrySource, msg_id: int, links: Sequence[MavLink]) -> bool:
    """Send message ``msg_id`` on ``links``; False if this peer cannot build it."""
    builder = BUILDERS.get(msg_id)
    if builder is None and msg_id in PX4_ONBOARD:
        builder = BUILDERS[msg_id] = filler_builder(msg_id)  # built once
    if builder is None:
        return False
    for link in links:
        builder(peer, link.mav)
    return True


def heartbeat(peer: TelemetrySource, mav: Any) -> None:
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if peer.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    status = M.MAV_STATE_ACTIVE if peer.armed else M.MAV_STATE_STANDBY
    mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, peer.flavor.autopilot, base, peer.custom_mode, status)


def _ned_state(x: Sequence[float]) -> tuple[tuple[float, ...], ...]:
    """Position, velocity, Euler angles (NED) and FRD body rates of plant state ``x``."""
    pos = frames.world_to_ned(x[0], x[1], x[2])
    vel = frames.world_to_ned(x[3], x[4], x[5])
    eul = frames.euler_world_to_ned(x[6], x[7], x[8])
    rates = (x[9], -x[10], -x[11])  # FLU -> FRD body rates
    return pos, vel, eul, rates


def attitude(peer: TelemetrySource, mav: Any) -> None:
    stamp, x = peer.estimate()
    _, _, (r, p, y), (wr, wp, wy) = _ned_state(x)
    mav.attitude_send(stamp, r, p, y, wr, wp, wy)


def attitude_quaternion(peer: TelemetrySource, mav: Any) -> None:
    stamp, x = peer.estimate()
    _, _, eul, (wr, wp, wy) = _ned_state(x)
    q = frames.quaternion_from_euler(*eul)
    mav.attitude_quaternion_send(stamp, *q, wr, wp, wy, [0.0] * 4)


def local_position(peer: TelemetrySource, mav: Any) -> None:
    stamp, x = peer.estimate()
    pos, vel, _, _ = _ned_state(x)
    mav.local_position_ned_send(stamp, *pos, *vel)


def sys_status(peer: TelemetrySource, mav: Any) -> None:
    sensors = 0x3F
    mav.sys_status_send(sensors, sensors, sensors, 100, 12600, 100, 90, 0, 0, 0, 0, 0, 0)


def extended_sys_state(peer: TelemetrySource, mav: Any) -> None:
    if peer.plant.on_ground:
        landed = M.MAV_LANDED_STATE_ON_GROUND
    elif peer.custom_mode == peer.flavor.land_mode:
        landed = M.MAV_LANDED_STATE_LANDING
    else:
        landed = M.MAV_LANDED_STATE_IN_AIR
    mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, landed)


def home_position(peer: TelemetrySource, mav: Any) -> None:
    mav.home_position_send(HOME_LAT, HOME_LON, HOME_ALT, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)


def attitude_target(peer: TelemetrySource, mav: Any) -> None:
    phi, theta, psi = peer.reference
    q = frames.attitude_quaternion_ned(phi, theta, psi)
    thrust = peer.thrust_model.to_normalised(peer.reference_thrust)
    mav.attitude_target_send(peer.time_boot_ms(), frames.IGNORE_BODY_RATES, q, 0, 0, 0, thrust)


def autopilot_version(peer: TelemetrySource, mav: Any) -> None:
    caps = (
        M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    )
    mav.autopilot_version_send(caps, 0x01000000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)


BUILDERS: dict[int, Callable[[TelemetrySource, Any], None]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position,
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: attitude_target,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
}

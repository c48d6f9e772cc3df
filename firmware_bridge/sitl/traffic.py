"""What a real autopilot sends on the companion's link besides what the daemon reads.

PX4 v1.15's onboard link (``mavlink start -m onboard``) sent 24.0 kB/s in 35 kinds of message in
the SITL capture ``shared/captures/px4-offboard-flight.pcap`` (82 s, vehicle to daemon), most
of which the daemon does not use. :data:`PX4_ONBOARD` is that mix, message by message: the
peer's own streams at PX4's rates and the others as filler frames of their full length (every
field non-zero, so MAVLink 2 truncates nothing). ``tests/test_sitl_traffic.py`` holds the peer's
bytes per second, per message, to the capture's.

Left out: SYSTEM_TIME, PING and the PX4 EVENT family, whose content has a meaning the filler
would get wrong (the daemon reads a few of them); TIMESYNC is sent as the requests PX4 makes
(about 10 a second, tc1 = 0), which the daemon answers.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

from firmware_bridge.link import mavlink2

M = mavlink2

#: Message id -> interval [s] of PX4's onboard link, measured in the capture.
PX4_ONBOARD: dict[int, float] = {
    # The peer's own streams, at PX4's rates.
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 1 / 92.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 1 / 46.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1 / 46.6,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1 / 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1 / 5.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 1 / 9.9,
    # Filler: what the daemon does not read.
    M.MAVLINK_MSG_ID_ODOMETRY: 1 / 29.9,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 1 / 49.8,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1 / 46.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 1 / 10.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1 / 8.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 1 / 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 1 / 10.0,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 1 / 10.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1 / 2.67,
    M.MAVLINK_MSG_ID_UTM_GLOBAL_POSITION: 1 / 0.93,
    M.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION: 1.0,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 1 / 0.82,
    M.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_VIBRATION: 2.0,
    M.MAVLINK_MSG_ID_TIMESYNC: 0.1,
}

#: The mixes ``SitlConfig.traffic`` names (None: the peer's own streams only).
MIXES: dict[str, dict[int, float] | None] = {"peer": None, "px4": PX4_ONBOARD}


def _value(kind: str, length: int) -> Any:
    if kind == "char":
        return b"x" * max(length, 1)
    one = 1.0 if kind in ("float", "double") else 1
    return [one] * length if length else one


@cache
def _filler(msg_id: int) -> Any:
    """A message of ``msg_id`` with every field non-zero (its full length on the wire)."""
    cls = M.mavlink_map[msg_id]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    kinds = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    args = [_value(kinds[name], lengths[name]) for name in cls.fieldnames]
    return cls(*args)


def filler_builder(msg_id: int) -> Callable[[Any, Any], None]:
    """A telemetry builder that sends the filler frame of ``msg_id`` (or, for TIMESYNC, a
    request stamped with the peer's boot clock)."""
    if msg_id == M.MAVLINK_MSG_ID_TIMESYNC:

        def request(peer: Any, mav: Any) -> None:
            mav.timesync_send(0, max(int(peer.vehicle_time() * 1e9), 1))

        return request

    def send(_peer: Any, mav: Any) -> None:
        mav.send(_filler(msg_id))

    return send

"""The link budget: which stream rates fit the link, or why the flight cannot.

A link of known capacity ``C`` (bytes per second each way: a serial line's baud / 10, or
``link_capacity`` for a radio whose air rate is below its UART's) may be planned up to
``margin * C`` in each direction:

* **uplink** (daemon -> vehicle): setpoints at the loop rate, the 1 Hz HEARTBEAT and TIMESYNC;
  they cannot be slowed (the loop rate is the user's), so a loop that does not fit is refused;
* **downlink** (vehicle -> daemon): what the vehicle already sends (measured during set-up, the
  streams the daemon requests excluded) plus the state streams (LOCAL_POSITION_NED and
  ATTITUDE_QUATERNION at the same rate), EXTENDED_SYS_STATE and the TIMESYNC replies. The state
  rate is the fastest of ``rate / k`` (k = 1, 2, ...) that fits and is at least
  ``min_state_rate``: the position loop then uses each sample for ``k`` ticks. None fits: refused.

Sizes are the largest MAVLink 2 frames of each message (pymavlink's payload length with its
extensions, header and CRC, and the signature when signing): MAVLink 2 drops trailing zero
bytes, so real frames are at most that.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from firmware_bridge.link import mavlink2

M = mavlink2

#: MAVLink 2 header (10) and CRC (2); the signature adds 13.
_FRAME_OVERHEAD, _SIGNATURE = 12, 13
#: The streams the daemon requests, and the interval of EXTENDED_SYS_STATE [s].
STATE_STREAMS = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
LANDED_STREAM, LANDED_INTERVAL = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 0.2
#: Messages that answer the daemon (not part of what the vehicle sends on its own).
ANSWERS = (
    M.MAVLINK_MSG_ID_PARAM_VALUE,
    M.MAVLINK_MSG_ID_COMMAND_ACK,
    M.MAVLINK_MSG_ID_TIMESYNC,
    *STATE_STREAMS,
    LANDED_STREAM,
)


def wire_size(msg_id: int, signed: bool = False) -> int:
    """Largest frame of message ``msg_id`` on the wire [bytes]."""
    return M.mavlink_map[msg_id].unpacker.size + _FRAME_OVERHEAD + (_SIGNATURE if signed else 0)


@dataclass(frozen=True)
class LinkBudget:
    """The plan (all rates in bytes per second unless named otherwise)."""

    capacity: float | None
    margin: float
    setpoint_rate_hz: float
    state_rate_hz: float
    uplink_need: float
    downlink_need: float
    vehicle_sends: float
    refusal: str | None = None

    @property
    def usable(self) -> float:
        return math.inf if self.capacity is None else self.margin * self.capacity

    @property
    def ticks_per_sample(self) -> int:
        return max(1, round(self.setpoint_rate_hz / self.state_rate_hz))

    def describe(self) -> str:
        if self.refusal is not None:
            return self.refusal
        if self.capacity is None:
            return f"no link budget (capacity unknown): state at {self.state_rate_hz:g} Hz"
        return (
            f"link budget: {_kb(self.capacity)} each way, {_kb(self.usable)} planned; "
            f"up {_kb(self.uplink_need)} ({self.setpoint_rate_hz:g} Hz setpoints), down "
            f"{_kb(self.downlink_need)} (vehicle {_kb(self.vehicle_sends)} + state at "
            f"{self.state_rate_hz:.3g} Hz: each sample used for {self.ticks_per_sample} "
            f"loop tick(s), {1e3 / self.state_rate_hz:.0f} ms apart)"
        )

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "usable": None if self.capacity is None else self.usable}


def _kb(bytes_per_s: float) -> str:
    return f"{bytes_per_s / 1e3:.2f} kB/s"


def uplink_need(rate: float, signed: bool) -> float:
    """Bytes per second the daemon sends: setpoints, HEARTBEAT and TIMESYNC at 1 Hz."""
    return rate * wire_size(M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, signed) + sum(
        wire_size(m, signed) for m in (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_TIMESYNC)
    )


def state_need(state_rate: float, signed: bool) -> float:
    """Bytes per second of the streams the daemon requests, and the TIMESYNC replies."""
    per_sample = sum(wire_size(m, signed) for m in STATE_STREAMS)
    return (
        state_rate * per_sample
        + wire_size(LANDED_STREAM, signed) / LANDED_INTERVAL
        + wire_size(M.MAVLINK_MSG_ID_TIMESYNC, signed)
    )


def plan(
    capacity: float | None,
    margin: float,
    rate: float,
    min_state_rate: float,
    vehicle_sends: float = 0.0,
    signed: bool = False,
) -> LinkBudget:
    """The stream rates for a loop at ``rate`` [Hz] on a link of ``capacity`` [B/s] (None:
    unknown, no budget: state at the loop rate), or the refusal with its numbers."""
    up = uplink_need(rate, signed)
    if capacity is None:
        return LinkBudget(None, margin, rate, rate, up, state_need(rate, signed), vehicle_sends)
    usable = margin * capacity
    if up > usable:
        refusal = (
            f"{rate:g} Hz setpoints need {_kb(up)}, the link carries {_kb(capacity)} "
            f"({_kb(usable)} usable at a {margin:.0%} margin): lower the rate or raise the baud"
        )
        return LinkBudget(capacity, margin, rate, 0.0, up, 0.0, vehicle_sends, refusal)
    k = 1
    while rate / k >= min_state_rate:
        down = vehicle_sends + state_need(rate / k, signed)
        if down <= usable:
            return LinkBudget(capacity, margin, rate, rate / k, up, down, vehicle_sends)
        k += 1
    need = state_need(min_state_rate, signed)
    refusal = (
        f"position and attitude at {min_state_rate:g} Hz (the slowest the loop flies on) need "
        f"{_kb(need)}, the link carries {_kb(capacity)} ({_kb(usable)} usable at a "
        f"{margin:.0%} margin) and the vehicle already sends {_kb(vehicle_sends)}"
    )
    return LinkBudget(capacity, margin, rate, 0.0, up, vehicle_sends + need, vehicle_sends, refusal)

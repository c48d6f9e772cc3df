"""The link budget: which stream rates fit the link, or why the flight cannot.

A link of known capacity ``C`` (bytes per second each way: a serial line's baud / 10, or
``link_capacity`` for a radio whose air rate is below its UART's) may be planned up to
``margin * C`` in each direction:

* **uplink** (daemon -> vehicle): setpoints at the loop rate, the 1 Hz HEARTBEAT, the TIMESYNC
  requests (:data:`~firmware_bridge.state_age.REQUEST_PERIOD`) and the answers to the vehicle's
  own (at most :data:`TIMESYNC_ANSWERS_BUDGETED`); they cannot be slowed (the loop rate is the
  user's), so a loop that does not fit is refused;
* **downlink** (vehicle -> daemon): what the vehicle already sends (measured during set-up, the
  streams the daemon requests excluded) plus the state streams (LOCAL_POSITION_NED and
  ATTITUDE_QUATERNION at the same rate), EXTENDED_SYS_STATE and the TIMESYNC replies. The state
  rate is the fastest of ``rate / k`` (k = 1, 2, ...) that fits and is at least
  ``min_state_rate``: the position loop then uses each sample for ``k`` ticks. None fits: refused.
* **loss**: with a share ``p`` of the vehicle's frames lost (measured from sequence numbers),
  a state sample (position *and* attitude) is missing with ``q = 1 - (1 - p)^2``; the state grows
  older than ``max_state_age`` when ``n = floor(max_state_age * r) - 1`` samples in a row are
  missing (one period is left for the link's latency). Losses come in **runs** (a radio fade, a
  burst of noise on a wire spans several frames), so one missing sample makes the next likely
  to be missing too: the frames' loss is fitted with a two-state chain (lost after lost with
  ``a = 1 - 1/L``, ``L`` the mean run of lost frames measured from the same sequence gaps;
  lost after received with ``b = p (1 - a) / (1 - p)``), whose chance that a frame ``m`` frames
  after a lost one is lost too is ``c = p + (1 - p) (a - b)^m``; ``m`` is how many of the
  vehicle's frames one state period spans. A sample after a missing one is then missing with
  ``c_s = 1 - (1 - c)^2``, and the state is older than its bound with ``q c_s^(n-1)`` per sample
  (independent loss, ``L = 1 / (1 - p)``, gives ``a = b = p``, ``c = p`` and ``q^n``). A rate
  is kept only if that is at most :data:`LOSS_RISK`; otherwise the flight would fail safe on
  old state within minutes, and is refused with that expectation.

Sizes are the largest MAVLink 2 frames of each message (pymavlink's payload length with its
extensions, header and CRC, and the signature when signing): MAVLink 2 drops trailing zero
bytes, so real frames are at most that.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from firmware_bridge.link import mavlink2
from firmware_bridge.state_age import REQUEST_PERIOD

__all__ = [
    "LinkBudget",
    "command_attempts",
    "loss_correlation",
    "old_state_risk",
    "plan",
    "state_need",
    "uplink_need",
    "wire_size",
]
M = mavlink2

#: MAVLink 2 header (10) and CRC (2); the signature adds 13.
_FRAME_OVERHEAD, _SIGNATURE = 12, 13
#: The streams the daemon requests, and the interval of EXTENDED_SYS_STATE [s].
STATE_STREAMS = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
LANDED_STREAM, LANDED_INTERVAL = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 0.2
#: Accepted chance per state sample that the state grows older than its bound through loss
#: (at 25 Hz: once in about 7 minutes).
LOSS_RISK = 1e-4
#: The vehicle's own TIMESYNC requests answered at most this many a second: on a link of
#: unknown capacity (PX4 asks ten a second until its estimate of our clock has converged), and
#: on a budgeted one (answers are a courtesy to the vehicle: the setpoints come first).
TIMESYNC_ANSWERS_PER_S, TIMESYNC_ANSWERS_BUDGETED = 12, 2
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
    frame_loss: float = 0.0
    #: Mean run of lost frames (1 / (1 - frame_loss) when losses are independent).
    loss_run: float = 1.0
    refusal: str | None = None
    #: How long the link was measured for ``vehicle_sends`` and the loss [s] (0: not measured).
    measured_for: float = 0.0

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
    """Bytes per second the daemon sends: setpoints, HEARTBEAT, TIMESYNC requests and the
    answers to the vehicle's."""
    timesync = 1.0 / REQUEST_PERIOD + TIMESYNC_ANSWERS_BUDGETED
    return (
        rate * wire_size(M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, signed)
        + wire_size(M.MAVLINK_MSG_ID_HEARTBEAT, signed)
        + timesync * wire_size(M.MAVLINK_MSG_ID_TIMESYNC, signed)
    )


def state_need(state_rate: float, signed: bool) -> float:
    """Bytes per second of the streams the daemon requests, and the TIMESYNC replies."""
    per_sample = sum(wire_size(m, signed) for m in STATE_STREAMS)
    return (
        state_rate * per_sample
        + wire_size(LANDED_STREAM, signed) / LANDED_INTERVAL
        + wire_size(M.MAVLINK_MSG_ID_TIMESYNC, signed) / REQUEST_PERIOD
    )


#: Most sends of a command on a lossy link (:func:`command_attempts`).
MAX_COMMAND_ATTEMPTS = 10
#: Accepted chance that a command and its acknowledgement never get through.
COMMAND_RISK = 1e-3


def command_attempts(frame_loss: float, configured: int) -> int:
    """Sends of a command so that all its round trips (command and ACK, each lost with
    ``frame_loss``) fail with at most :data:`COMMAND_RISK`; never fewer than configured."""
    fail = 1.0 - (1.0 - min(frame_loss, 0.99)) ** 2
    need = 1 if fail <= 0.0 else math.ceil(math.log(COMMAND_RISK) / math.log(fail))
    return max(configured, min(need, MAX_COMMAND_ATTEMPTS))


def loss_correlation(frame_loss: float, loss_run: float, frames_apart: float) -> float:
    """Chance that a frame ``frames_apart`` frames after a lost one is lost too, in the
    two-state chain fitted to the share of frames lost and their mean run (module docstring).
    A run shorter than independent loss would give is taken as independent."""
    p = min(max(frame_loss, 0.0), 0.99)
    if p == 0.0:
        return 0.0
    a = max(1.0 - 1.0 / max(loss_run, 1.0), p)
    b = p * (1.0 - a) / (1.0 - p)
    return p + (1.0 - p) * (a - b) ** max(frames_apart, 1.0)


def old_state_risk(
    state_rate: float,
    frame_loss: float,
    max_state_age: float,
    loss_run: float = 1.0,
    frame_rate: float = 0.0,
) -> float:
    """Chance per sample that loss makes the state older than ``max_state_age``: the vehicle
    loses ``frame_loss`` of its frames in runs of ``loss_run`` on average and sends
    ``frame_rate`` frames a second (0: unknown, taken as one frame per sample, the most
    correlated)."""
    if not math.isfinite(max_state_age):
        return 0.0
    q = 1.0 - (1.0 - frame_loss) ** 2
    n = math.floor(max_state_age * state_rate) - 1
    if n < 1:
        return 1.0
    c = loss_correlation(frame_loss, loss_run, frame_rate / state_rate)
    return q * (1.0 - (1.0 - c) ** 2) ** (n - 1)


def plan(
    capacity: float | None,
    margin: float,
    rate: float,
    min_state_rate: float,
    vehicle_sends: float = 0.0,
    signed: bool = False,
    frame_loss: float = 0.0,
    max_state_age: float = math.inf,
    loss_run: float = 1.0,
    frame_rate: float = 0.0,
) -> LinkBudget:
    """The stream rates for a loop at ``rate`` [Hz] on a link of ``capacity`` [B/s] (None:
    unknown: state at the loop rate), losing ``frame_loss`` of the vehicle's frames in runs of
    ``loss_run`` frames on average (of ``frame_rate`` frames a second), or the refusal with its
    numbers (see the module docstring)."""
    up = uplink_need(rate, signed)
    sends, loss = vehicle_sends, frame_loss

    def risk(r: float) -> float:
        return old_state_risk(r, loss, max_state_age, loss_run, frame_rate)

    def budget(state: float, down: float, refusal: str | None = None) -> LinkBudget:
        return LinkBudget(capacity, margin, rate, state, up, down, sends, loss, loss_run, refusal)

    if rate < min_state_rate:
        refusal = f"the loop rate {rate:g} Hz is below min_state_rate {min_state_rate:g} Hz"
        return budget(0.0, 0.0, refusal)
    usable = math.inf if capacity is None else margin * capacity
    if up > usable:
        refusal = (
            f"{rate:g} Hz setpoints need {_kb(up)}, the link carries {_kb(usable / margin)} "
            f"({_kb(usable)} usable at a {margin:.0%} margin): lower the rate or raise the baud"
        )
        return budget(0.0, 0.0, refusal)
    k = 1
    fitting = None
    while rate / k >= min_state_rate:
        r = rate / k
        down = sends + state_need(r, signed)
        if down <= usable:
            fitting = fitting or r
            if risk(r) <= LOSS_RISK:
                return budget(r, down)
        if capacity is None:
            break  # no budget: only the loop rate is asked for
        k += 1
    if fitting is not None:
        chance = risk(fitting)
        refusal = (
            f"the link loses {loss:.1%} of the vehicle's frames (in runs of {loss_run:.2g} on "
            f"average): at {fitting:.3g} Hz, the fastest state rate that fits, the state would "
            f"be older than {max_state_age:g} s about every {1.0 / (fitting * chance):.3g} s "
            f"(a {chance:.1%} chance per sample)"
        )
        return budget(0.0, 0.0, refusal)
    need = state_need(min_state_rate, signed)
    refusal = (
        f"position and attitude at {min_state_rate:g} Hz (the slowest the loop flies on) need "
        f"{_kb(need)}, the link carries {_kb(usable / margin)} ({_kb(usable)} usable at a "
        f"{margin:.0%} margin) and the vehicle already sends {_kb(vehicle_sends)}"
    )
    return budget(0.0, sends + need, refusal)

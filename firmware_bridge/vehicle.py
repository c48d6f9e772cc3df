"""What the bridge knows of the vehicle, and how it talks to it.

:class:`VehicleState` is the newest trusted state in the paper's frame. :class:`StateFilter`
turns received messages into that state and refuses what one bad frame could poison:

* samples are ordered by the message's own ``time_boot_ms`` (:class:`StampFilter`): a sample
  older than the newest is stale; one implausibly far ahead (more than the elapsed local time
  plus a tolerance, e.g. a spoofed 0xFFFFFFFF) is refused instead of becoming the new reference.
  A jump that *persists* -- three consecutive samples consistent with each other, as after an
  autopilot reboot -- re-anchors the stream (counted, and an event). The 49.7-day wrap of the
  32-bit millisecond counter is plain modular arithmetic;
* positions and velocities must be finite, within ``max_distance`` / ``max_speed``, and the
  position may not jump further than the speed limit allows since the last sample (again unless
  the jump persists, like an estimator reset: then it is accepted and reported).

:class:`Commander` sends the commands that matter (arm, disarm, mode, land, parameters) and
reports what happened: each is resent until its COMMAND_ACK arrives *and* its effect shows in the
vehicle's state (the mode or armed flag in the 1 Hz heartbeat, the parameter's PARAM_VALUE), with
a confirmation window longer than the heartbeat period.

Notifications: STATUSTEXT and PX4's EVENT are kept (:attr:`StateFilter.notifications`, bounded)
and logged.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_bridge import frames, framing
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.state_age import RateMeter, VehicleClock

log = logging.getLogger(__name__)
M = mavlink2

_WRAP = 1 << 32
#: Samples in a row that must agree before a jumped time stamp or position is believed.
CONFIRM_SAMPLES = 3
#: How far a time stamp may run ahead of the local clock since the last sample [ms].
_AHEAD_TOLERANCE_MS = 1000.0
#: Position jump allowed on top of ``max_speed * dt`` [m].
_JUMP_MARGIN = 0.5
_EVENT_LEVELS = ("emergency", "alert", "critical", "error", "warning", "notice", "info",
                 "debug", "protocol", "disabled")  # fmt: skip


class StampFilter:
    """Orders one stream's samples by ``time_boot_ms`` without trusting any single one."""

    def __init__(self) -> None:
        self.last_ms: int | None = None
        self.last_local = 0.0
        self._cand: tuple[int, float, int] | None = None  # ms, local time, count
        self.resets = 0

    @staticmethod
    def _forward(a: int, b: int, elapsed: float) -> bool:
        """True when ``b`` follows ``a`` by no more than the elapsed time allows (mod 2^32)."""
        d = (b - a) % _WRAP
        return d < _WRAP // 2 and d <= elapsed * 1000.0 + _AHEAD_TOLERANCE_MS

    def accept(self, ms: int, now: float) -> str | None:
        """None when the sample is accepted; else ``"stale"`` or ``"implausible_time"``."""
        ms = int(ms) % _WRAP
        if self.last_ms is None or self._forward(self.last_ms, ms, now - self.last_local):
            self.last_ms, self.last_local, self._cand = ms, now, None
            return None
        cand = self._cand
        if cand is not None and ms != cand[0] and self._forward(cand[0], ms, now - cand[1]):
            count = cand[2] + 1
        else:
            count = 1
        if count >= CONFIRM_SAMPLES:
            self.last_ms, self.last_local, self._cand = ms, now, None
            self.resets += 1
            return None
        self._cand = (ms, now, count)
        behind = (self.last_ms - ms) % _WRAP < _WRAP // 2
        return "stale" if behind else "implausible_time"


@dataclass
class VehicleState:
    """The newest trusted state, in the paper's frame (NWU / FLU)."""

    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: When the samples arrived (our clock) and when the vehicle measured them (its clock,
    #: :meth:`~firmware_bridge.state_age.VehicleClock.vehicle_seconds`) [s].
    position_time: float = -math.inf
    attitude_time: float = -math.inf
    position_measured: float = -math.inf
    attitude_measured: float = -math.inf
    heartbeat_time: float = -math.inf
    custom_mode: int | None = None
    armed: bool = False
    #: MAV_LANDED_STATE from EXTENDED_SYS_STATE, None until one arrives.
    landed_state: int | None = None


@dataclass(frozen=True)
class Notification:
    time: float
    source: str  # "STATUSTEXT" or "EVENT"
    severity: str
    text: str


class StateFilter:
    """Digests the vehicle's messages into a :class:`VehicleState` (see the module docstring).

    Parameters
    ----------
    now : callable
        The daemon's clock [s].
    max_distance, max_speed : float
        Plausibility limits of position [m] and velocity [m/s].
    on_event : callable
        Receives one line of text per noteworthy thing (reset, notification).
    """

    def __init__(
        self,
        now: Callable[[], float],
        max_distance: float = 1e4,
        max_speed: float = 50.0,
        on_event: Callable[[str], None] = log.info,
    ) -> None:
        self.now = now
        self.max_distance = max_distance
        self.max_speed = max_speed
        self.on_event = on_event
        self.state = VehicleState()
        self.vehicle: tuple[int, int] | None = None
        self.vehicle_address: tuple[str, int] | None = None
        self.params: dict[str, float] = {}
        #: Last COMMAND_ACK per command id: (result, time received).
        self.acks: dict[int, tuple[int, float]] = {}
        self.counts: Counter[str] = Counter()
        self.notifications: deque[Notification] = deque(maxlen=200)
        #: The vehicle's HEARTBEAT autopilot and type, its AUTOPILOT_VERSION's flight_sw_version
        #: (where answered), and the last RADIO_STATUS heard from any radio on the link.
        self.identity: tuple[int, int] | None = None
        self.firmware_version: int | None = None
        self.radio_status: Any = None
        self._position_stamps = StampFilter()
        self._attitude_stamps = StampFilter()
        self.clock = VehicleClock()
        #: The vehicle's own TIMESYNC requests (their ts1), waiting for an answer (bounded:
        #: a flood of requests costs a few answers, not memory).
        self.timesync_requests: deque[int] = deque(maxlen=4)
        self.position_rate = RateMeter()
        self.attitude_rate = RateMeter()
        self._jump: tuple[tuple[float, float, float], int] | None = None

    @classmethod
    def message_ids(cls) -> frozenset[int]:
        """Ids of the messages :meth:`digest` reads (the link need not decode others)."""
        by_name = {d.name: mid for mid, d in framing.EXTRA_MESSAGES.items()}
        by_name.update({c.msgname: mid for mid, c in M.mavlink_map.items()})
        names = {n.removeprefix("_on_").upper() for n in dir(cls) if n.startswith("_on_")}
        return frozenset(by_name[n] for n in names | {"HEARTBEAT", "RADIO_STATUS"})

    def from_vehicle(self, msg: Any) -> bool:
        return (
            self.vehicle is not None
            and (
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
            == self.vehicle
        )

    def digest(self, msg: Any, source: tuple[str, int] | None = None) -> None:
        """One received message; content errors are counted (``bad_content``), never raised."""
        try:
            self._digest(msg, source)
        except (ValueError, TypeError, OverflowError, ArithmeticError):
            self.counts["bad_content"] += 1

    def _digest(self, msg: Any, source: tuple[str, int] | None) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            self._heartbeat(msg, source)
            return
        if t == "RADIO_STATUS":  # sent by the radio itself (its own ids), not the autopilot
            self.radio_status = msg
            return
        early_notice = (
            self.vehicle is None
            and t in ("STATUSTEXT", "EVENT")
            and msg.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1
        )  # an autopilot's notification before its first heartbeat (PX4 sends one at boot)
        if not (self.from_vehicle(msg) or early_notice):
            return
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is not None:
            handler(msg)

    def _heartbeat(self, msg: Any, source: tuple[str, int] | None) -> None:
        if msg.get_srcComponent() != M.MAV_COMP_ID_AUTOPILOT1 or msg.type in (
            M.MAV_TYPE_GCS,
            M.MAV_TYPE_ONBOARD_CONTROLLER,
        ):
            return  # autopilots speak from compid 1
        if self.vehicle is None:
            self.vehicle = (msg.get_srcSystem(), msg.get_srcComponent())
            self.vehicle_address = source
            self.on_event(f"vehicle heartbeat from system {self.vehicle[0]}")
        if not self.from_vehicle(msg):
            return
        self.identity = (int(getattr(msg, "autopilot", 0)), int(msg.type))
        st = self.state
        st.heartbeat_time = self.now()
        st.custom_mode = int(msg.custom_mode)
        st.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_local_position_ned(self, msg: Any) -> None:
        now = self.now()
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(v) for v in vals):
            self.counts["bad_state"] += 1
            return
        p = frames.ned_to_world(msg.x, msg.y, msg.z)
        v = frames.ned_to_world(msg.vx, msg.vy, msg.vz)
        if math.hypot(*p) > self.max_distance or math.hypot(*v) > self.max_speed:
            self.counts["implausible_state"] += 1
            return
        if not self._accept_stamp(self._position_stamps, msg.time_boot_ms, now):
            return
        if not self._plausible_step(p, now):
            return
        st = self.state
        st.position, st.velocity, st.position_time = p, v, now
        st.position_measured = self._measured(msg.time_boot_ms, now)
        self.position_rate.arrived(now)

    def _accept_stamp(self, stamps: StampFilter, ms: int, now: float) -> bool:
        resets = stamps.resets
        why = stamps.accept(ms, now)
        if why is not None:
            self.counts["stale_state" if why == "stale" else why] += 1
            return False
        if stamps.resets != resets:  # the vehicle's clock restarted (a reboot): new offset
            self.clock.restart(now)
        return True

    def _measured(self, ms: int, now: float) -> float:
        vehicle_s = self.clock.vehicle_seconds(ms)
        self.clock.arrival(vehicle_s, now)
        return vehicle_s

    def _plausible_step(self, p: tuple[float, float, float], now: float) -> bool:
        """A position may not jump further than ``max_speed`` allows, unless the jump persists
        for :data:`CONFIRM_SAMPLES` samples that agree with each other (an estimator reset)."""
        st = self.state
        if st.position is None:
            return True
        dt = max(now - st.position_time, 0.0)
        allowed = _JUMP_MARGIN + self.max_speed * dt
        if math.dist(p, st.position) <= allowed:
            self._jump = None
            return True
        prev = self._jump
        count = prev[1] + 1 if prev is not None and math.dist(p, prev[0]) <= allowed else 1
        if count >= CONFIRM_SAMPLES:
            self._jump = None
            self.counts["position_reset"] += 1
            self.on_event(f"position jumped {math.dist(p, st.position):.2f} m and stayed: accepted")
            return True
        self._jump = (p, count)
        self.counts["implausible_state"] += 1
        return False

    def _on_attitude_quaternion(self, msg: Any) -> None:
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        rates = (msg.rollspeed, -msg.pitchspeed, -msg.yawspeed)
        try:
            attitude = frames.world_euler_from_ned_quaternion(q)
        except ValueError:
            self.counts["bad_state"] += 1
            return
        if not all(math.isfinite(w) and abs(w) < 100.0 for w in rates):
            self.counts["implausible_state"] += 1
            return
        now = self.now()
        if not self._accept_stamp(self._attitude_stamps, msg.time_boot_ms, now):
            return
        st = self.state
        st.attitude, st.body_rates, st.attitude_time = attitude, rates, now
        st.attitude_measured = self._measured(msg.time_boot_ms, now)
        self.attitude_rate.arrived(now)

    def _on_timesync(self, msg: Any) -> None:
        if int(msg.tc1) != 0:  # an answer to one of ours
            self.clock.reply(int(msg.ts1), int(msg.tc1), self.now())
        else:  # the vehicle's own request (tc1 = 0): the daemon answers it
            self.timesync_requests.append(int(msg.ts1))

    def _on_autopilot_version(self, msg: Any) -> None:
        self.firmware_version = int(msg.flight_sw_version)

    def _on_extended_sys_state(self, msg: Any) -> None:
        self.state.landed_state = int(msg.landed_state)

    def _on_param_value(self, msg: Any) -> None:
        name = param_name(msg.param_id)
        value = float(msg.param_value)
        if math.isfinite(value):
            self.params[name] = value

    def _on_command_ack(self, msg: Any) -> None:
        self.acks[int(msg.command)] = (int(msg.result), self.now())

    def _on_statustext(self, msg: Any) -> None:
        sev = int(msg.severity)
        name = _EVENT_LEVELS[sev] if 0 <= sev < len(_EVENT_LEVELS) else str(sev)
        self._notify("STATUSTEXT", name, param_name(msg.text))

    def _on_event(self, msg: Any) -> None:
        level = int(msg.log_levels) & 0x0F
        name = _EVENT_LEVELS[level] if level < len(_EVENT_LEVELS) else str(level)
        args = bytes(msg.arguments).rstrip(b"\x00").hex()
        self._notify("EVENT", name, f"event id {int(msg.id):#010x} seq {msg.sequence} {args}")

    def _notify(self, source: str, severity: str, text: str) -> None:
        n = Notification(round(self.now(), 3), source, severity, text)
        self.notifications.append(n)
        self.counts["notifications"] += 1
        log.log(
            logging.WARNING if severity in _EVENT_LEVELS[:5] else logging.INFO,
            "vehicle %s (%s): %s",
            source,
            severity,
            text,
        )

    def fresh(self, timeout: float) -> bool:
        now, st = self.now(), self.state
        return (
            st.position is not None
            and now - st.position_time <= timeout
            and now - st.attitude_time <= timeout
        )

    def state_age(self) -> float:
        """Age of the older of position and attitude, since the vehicle measured it [s]
        (an upper bound once TIMESYNC is answered, see :mod:`firmware_bridge.state_age`)."""
        st, now = self.state, self.now()
        return max(
            self.clock.age(st.position_measured, now), self.clock.age(st.attitude_measured, now)
        )

    def state_rate(self) -> float:
        """Samples per second over the last second of the rarer of position and attitude."""
        now = self.now()
        return min(self.position_rate.rate(now), self.attitude_rate.rate(now))

    def heard_within(self, seconds: float) -> bool:
        return self.now() - self.state.heartbeat_time <= seconds


def param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


@dataclass(frozen=True)
class CommandOutcome:
    """What became of a command: the last ACK result (None: never acknowledged), whether its
    effect was seen, and how many times it was sent."""

    name: str
    result: int | None
    confirmed: bool
    attempts: int

    @property
    def ok(self) -> bool:
        return self.confirmed

    def describe(self) -> str:
        if self.confirmed:
            return f"{self.name}: done"
        if self.result is None:
            return f"{self.name}: no COMMAND_ACK after {self.attempts} tries"
        res = M.enums["MAV_RESULT"].get(self.result)
        rname = res.name if res is not None else str(self.result)
        return f"{self.name}: {rname}, effect not seen after {self.attempts} tries"


_FINAL_REFUSALS = (M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_FAILED)
#: Time an autopilot may take to act on a command that was not acknowledged [s].
_PROCESSING_TIME = 0.5


class Commander:
    """Commands with acknowledgement, confirmation and retries.

    Parameters
    ----------
    link : MavLink
    vehicle : StateFilter
    wait : callable
        ``wait(predicate, timeout) -> bool``: polls the links (and keeps the daemon's heartbeat
        and setpoint stream alive) until the predicate holds or the time is up.
    ack_timeout, confirm_timeout : float
        Wait for the ACK, then for the effect [s].
    attempts : int
        Sends before giving up.
    """

    def __init__(
        self,
        link: MavLink,
        vehicle: StateFilter,
        wait: Callable[[Callable[[], bool], float], bool],
        ack_timeout: float = 1.0,
        confirm_timeout: float = 2.5,
        attempts: int = 3,
    ) -> None:
        self.link = link
        self.vehicle = vehicle
        self.wait = wait
        self.ack_timeout = ack_timeout
        self.confirm_timeout = confirm_timeout
        self.attempts = attempts
        self.history: list[CommandOutcome] = []
        #: Per command id: when the vehicle had processed its last send (ACK time, or send time
        #: plus ``_PROCESSING_TIME``); state heard after that shows its effect.
        self.last_processed: dict[int, float] = {}

    def target(self) -> tuple[int, int]:
        return self.vehicle.vehicle or (1, 1)

    def send_command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        ts, tc = self.target()
        self.link.mav.command_long_send(ts, tc, cmd, 0, *p)

    def command(
        self,
        name: str,
        cmd: int,
        params: tuple[float, ...],
        effect: Callable[[], bool] | None,
        attempts: int | None = None,
    ) -> CommandOutcome:
        """Send ``cmd`` until it is acknowledged and ``effect()`` holds; a final refusal (DENIED,
        UNSUPPORTED, FAILED) stops the retries.

        The effect is judged only on a heartbeat received after the command was processed
        (after its ACK, or ``_PROCESSING_TIME`` after sending when no ACK came): a
        heartbeat already on its way would show the state from before. ``effect=None`` is for
        commands whose effect no heartbeat shows (SET_MESSAGE_INTERVAL): an ACCEPTED ACK is
        the confirmation, without waiting up to a heartbeat period for nothing."""
        n = attempts or self.attempts
        result: int | None = None
        tries = 0
        since = math.inf
        for tries in range(1, n + 1):
            sent_at = self.vehicle.now()
            self.send_command(cmd, *params)

            def acknowledged(t: float = sent_at) -> bool:
                return self._ack_since(cmd, t) is not None

            acked = self.wait(acknowledged, self.ack_timeout)
            ack = self._ack_since(cmd, sent_at)
            since = self.vehicle.acks[cmd][1] if ack is not None else sent_at + _PROCESSING_TIME
            self.last_processed[cmd] = since
            if acked and ack is not None:
                result = ack
                if ack in _FINAL_REFUSALS:
                    break
                if ack == M.MAV_RESULT_TEMPORARILY_REJECTED:
                    continue
                if effect is None and ack == M.MAV_RESULT_ACCEPTED:
                    return self._done(CommandOutcome(name, result, True, tries))
            if effect is None:
                continue

            def seen(after: float = since) -> bool:
                return self.vehicle.state.heartbeat_time > after and effect()

            if self.wait(seen, self.confirm_timeout if acked else 0.0):
                return self._done(CommandOutcome(name, result, True, tries))
        confirmed = effect is not None and self.vehicle.state.heartbeat_time > since and effect()
        return self._done(CommandOutcome(name, result, confirmed, tries))

    def _ack_since(self, cmd: int, t: float) -> int | None:
        ack = self.vehicle.acks.get(cmd)
        return ack[0] if ack is not None and ack[1] >= t else None

    def _done(self, outcome: CommandOutcome) -> CommandOutcome:
        self.history.append(outcome)
        log.info("%s", outcome.describe())
        return outcome

    def read_param(self, name: str, attempts: int) -> float | None:
        """The parameter's value, requested up to ``attempts`` times (PX4 SITL left one request
        in five unanswered), or None."""
        ts, tc = self.target()
        for _ in range(attempts):
            self.vehicle.params.pop(name, None)
            self.link.mav.param_request_read_send(ts, tc, name.encode(), -1)
            if self.wait(lambda: name in self.vehicle.params, self.ack_timeout):
                return self.vehicle.params[name]
        return None

    def set_param(self, name: str, value: float, ptype: int, attempts: int) -> bool:
        """Set and confirm (the echoed PARAM_VALUE carries the new value)."""
        ts, tc = self.target()
        for _ in range(attempts):
            self.vehicle.params.pop(name, None)
            self.link.mav.param_set_send(ts, tc, name.encode(), value, ptype)
            if self.wait(
                lambda: math.isclose(self.vehicle.params.get(name, math.nan), value, abs_tol=1e-6),
                self.ack_timeout,
            ):
                return True
        return False

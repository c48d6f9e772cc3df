"""The bridge daemon (``firmware-bridge run``): fly a MAVLink vehicle with SET_ATTITUDE_TARGET.

Sequence (each step's effect is confirmed on the vehicle, see
:class:`~firmware_bridge.vehicle.Commander`):

1. **connect**: send HEARTBEAT (onboard computer, compid 191) at 1 Hz and TIMESYNC requests
   (:mod:`firmware_bridge.state_age`), answer the vehicle's own, wait for its heartbeat;
   on ``udpin`` lock the link onto the vehicle's address;
2. **setup**: request LOCAL_POSITION_NED, ATTITUDE_QUATERNION and EXTENDED_SYS_STATE at the loop
   rate; read the hover throttle (PX4 ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``), retried;
   without it, refuse to fly unless ``hover_fraction`` is configured (then say loudly that it is
   assumed); on ArduPilot read ``ATC_ANG_BOOST`` and set GUID_OPTIONS bit 3 (raw thrust), restored
   at the end; wait for a valid position;
3. **arm**: pre-stream setpoints (PX4 needs them before OFFBOARD), ARM, then the offboard mode
   (ArduPilot: the offboard mode first, since a vehicle left in LAND by an earlier flight
   refuses to arm), each until acknowledged and shown in the heartbeat;
4. **spool-up**: the trajectory clock and the integrators start only after the flavor's spool-up
   time (ArduCopter keeps the motors stopped for 2 s after arming);
5. **fly** the trajectory relative to the start position and heading in a
   :class:`~rtalloc.rt.realtime.FixedRateLoop`: position PID (eq 21), SQP allocation,
   SET_ATTITUDE_TARGET (type_mask 7). Yaw is held at the start heading (``yaw_mode = "hold"``)
   or allocated within Table II's +-7 deg around it (``"free"``); U1 is bounded relative to the
   hover thrust;
6. **secure** the vehicle, whatever ended the flight: armed in the air -> LAND until confirmed,
   then wait for the disarm; armed on the ground -> DISARM until confirmed; the outcome says what
   the vehicle did (``vehicle_state``).

Failsafes (level hover for ``failsafe_level_time``, then step 6): state stale, vehicle heartbeat
lost, tracking error beyond ``max_position_error`` for ``tracking_error_time``. No lift-off by
``liftoff_timeout`` aborts (disarm). A vehicle that leaves the offboard mode or disarms (pilot
takes over) is not commanded any further. A setpoint that is not finite or out of range is never
sent: level hover is sent instead (``unsafe_setpoints``).

Signals: SIGINT/SIGTERM at any stage stop the sequence; the handlers stay installed until the
logs are written and the links closed, so a burst of signals cannot cut step 6 or the logs short
(two more signals while step 6 waits for the disarm skip only that wait).

Exit codes: 0 flown (or stopped by a signal) and the vehicle secured; 1 setup failed, vehicle
secured; 3 flight aborted (failsafe, no lift-off, pilot took over), vehicle secured or in the
pilot's hands; 4 the vehicle could not be confirmed secured (see ``vehicle_state``).

Logs (:mod:`firmware_bridge.flightlog`): ``bridge.tlog``, ``bridge.npz`` (with chunks readable
after a kill), ``bridge.json`` (rewritten at every stage).

Service mode: with ``setpoints_url``, SET_POSITION_TARGET_LOCAL_NED messages with only the
acceleration fields enabled (type_mask 0xC3F, or 0x3F with yaw fields set) replace the
built-in position loop; their NED accelerations are allocated directly.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge import budget, frames
from firmware_bridge.config import BridgeConfig, validate
from firmware_bridge.flavors import GUID_OPTIONS_RAW_THRUST, Flavor
from firmware_bridge.flightlog import FlightLog
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.securing import SECURED, Securer
from firmware_bridge.state_age import Histogram
from firmware_bridge.vehicle import Commander, StateFilter
from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.analytic import SaturatedClosedFormAllocator
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.native import NativeUnavailableError
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp import SQPAllocator, SQPSettings
from rtalloc.core.tilt_limited import TiltLimitedAllocator
from rtalloc.rt.realtime import FixedRateLoop, LoopStats, lock_memory
from rtalloc.sim.control import (
    AntiWindup,
    ControllerConfig,
    PositionController,
    unmet_acceleration,
)
from rtalloc.sim.methods import engine_of
from rtalloc.sim.metrics import compute_metrics
from rtalloc.sim.outputs import metrics_document, write_json
from rtalloc.sim.simulation import SimulationLog
from rtalloc.sim.trajectory import Trajectory

log = logging.getLogger(__name__)
M = mavlink2

__all__ = ["BridgeConfig", "BridgeDaemon"]

#: Accelerations only: position (1|2|4) and velocity (8|16|32) ignored, acceleration used.
ACCEL_ONLY_MASK = 0x3F
#: Everything but the acceleration bits (64|128|256) and FORCE (512) may be set (yaw fields).
_ACCEL_FIELDS = 0x1C0 | 0x200
#: Height above the start that counts as airborne, and the reference climb that asks for it [m].
_LIFTOFF_HEIGHT, _LIFTOFF_REF = 0.05, 0.10
_SETUP_FAILURES_CODE, _ABORT_CODE, _UNSECURED_CODE = 1, 3, 4
#: Time, bytes received and sent, bad frames, and bytes per message id each way.
_LinkSnapshot = tuple[float, int, int, int, dict[int, int], dict[int, int]]
#: Service mode: a planner's setpoint is used for this long [s].
SETPOINT_FRESH = 0.5
#: How long the vehicle's own traffic is measured for the link budget [s].
VEHICLE_SENDS_WINDOW = 2.0
#: Streams below this share of the planned rate are requested again, at most this often [s].
RE_REQUEST_SHARE, RE_REQUEST_PERIOD = 0.7, 2.0
#: A stream counts as slower than ``min_state_rate`` below this share of it (a 10 Hz stream
#: counted over one second gives 9 to 11 samples).
RATE_TOLERANCE = 0.8
#: Before arming, the state must have been young and frequent this long without a break: an
#: instant's check passes between two samples of a stream someone else keeps slowing down [s].
STATE_STEADY_TIME = 2.0


class BridgeDaemon:
    """The bridge (see the module docstring).

    Parameters
    ----------
    url : str
        Connection string of the vehicle link.
    flavor : Flavor
        PX4 or ArduPilot conventions.
    trajectory : Trajectory, optional
        The path, relative to the start position (world frame, z up). Required unless
        ``setpoints_url`` is given.
    config : BridgeConfig, optional
    setpoints_url : str, optional
        Service mode: acceleration setpoints from an upstream planner.
    signing_key : bytes, optional
        MAVLink 2 signing on both links.
    log_dir : path, optional
        Where ``bridge.tlog``, ``bridge.npz`` and ``bridge.json`` go. A folder that cannot be
        created or written at start is a ValueError (nothing is sent to the vehicle); a write
        that fails in flight degrades logging (warned, counted) and never stops the flight.
    """

    def __init__(
        self,
        url: str,
        flavor: Flavor,
        trajectory: Trajectory | None = None,
        config: BridgeConfig | None = None,
        setpoints_url: str | None = None,
        signing_key: bytes | None = None,
        log_dir: str | Path | None = None,
    ) -> None:
        if trajectory is None and setpoints_url is None:
            raise ValueError("give a trajectory or a setpoints URL (service mode)")
        self.config = cfg = config or BridgeConfig()
        validate(cfg)  # also after changes made to the object since it was built
        self.flavor = flavor
        self.trajectory = trajectory
        self.t0 = time.monotonic()
        self.events: list[tuple[float, str]] = []
        self.counts: dict[str, int] = {"setpoints_sent": 0, "unsafe_setpoints": 0}
        self.log_dir = Path(log_dir) if log_dir is not None else None
        tlog = self._prepare_log_dir()
        self.link = MavLink(
            url,
            cfg.system_id,
            cfg.component_id,
            cfg.baud,
            signing_key=signing_key,
            tlog=tlog,
            capacity=cfg.link_capacity,
            kernel_filter=cfg.udp_kernel_filter,
        )
        self.link.decode_ids = StateFilter.message_ids()  # the rest is counted and logged only
        self.setpoint_link = (
            MavLink(setpoints_url, cfg.system_id, cfg.component_id, signing_key=signing_key)
            if setpoints_url
            else None
        )
        self.params = QuadParams(mass=cfg.mass)
        self.period = 1.0 / cfg.rate
        self.vehicle = StateFilter(self.now, cfg.max_distance, cfg.max_speed, self.event)
        self.commander = Commander(
            self.link,
            self.vehicle,
            self._wait,
            cfg.ack_timeout,
            cfg.confirm_timeout,
            cfg.command_attempts,
        )
        self.securer = Securer(
            self.vehicle,
            self.commander,
            flavor,
            cfg,
            self._wait,
            self.event,
            lambda: self._signals,
        )
        # The position loop of rtalloc's simulations (ControllerConfig's anti-windup), whichever
        # allocator flies.
        self.position_controller = PositionController.from_config(ControllerConfig(), self.period)
        self.hover_fraction: float | None = None
        self._thrust_model: frames.ThrustModel | None = None
        self.angle_boost = False
        self.setpoint_accel: tuple[float, float, float] | None = None
        self.setpoint_time = -math.inf
        self.stage = "created"
        self.outcome = "not started"
        self.vehicle_state = "never armed"
        self.failsafe_reason: str | None = None
        self.loop_stats: LoopStats | None = None
        self.flightlog = FlightLog(self.log_dir, cfg.log_chunk_period)
        if self.flightlog.set_aside is not None:
            self.event(f"an unfinished earlier flight's log moved to {self.flightlog.set_aside}")
        self.allocator: AllocatorBase | None = None
        self._allocator_heading = math.nan
        self.bounds: AllocationBounds | None = None
        self._stop_reason: str | None = None
        self._signals = 0
        self._securing = False
        self._arm_sent = False
        self._stream: str | None = None  # "idle" or "level" while waiting, else None
        self._restore: dict[str, tuple[float, int]] = {}
        self._last_hb_sent = -math.inf
        self._start_height = 0.0
        # The longest the armed vehicle went without a setpoint (monotonic clock; from the ARM
        # command until the hand-over to LAND), and the stage it happened in. PX4 leaves
        # offboard after 1 s without one.
        self.max_setpoint_gap: tuple[float, str] = (0.0, "")
        self._last_setpoint_at: float | None = None
        self._signed = signing_key is not None
        self.budget: budget.LinkBudget | None = None
        #: In flight: the setpoint gaps, and the age of the state each tick flew on.
        self.setpoint_gaps = Histogram()
        self.state_ages = Histogram()
        self.link_in_flight: dict[str, Any] | None = None
        self._timesync_answered: deque[float] = deque()
        self._streams_requested_at: float | None = None
        self._last_rerequest = -math.inf
        #: Since when the state has been usable without a break (None: it is not), and the last
        #: reason it was not.
        self._state_ok_since: float | None = None
        self._state_trouble = "no state yet"
        self.memory_locked = False

    # -- plumbing -------------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, text: str) -> None:
        log.info(text)
        self.events.append((round(self.now(), 3), text))

    def _prepare_log_dir(self) -> Path | None:
        if self.log_dir is None:
            return None
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            tlog = self.log_dir / "bridge.tlog"
            tlog.touch()
            return tlog
        except OSError as exc:  # a wrong setting at start: refuse before touching the vehicle
            raise ValueError(f"log folder {self.log_dir} is unusable: {exc}") from exc

    def set_stage(self, stage: str) -> None:
        self.stage = stage
        self.event(f"stage: {stage}")
        self.flightlog.write_summary(self.summary())

    def heartbeat(self) -> None:
        now = self.now()
        if now - self._last_hb_sent >= 1.0:
            self.link.mav.heartbeat_send(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
            self._last_hb_sent = now
        if self.vehicle.clock.due(now):
            self.link.mav.timesync_send(0, self.vehicle.clock.request(now))
        self._maintain_streams(now)

    def _maintain_streams(self, now: float) -> None:
        """Request the state streams again when they come slower than planned (another client
        on the vehicle's port, a router, lowered them): at most every RE_REQUEST_PERIOD,
        fire-and-forget (the rate measured afterwards is the confirmation)."""
        b, since = self.budget, self._streams_requested_at
        if b is None or since is None or now - since < RE_REQUEST_PERIOD:
            return
        if now - self._last_rerequest < RE_REQUEST_PERIOD:
            return
        if self.vehicle.state_rate() >= RE_REQUEST_SHARE * b.state_rate_hz:
            return
        self._last_rerequest = now
        n = self.counts["stream_rerequests"] = self.counts.get("stream_rerequests", 0) + 1
        if n <= 3 or n % 100 == 0:
            self.event(
                f"state at {self.vehicle.state_rate():.1f} Hz, {b.state_rate_hz:.3g} Hz "
                f"planned: requesting the streams again ({n} times so far)"
            )
        for msg_id, interval in self._stream_intervals():
            self.commander.send_command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)

    def poll(self) -> None:
        """Receive and digest everything waiting on the links."""
        v = self.vehicle
        for msg in self.link.poll():
            known = v.vehicle is not None
            v.digest(msg, self.link.last_source)
            if not known and v.vehicle is not None and v.vehicle_address is not None:
                self.link.lock_peer(v.vehicle_address)
        if v.timesync_requests:
            self._answer_timesync()
        if self.setpoint_link is not None:
            for msg in self.setpoint_link.poll():
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self._digest_setpoint(msg)

    def _answer_timesync(self) -> None:
        """Answer the vehicle's TIMESYNC requests at once, as MAVLink specifies (``tc1`` = our
        time [ns], ``ts1`` = the request's): PX4 takes an answer only within 10 ms of its
        request. At most :data:`~firmware_bridge.budget.TIMESYNC_ANSWERS_PER_S` a second
        (PX4 asks ten a second until it has converged; fewer on a budgeted link), so a forged
        flood of requests cannot fill the uplink."""
        requests, now = self.vehicle.timesync_requests, self.now()
        answered = self._timesync_answered
        most = budget.TIMESYNC_ANSWERS_PER_S
        if self.link.capacity is not None:
            most = budget.TIMESYNC_ANSWERS_BUDGETED
        while answered and answered[0] < now - 1.0:
            answered.popleft()
        while requests and len(answered) < most:
            self.link.mav.timesync_send(max(int(now * 1e9), 1), requests.popleft())
            answered.append(now)
            self._count("timesync_answers")
        requests.clear()  # beyond the rate: dropped (a late answer would mislead the vehicle)

    def _digest_setpoint(self, msg: Any) -> None:
        mask = int(msg.type_mask)
        vals = (msg.afx, msg.afy, msg.afz)
        if (mask & ACCEL_ONLY_MASK) != ACCEL_ONLY_MASK or mask & _ACCEL_FIELDS:
            self._count("rejected_setpoints")
            return
        if not all(math.isfinite(v) and abs(v) < 50.0 for v in vals):
            self._count("rejected_setpoints")
            return
        self.setpoint_accel = frames.ned_to_world(*vals)
        self.setpoint_time = self.now()

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def _aborting(self) -> bool:
        return self._stop_reason is not None and not self._securing

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Poll (heartbeat; a level setpoint stream while ``_stream`` is set) until
        ``predicate()`` or ``timeout``; returns early when a stop is requested."""
        end = self.now() + timeout
        while True:
            self.poll()
            self.heartbeat()
            if predicate():
                return True
            if self.now() >= end or self._aborting():
                return predicate()
            if self._stream is not None:
                self.send_level(idle=self._stream == "idle")
                time.sleep(self.period)
            else:
                time.sleep(0.01)

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> bool:
        self.event(f"waiting for {what}")
        return self._wait(predicate, timeout)

    # -- setpoints ------------------------------------------------------------------------------
    def thrust_of(self, u1: float) -> float:
        """Normalised thrust for U1 [N] (the hover throttle maps to m g), with the autopilot's
        own angle boost undone where it applies one."""
        assert self._thrust_model is not None
        t = self._thrust_model.to_normalised(u1)
        if self.angle_boost:
            # ArduCopter multiplies raw thrust by 1/cos(tilt) (measured, clamped to 0.5..1);
            # U1 is already the thrust along the tilted body axis.
            phi, theta, _ = self.vehicle.state.attitude
            t *= min(max(math.cos(phi) * math.cos(theta), 0.5), 1.0)
        return t

    def send_attitude(self, phi: float, theta: float, psi: float, u1: float) -> bool:
        """SET_ATTITUDE_TARGET for paper-frame references; refuses (and sends level hover
        instead) anything not finite, beyond 90 deg of tilt or outside the flight's bounds
        (roll, pitch and U1 of :attr:`bounds`). Returns True if sent as asked."""
        lim = math.pi / 2
        ok = all(map(math.isfinite, (phi, theta, psi, u1))) and abs(phi) < lim and abs(theta) < lim
        b = self.bounds
        if ok and b is not None:  # the flight's own bounds (Table II, U1 below full thrust)
            lo, hi = b.lower, b.upper
            ok = all(lo[i] - 1e-9 <= v <= hi[i] + 1e-9 for i, v in ((0, phi), (1, theta), (3, u1)))
        q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
        thrust = 0.0
        if ok:  # checked first: math.cos(inf) raises, and so would the flight
            try:
                q = frames.attitude_quaternion_ned(phi, theta, psi)
                thrust = self.thrust_of(u1)
            except (ValueError, ArithmeticError):
                ok = False
            else:
                n = math.sqrt(sum(v * v for v in q))
                ok = math.isfinite(thrust) and abs(n - 1.0) < 1e-6 and 0.0 <= thrust <= 1.0
        if not ok:
            self.counts["unsafe_setpoints"] += 1
            q = frames.attitude_quaternion_ned(0.0, 0.0, self.vehicle.state.attitude[2])
            assert self.hover_fraction is not None
            thrust = self.hover_fraction
        ts, tc = self.commander.target()
        self.link.mav.set_attitude_target_send(
            int(self.now() * 1000) & 0xFFFFFFFF, ts, tc, frames.IGNORE_BODY_RATES, list(q),
            0.0, 0.0, 0.0, thrust,
        )  # fmt: skip
        self.counts["setpoints_sent"] += 1
        self._note_setpoint_gap()
        return ok

    def _note_setpoint_gap(self) -> None:
        """Gaps count from the last setpoint before the ARM command; while securing the stream
        ends on purpose (LAND takes over), so none count."""
        now, last = self.now(), self._last_setpoint_at
        if self._arm_sent and last is not None:
            if now - last > self.max_setpoint_gap[0]:
                self.max_setpoint_gap = (now - last, self.stage)
            if self.stage == "flying":
                self.setpoint_gaps.add(now - last)
        self._last_setpoint_at = None if self._securing else now

    def send_level(self, idle: bool = False) -> None:
        """Level attitude at the current yaw: hover thrust, or zero thrust when ``idle``."""
        if self.hover_fraction is None:
            return
        u1 = 0.0 if idle else self.params.hover_thrust
        self.send_attitude(0.0, 0.0, self.vehicle.state.attitude[2], u1)

    # -- the sequence ---------------------------------------------------------------------------
    def connect(self) -> bool:
        self.set_stage("connecting")
        if not self.wait_for(
            lambda: self.vehicle.vehicle is not None, self.config.connect_timeout, "vehicle"
        ):
            self.outcome = "no vehicle heartbeat"
            return False
        return True

    def setup(self) -> bool:
        cfg, f, cmd = self.config, self.flavor, self.commander
        self.set_stage("setup")
        if not self.plan_link():
            return False
        self.request_streams()
        if not self._read_hover():
            return False
        if f.angle_boost_param is not None:
            boost = cmd.read_param(f.angle_boost_param, cfg.param_attempts)
            self.angle_boost = boost is None or boost != 0.0
            self.event(
                f"{f.angle_boost_param} = {boost}: "
                + ("undoing the autopilot's angle boost" if self.angle_boost else "no boost")
            )
        if f.raw_thrust_param is not None and not self._set_raw_thrust(f.raw_thrust_param):
            return False
        if not self.wait_for(
            lambda: self.vehicle.fresh(cfg.state_timeout), cfg.connect_timeout, "a valid position"
        ):
            self.outcome = "no position"
            return False
        if not self.wait_state_steady():
            return False
        # Ready before armed: whatever loading the allocator takes happens now, never between
        # the arming command and the first setpoint (PX4 leaves offboard after 1 s without one).
        try:
            self._prepare_allocator(self.vehicle.state.attitude[2])
        except (NativeUnavailableError, ValueError) as exc:
            self.outcome = f"allocator unavailable: {exc}"
            return False
        # The flight loop freezes the garbage collector after a full collection; collected and
        # frozen now, that collection costs microseconds at take-off instead of tens of ms.
        gc.collect()
        gc.freeze()
        if cfg.lock_memory:
            # Locking faults in every page of the process: 0.1-0.2 s measured, so before
            # arming, never between two setpoints (it was a 200 ms gap at take-off).
            self.memory_locked = lock_memory()
            self.event("memory locked" if self.memory_locked else "memory locking refused")
        return not self._aborting()

    def request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for the state streams at the budget's rate (acknowledged; a
        refusal is an event: the streams' default rates may do, the state checks decide)."""
        for msg_id, interval in self._stream_intervals():
            out = self.commander.command(
                f"interval of message {msg_id}",
                M.MAV_CMD_SET_MESSAGE_INTERVAL,
                (msg_id, interval),
                effect=None,
                attempts=2,
            )
            if not out.ok:
                self.event(f"SET_MESSAGE_INTERVAL {msg_id}: {out.describe()}; continuing")
        self._streams_requested_at = self.now()

    def wait_state_steady(self) -> bool:
        """Wait (up to ``state_wait``) for state young and frequent enough for
        :data:`STATE_STEADY_TIME` without a break; False: refused (the outcome says why)."""
        self._state_ok_since = None
        if not self.wait_for(
            lambda: self._state_steady(STATE_STEADY_TIME),
            self.config.state_wait + STATE_STEADY_TIME,
            f"state young and frequent for {STATE_STEADY_TIME:g} s",
        ):
            self.outcome = f"refusing to arm: {self._state_trouble}"
            return False
        return True

    def plan_link(self, measure: bool = False) -> bool:
        """The link budget (:mod:`firmware_bridge.budget`). Where the capacity is known (or
        ``measure``), what the vehicle sends on its own and the share of its frames lost are
        measured for :data:`VEHICLE_SENDS_WINDOW` (elsewhere the loss since connecting is
        used); commands are then retried enough for the loss. False: refused (the outcome says
        why)."""
        cfg, link = self.config, self.link
        key = self.vehicle.vehicle or (0, 0)
        before = dict(link.rx_bytes_by_id), link.frames_from[key], link.lost_from[key]
        sends = 0.0
        if link.capacity is not None or measure:
            start = self.now()
            self.wait_for(
                lambda: self.now() - start >= VEHICLE_SENDS_WINDOW,
                VEHICLE_SENDS_WINDOW + 1.0,
                "the vehicle's own traffic to be measured",
            )
            sent = sum(
                n - before[0].get(i, 0)
                for i, n in link.rx_bytes_by_id.items()
                if i not in budget.ANSWERS
            )
            sends = sent / max(self.now() - start, 1e-3)
            got, lost = link.frames_from[key] - before[1], link.lost_from[key] - before[2]
        else:
            got, lost = link.frames_from[key], link.lost_from[key]
        loss = lost / (got + lost) if got + lost else 0.0
        self.budget = b = budget.plan(
            link.capacity, cfg.link_margin, cfg.rate, cfg.min_state_rate, sends, self._signed,
            loss, cfg.max_state_age,
        )  # fmt: skip
        self.event(b.describe())
        attempts = budget.command_attempts(loss, cfg.command_attempts)
        if attempts > self.commander.attempts:
            self.event(f"{loss:.1%} of the vehicle's frames lost: commands sent up to {attempts}x")
            self.commander.attempts = attempts
        if b.refusal is not None:
            self.outcome = f"link budget: {b.refusal}; refusing to fly"
            return False
        return not self._aborting()

    def _stream_intervals(self) -> list[tuple[int, float]]:
        """(message id, interval [us]) of the streams the daemon asks for."""
        assert self.budget is not None
        state_us = 1e6 / self.budget.state_rate_hz
        return [
            *((m, state_us) for m in budget.STATE_STREAMS),
            (budget.LANDED_STREAM, budget.LANDED_INTERVAL * 1e6),
        ]

    def _state_steady(self, hold: float) -> bool:
        """True once the state has been usable (:meth:`state_problem`) for ``hold`` seconds
        without a break; a problem restarts the count and is kept for the refusal."""
        problem, now = self.state_problem(), self.now()
        if problem is not None:
            self._state_trouble, self._state_ok_since = problem, None
            return False
        if self._state_ok_since is None:
            self._state_ok_since = now
        return now - self._state_ok_since >= hold

    def state_problem(self) -> str | None:
        """Why the state is too old or too rare to fly on (with the measured values), or None."""
        v, cfg = self.vehicle, self.config
        age, rate = v.state_age(), v.state_rate()
        problems = []
        if not age <= cfg.max_state_age:
            shown = f"{age:.3f} s" if math.isfinite(age) else "of unknown age"
            problems.append(
                f"state {shown} old (bound {cfg.max_state_age:g} s; age by {v.clock.source})"
            )
        elif not v.clock.bounded and not cfg.allow_unsynced_clock:
            c = v.clock.counts
            problems.append(
                f"state age not bounded: {v.clock.source} ({c['timesync_replies']} TIMESYNC "
                f"replies taken, {c['timesync_refused']} refused; allow_unsynced_clock flies "
                "on lower bounds)"
            )
        if rate < RATE_TOLERANCE * cfg.min_state_rate:
            problems.append(
                f"state at {rate:.1f} Hz over the last second (the loop needs "
                f"{cfg.min_state_rate:g} Hz)"
            )
        return "; ".join(problems) or None

    def _prepare_allocator(self, heading: float) -> AllocatorBase:
        """Construct the allocator for ``heading`` and warm it with one allocation at hover
        (then forget that warm start)."""
        cfg = self.config
        self.bounds = bounds = self._flight_bounds(heading)
        allocator: AllocatorBase
        if cfg.allocator == "tilt-limited":
            allocator = TiltLimitedAllocator(self.params, bounds, heading, on_invalid="hold")
        elif cfg.allocator == "analytic-saturated":
            allocator = SaturatedClosedFormAllocator(
                self.params, bounds, heading, on_invalid="hold"
            )
        else:
            allocator = SQPAllocator(
                self.params,
                bounds,
                yaw=heading if cfg.yaw_mode == "hold" else None,
                settings=SQPSettings.realtime(),
                on_invalid="hold",
                engine=cfg.engine,
                yaw_preference=cfg.yaw_preference,
                yaw_target=heading,
                rate_smoothing=cfg.rate_smoothing,
            )
        allocator.allocate((0.0, 0.0, 0.0), allocator.hover_zeta())
        allocator.reset()
        if self.allocator is None:
            self.event(f"allocator ready: {allocator.name}, {engine_of(allocator)} engine")
        self.allocator, self._allocator_heading = allocator, heading
        return allocator

    def _read_hover(self) -> bool:
        cfg, f = self.config, self.flavor
        hover = self.commander.read_param(f.hover_param, cfg.param_attempts)
        if hover is not None and 0.05 < hover < 0.95:
            self._use_hover(hover)
            self.event(f"hover throttle {hover:.3f} from {f.hover_param}")
            return True
        if cfg.hover_fraction is None:
            self.outcome = f"no usable {f.hover_param} (got {hover}); refusing to fly"
            return False
        self._use_hover(cfg.hover_fraction)
        self._count("hover_assumed")
        msg = (
            f"WARNING: {f.hover_param} unreadable after {cfg.param_attempts} requests "
            f"(got {hover}); ASSUMING hover throttle {cfg.hover_fraction} from the config"
        )
        log.warning(msg)
        self.event(msg)
        return True

    def _use_hover(self, hover: float) -> None:
        """The hover throttle, and the thrust model built from it once (not per setpoint)."""
        self.hover_fraction = hover
        self._thrust_model = frames.ThrustModel(self.params.hover_thrust, hover)

    def _set_raw_thrust(self, raw: str) -> bool:
        cfg = self.config
        current = self.commander.read_param(raw, cfg.param_attempts)
        if current is None:
            self.outcome = f"could not read {raw}"
            return False
        wanted = float(int(current) | GUID_OPTIONS_RAW_THRUST)
        if wanted != current:
            if not self.commander.set_param(
                raw, wanted, M.MAV_PARAM_TYPE_INT32, cfg.param_attempts
            ):
                self.outcome = f"could not set {raw}"
                return False
            self._restore[raw] = (current, M.MAV_PARAM_TYPE_INT32)
            self.event(f"{raw} {int(current)} -> {int(wanted)} (raw thrust); restored at the end")
        return True

    def await_setpoints(self) -> bool:
        """Service mode: nothing arms before the planner has spoken. Wait (``setpoint_wait``,
        0: for ever, a stop ends it) for its first valid setpoint, keeping the state checks
        running so that the arming decision sees the state of the whole wait."""
        if self.setpoint_link is None:
            return True
        cfg = self.config
        self.set_stage("waiting for setpoints")
        wait = cfg.setpoint_wait if cfg.setpoint_wait > 0 else math.inf

        def heard() -> bool:
            self._state_steady(0.0)
            return self.now() - self.setpoint_time < SETPOINT_FRESH

        if not self.wait_for(heard, wait, "the planner's first setpoint"):
            if not self._aborting():
                self.outcome = f"no setpoint from the planner in {cfg.setpoint_wait:g} s"
            return False
        self.event("planner heard: arming")
        return True

    def arm_and_switch(self) -> bool:
        cfg, f = self.config, self.flavor
        st = self.vehicle.state
        self.set_stage("pre-stream")
        self._stream = "idle"
        prestream_start = self.now()
        if f.needs_prestream or cfg.prestream_time > 0:
            end = self.now() + cfg.prestream_time
            self._wait(
                lambda: not self._state_steady(0.0) or self.now() >= end,
                cfg.prestream_time + 1,
            )
        if self._aborting():
            return False
        steady = self._state_steady(0.0)
        since = self._state_ok_since  # set whenever steady
        if not steady or since is None or since > prestream_start:
            # The pre-stream loads the uplink: the state must have stayed usable throughout.
            self.outcome = f"refusing to arm: {self._state_trouble}"
            return False
        if f.mode_before_arm and not self._switch_to_offboard():
            return False
        self.set_stage("arming")
        self._arm_sent = True
        arm = self.commander.command(
            "arm", M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), effect=lambda: st.armed
        )
        if not arm.ok:
            self.outcome = f"arming failed ({arm.describe()})"
            return False
        self.event("armed")
        if self._aborting():
            return False
        if not f.mode_before_arm and not self._switch_to_offboard():
            return False
        return not self._aborting()

    def _switch_to_offboard(self) -> bool:
        """The flavor's offboard mode, until acknowledged and shown in the heartbeat."""
        f, st = self.flavor, self.vehicle.state
        self.set_stage("mode switch")
        mode = f.mode_name(f.offboard_mode)
        switch = self.commander.command(
            f"mode {mode}",
            M.MAV_CMD_DO_SET_MODE,
            f.set_mode_params(f.offboard_mode),
            effect=lambda: st.custom_mode in f.offboard_modes,
        )
        if not switch.ok:
            self.outcome = f"mode {mode} refused ({switch.describe()})"
            return False
        self.event(f"in {mode}")
        return not self._aborting()

    def spool_up(self) -> bool:
        """Idle on the ground until the motors give thrust (the flavor's spool-up time)."""
        cfg, f = self.config, self.flavor
        wait = f.spool_up_time if cfg.spool_up_time is None else cfg.spool_up_time
        self.set_stage("spool-up")
        end = self.now() + wait
        self._wait(lambda: self.now() >= end or not self.in_offboard(), wait + 1.0)
        self._stream = None
        if not self.in_offboard() or not self.vehicle.state.armed:
            self.outcome = "vehicle left the offboard mode before take-off"
            return False
        return not self._aborting()

    def in_offboard(self) -> bool:
        return self.vehicle.state.custom_mode in self.flavor.offboard_modes

    # -- the flight loop ------------------------------------------------------------------------
    def _flight_bounds(self, heading: float) -> AllocationBounds:
        """Table II at the loop period, yaw around ``heading``, U1 relative to hover thrust and
        never above what normalises to full thrust."""
        assert self.hover_fraction is not None
        paper = AllocationBounds.paper().rescaled(self.period)
        hover = self.params.hover_thrust
        u1_max = min(self.config.thrust_max_ratio * hover, hover / self.hover_fraction)
        shift = np.array([0.0, 0.0, heading, 0.0])
        lower = paper.lower + shift
        upper = paper.upper + shift
        upper[3] = u1_max
        return AllocationBounds(lower, upper, paper.rate, paper.sample_time)

    def fly(self, duration: float | None = None) -> LoopStats:
        """The fixed-rate loop; returns its statistics."""
        st = self.vehicle.state
        assert st.position is not None
        cfg = self.config
        start = st.position
        heading = st.attitude[2]
        self._start_height = self.securer.start_height = start[2]
        allocator = self.allocator
        if allocator is None or heading != self._allocator_heading:
            # The heading moved since setup (estimator drift on the ground): the same engine,
            # already loaded, for the new yaw box (tens of microseconds, no compilation).
            allocator = self._prepare_allocator(heading)
        bounds = self.bounds
        assert bounds is not None
        # The SQP's own clock (its deadline is on it); the closed forms ignore the deadline.
        clock = getattr(allocator, "clock", time.perf_counter)
        traj = self.trajectory
        T = duration if duration is not None else (traj.duration if traj else math.inf)
        n_rows = int(min(T, 3600.0) * cfg.rate) + 10
        flog = self.flightlog
        rec = flog.allocate(n_rows)
        zeta = np.clip([0.0, 0.0, heading, self.params.hover_thrust], bounds.lower, bounds.upper)
        zeta_prev = [zeta]
        saturated = [False]  # the last allocation could not realise tau: anti-windup (eq 21)
        unmet = [(0.0, 0.0, 0.0)]  # tau - B(zeta) of the last allocation (back-calculation)
        back_calculation = self.position_controller.anti_windup is AntiWindup.BACK_CALCULATION
        sat_tol = ControllerConfig().saturation_tolerance
        failsafe: dict[str, float] = {}
        track = {"max_height": 0.0, "error_since": math.inf}
        self.position_controller.reset()  # integrators start with the trajectory
        t_start = self.now()
        budget = cfg.allocation_fraction * self.period
        ref0 = traj.sample(0.0) if traj else (0.0,) * 9
        self.set_stage("flying")

        def step(k: int, deadline: float) -> bool | None:
            self.poll()
            self.heartbeat()
            now = self.now()
            if self._stop_reason:
                return False
            if "since" not in failsafe:
                reason = self._failsafe_reason(now)
                if reason == "stop":
                    return False
                if reason is not None:
                    self.failsafe_reason = reason
                    self.event(f"{reason}: failsafe")
                    failsafe["since"] = now
            if "since" in failsafe:
                # Level hover first, then hand over to the autopilot (LAND, in securing).
                if now - failsafe["since"] < cfg.failsafe_level_time:
                    self.send_level()
                    return None
                self._stop_reason = "failsafe"
                return False
            t = now - t_start
            if t > T:
                return False
            pos = st.position
            assert pos is not None
            if traj is not None and self.setpoint_link is None:
                r = traj.sample(t)
                ref = (start[0] + r[0] - ref0[0], start[1] + r[1] - ref0[1],
                       start[2] + r[2] - ref0[2], *r[3:])  # fmt: skip
                tau = self.position_controller.update(ref, pos, st.velocity, saturated[0], unmet[0])
                if not self._tracking_ok(t, now, ref, pos, track):
                    return None
            else:
                accel = self.setpoint_accel
                fresh = now - self.setpoint_time < SETPOINT_FRESH and accel is not None
                tau = accel if fresh and accel is not None else (0.0, 0.0, 0.0)
                ref = (*pos, math.nan, math.nan, math.nan, *tau)
            result = allocator.allocate(tau, zeta_prev[0], deadline=clock() + budget)
            z = result.zeta.tolist()
            self.send_attitude(z[0], z[1], z[2], z[3])
            zeta_prev[0] = result.zeta
            saturated[0] = result.residual > sat_tol
            if back_calculation:
                unmet[0] = unmet_acceleration(tau, z, self.params)
            self.state_ages.add(self.vehicle.state_age())
            state = (*pos, *st.velocity, *st.attitude, *st.body_rates)
            if flog.full():  # chunks could not be written for a long while: the row is lost
                flog.dropped_rows += 1
            rec.record_values(t, state, ref, tau, result, (z[3], math.nan, math.nan, math.nan))
            flog.tick(t)
            return None

        # The first tick at once: the idle stream of the spool-up was sent one period ago.
        loop = FixedRateLoop(
            cfg.rate, step, spin_threshold=100e-6, start_delay=0.0,
            realtime_priority=cfg.rt_priority, cpu=cfg.cpu,
        )  # fmt: skip
        before = self._link_snapshot()
        stats = loop.run(duration=T)
        stats.realtime["memory_locked"] = self.memory_locked
        self.loop_stats = stats
        self.link_in_flight = self._link_usage(before)
        return stats

    def _link_snapshot(self) -> _LinkSnapshot:
        c, link = self.link.counters, self.link
        return (self.now(), c["rx_bytes"], c["tx_bytes"], c["bad_frame"],
                dict(link.rx_bytes_by_id), dict(link.tx_bytes_by_id))  # fmt: skip

    def _link_usage(self, before: _LinkSnapshot) -> dict[str, Any]:
        """Bytes per second each way since ``before``, per message, and the share of the
        link's capacity they used (where it is known)."""
        t0, rx0, tx0, bad0, rx_ids, tx_ids = before
        dt = max(self.now() - t0, 1e-3)
        c, link, cap = self.link.counters, self.link, self.link.capacity

        def per_message(now: dict[int, int], then: dict[int, int]) -> dict[str, float]:
            rates = {i: (n - then.get(i, 0)) / dt for i, n in now.items()}
            return {_message_name(i): round(r, 1) for i, r in sorted(rates.items()) if r > 0}

        rx, tx = (c["rx_bytes"] - rx0) / dt, (c["tx_bytes"] - tx0) / dt
        return {
            "seconds": round(dt, 3),
            "bad_frames": c["bad_frame"] - bad0,
            "rx_bytes_per_s": round(rx, 1),
            "tx_bytes_per_s": round(tx, 1),
            "rx_utilisation": None if cap is None else round(rx / cap, 4),
            "tx_utilisation": None if cap is None else round(tx / cap, 4),
            "rx_by_message": per_message(dict(link.rx_bytes_by_id), rx_ids),
            "tx_by_message": per_message(dict(link.tx_bytes_by_id), tx_ids),
        }

    def _failsafe_reason(self, now: float) -> str | None:
        """Why the flight must fail safe now, ``"stop"`` to stop commanding, or None."""
        v, cfg = self.vehicle, self.config
        st = v.state
        if now - st.heartbeat_time > cfg.heartbeat_timeout:
            return "vehicle heartbeat lost"
        if not self.in_offboard() or not st.armed:
            self._stop_reason = "pilot took over" if st.armed else "vehicle disarmed"
            self.event(f"{self._stop_reason}: stop commanding")
            return "stop"
        if not v.fresh(cfg.state_timeout):
            return "state stale or missing"
        problem = self.state_problem()
        if problem is not None:
            return f"state unusable: {problem}"
        return None

    def _tracking_ok(
        self,
        t: float,
        now: float,
        ref: tuple[float, ...],
        pos: tuple[float, float, float],
        track: dict[str, float],
    ) -> bool:
        """Lift-off and tracking checks; False once the flight was stopped by one of them."""
        cfg = self.config
        height = pos[2] - self._start_height
        track["max_height"] = max(track["max_height"], height)
        wants_air = ref[2] - self._start_height > _LIFTOFF_REF
        if t > cfg.liftoff_timeout and wants_air and track["max_height"] < _LIFTOFF_HEIGHT:
            self.failsafe_reason = f"no lift-off after {cfg.liftoff_timeout:.1f} s"
            self.event(f"{self.failsafe_reason}: aborting")
            self._stop_reason = "no lift-off"
            return False
        if math.dist(ref[:3], pos) > cfg.max_position_error:
            track["error_since"] = min(track["error_since"], now)
            if now - track["error_since"] >= cfg.tracking_error_time:
                self.failsafe_reason = (
                    f"tracking error above {cfg.max_position_error} m for "
                    f"{cfg.tracking_error_time} s"
                )
                self.event(f"{self.failsafe_reason}: failsafe")
                self._stop_reason = "failsafe"
                return False
        else:
            track["error_since"] = math.inf
        return True

    # -- ending, whatever the reason ------------------------------------------------------------
    def secure_vehicle(self) -> None:
        """Leave the vehicle disarmed on the ground or landing in the air
        (:mod:`firmware_bridge.securing`)."""
        self._securing = True
        self._stream = None
        if self.vehicle.vehicle is None:
            self.vehicle_state = "never connected"
            return
        self.set_stage("securing")
        self.vehicle_state = self.securer.secure(self._stop_reason, self._arm_sent)

    def restore_params(self) -> None:
        self.securer.restore(self._restore)

    def request_stop(self, *_: object) -> None:
        self._signals += 1
        if self._stop_reason is None:
            self._stop_reason = "signal"

    def run(self, duration: float | None = None) -> int:
        """The whole sequence; returns the exit code (see the module docstring)."""
        old = {}
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                old[s] = signal.getsignal(s)
                signal.signal(s, self.request_stop)
        except ValueError:
            old = {}  # not the main thread
        flown = False
        try:
            ok = (
                self.connect()
                and self.setup()
                and self.await_setpoints()
                and self.arm_and_switch()
                and self.spool_up()
            )
            if ok:
                self.fly(duration)
                flown = True
                self.outcome = self._stop_reason or "trajectory done"
            elif self._stop_reason and self.outcome == "not started":
                self.outcome = self._stop_reason
            elif self._stop_reason:
                self.outcome = f"{self._stop_reason} ({self.outcome})"
            self.event(f"flight ended: {self.outcome}")
        except Exception as exc:  # a bug must still end in a secured vehicle and logs
            log.exception("daemon error")
            self.outcome = f"internal error: {exc!r}"
        finally:
            try:
                self.secure_vehicle()
                self.restore_params()
            except Exception as exc:
                log.exception("error while securing the vehicle")
                self.vehicle_state = f"UNKNOWN: error while securing ({exc!r})"
            self.set_stage("done")
            self.event(f"vehicle: {self.vehicle_state}")
            self.write_logs()
            self.link.close()
            if self.setpoint_link is not None:
                self.setpoint_link.close()
            for s, h in old.items():
                signal.signal(s, h)
        return self.exit_code(flown)

    def exit_code(self, flown: bool) -> int:
        vs = self.vehicle_state
        if vs.startswith("in the pilot's hands"):
            return _ABORT_CODE
        secured = vs in SECURED or (vs == "landing" and self.config.landing_timeout == 0)
        left_flying = vs.startswith("armed in the air")  # land_on_exit off: the user's choice
        if not (secured or left_flying):
            return _UNSECURED_CODE
        if not flown:
            return 0 if self._stop_reason == "signal" else _SETUP_FAILURES_CODE
        return 0 if self.outcome in ("trajectory done", "signal") else _ABORT_CODE

    def summary(self) -> dict[str, Any]:
        link = dict(self.link.counters)
        return {
            "outcome": self.outcome,
            "vehicle_state": self.vehicle_state,
            "stage": self.stage,
            "failsafe_reason": self.failsafe_reason,
            "flavor": self.flavor.name,
            "hover_fraction": self.hover_fraction,
            "angle_boost_undone": self.angle_boost,
            "config": asdict(self.config),
            "counts": {**self.counts, **self.vehicle.counts},
            "link": link,
            "commands": [c.__dict__ for c in self.commander.history],
            "loop": self.loop_stats.summary() if self.loop_stats else None,
            "max_setpoint_gap_s": round(self.max_setpoint_gap[0], 6),
            "max_setpoint_gap_stage": self.max_setpoint_gap[1] or None,
            "setpoint_gaps_in_flight": self.setpoint_gaps.summary_ms(),
            "link_budget": None if self.budget is None else self.budget.to_json(),
            "link_in_flight": self.link_in_flight,
            "state": self._state_summary(),
            "notifications": [n.__dict__ for n in self.vehicle.notifications],
            "events": self.events,
        }

    def _state_summary(self) -> dict[str, Any]:
        v = self.vehicle
        rtt = v.clock.round_trip()
        return {
            "age_source": v.clock.source,
            "clock_rate": round(v.clock.rate, 6),
            "ages_in_flight": self.state_ages.summary_ms(),
            "rate_hz_last_second": round(v.state_rate(), 1),
            "timesync_round_trip_ms": round(rtt * 1e3, 2) if math.isfinite(rtt) else None,
            **v.clock.counts,
        }

    def write_logs(self) -> None:
        if self.flightlog.errors:
            self.counts["log_errors"] = self.counts.get("log_errors", 0) + self.flightlog.errors
        if self.flightlog.dropped_rows:
            self.counts["log_dropped_rows"] = self.flightlog.dropped_rows
        self._write_metrics(self.flightlog.finish(self.summary()))

    def _write_metrics(self, whole: SimulationLog | None) -> None:
        """``metrics.json`` in the schema of ``rtalloc simulate`` and ``run`` (mode "bridge")."""
        bounds = self.bounds
        if self.log_dir is None or whole is None or whole.n < 2 or bounds is None:
            return
        try:
            metrics = compute_metrics(whole, bounds, fixed_yaw=self.config.yaw_mode == "hold")
            setup = {"control_period_s": self.period, "flavor": self.flavor.name}
            alloc = getattr(self, "allocator", None)
            entry = {
                **metrics.to_json(),
                "allocator": self.config.allocator,
                "engine": "unknown" if alloc is None else engine_of(alloc),
            }
            doc = metrics_document("bridge", {"bridge": entry}, setup, bounds)
            write_json(self.log_dir / "metrics.json", doc)
        except (OSError, ValueError, ArithmeticError) as exc:
            self.counts["log_errors"] = self.counts.get("log_errors", 0) + 1
            log.warning("metrics.json not written: %s", exc)


def _message_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)

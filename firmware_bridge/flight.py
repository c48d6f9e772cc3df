"""The flight: the trajectory flown in a :class:`~rtalloc.rt.realtime.FixedRateLoop`, relative
to the start position and heading.

Each tick: receive, then the failsafes (below), then the position PID (eq 21) on the trajectory
sample (or, in service mode, the planner's acceleration), the allocation (the SQP, eqs 11-17,
or a closed form) within ``allocation_fraction`` of the period, one SET_ATTITUDE_TARGET
(:class:`~firmware_bridge.setpoints.SetpointSender`). What need not be at the deadline goes
:data:`PREPARE_LEAD` before the next one: the tick's row of the flight log and a step of its
chunk writer, the receive queue drained (the tick's own poll then takes only what came since),
our heartbeat and TIMESYNC requests. Yaw is held at the start heading (``yaw_mode = "hold"``)
or allocated within Table II's +-7 deg around it (``"free"``); U1 is bounded relative to the
hover thrust.

Failsafes (level hover for ``failsafe_level_time``, then the flight ends and the vehicle is
secured): vehicle heartbeat lost, state stale or unusable
(:class:`~firmware_bridge.state_check.StateCheck`), tracking error beyond
``max_position_error`` for ``tracking_error_time``. No lift-off by ``liftoff_timeout`` ends
the flight at once. A vehicle that leaves the offboard mode or disarms (a pilot takes over) is
not commanded any further.
"""

from __future__ import annotations

import gc
import math
import time
from typing import Any

import numpy as np

from firmware_bridge.flightlog import FlightLog
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.session import SETPOINT_FRESH, Session
from firmware_bridge.state_age import Histogram
from firmware_bridge.state_check import StateCheck
from rtalloc.core.allocator_base import AllocatorBase
from rtalloc.core.analytic import SaturatedClosedFormAllocator
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.native import NativeUnavailableError
from rtalloc.core.result import AllocationResult, AllocationStatus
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
from rtalloc.sim.trajectory import Trajectory

M = mavlink2

#: Height above the start that counts as airborne, and the reference climb that asks for it [m].
_LIFTOFF_HEIGHT, _LIFTOFF_REF = 0.05, 0.10
#: Before each tick, this long [s]: the flight log's chunk step and the receive queue drained
#: (``Flight._prepare``), then the links waited on and each arrival digested as it comes
#: (``Session.receive_for``), so that the tick (its own poll takes what came in the loop's
#: last spin) finds the state digested and its caches warm: on PX4's onboard link (about
#: 24 kB/s) the receive path was most of a tick's compute, cold after the sleep, and a chunk
#: step its p99.
PREPARE_LEAD = 2.0e-3
#: The row of a tick flown by the autopilot's own controller: no allocation.
_NO_ALLOCATION = AllocationResult(
    np.full(4, math.nan), AllocationStatus.CONVERGED, 0, 0, 0, math.nan, math.nan, 0.0
)
#: Time, bytes received and sent, bad frames, and bytes per message id each way.
_LinkSnapshot = tuple[float, int, int, int, dict[int, int], dict[int, int]]


class Flight:
    """The flight stage of one session (see the module docstring).

    Parameters
    ----------
    session : Session
    state : StateCheck
    trajectory : Trajectory, optional
        The path relative to the start (world frame, z up); None in service mode.
    flightlog : FlightLog
        Where the rows go.
    """

    def __init__(
        self,
        session: Session,
        state: StateCheck,
        trajectory: Trajectory | None,
        flightlog: FlightLog,
    ) -> None:
        self.session = session
        self.state = state
        self.trajectory = trajectory
        self.flightlog = flightlog
        # The position loop of rtalloc's simulations (ControllerConfig's anti-windup), whichever
        # allocator flies.
        self.position_controller = PositionController.from_config(
            ControllerConfig(), session.period
        )
        self.allocator: AllocatorBase | None = None
        self._allocator_heading = math.nan
        self.bounds: AllocationBounds | None = None
        self.start_height = 0.0
        self.memory_locked = False
        self.failsafe_reason: str | None = None
        self.loop_stats: LoopStats | None = None
        #: In flight: the age of the state each tick flew on.
        self.state_ages = Histogram()
        self.link_in_flight: dict[str, Any] | None = None
        #: ``control = "position"``: position targets to the autopilot's own controller.
        self.autopilot_control = session.config.control == "position"
        #: Where the trajectory is relative to, when the vehicle took off by itself before it
        #: (:meth:`~firmware_bridge.arming.Arming.take_off`), and the trajectory time it then
        #: starts at [s]; None and 0: the position and the time at which the loop starts.
        self.ground: tuple[float, float, float] | None = None
        self.trajectory_from = 0.0
        #: The flight's clock on the vehicle's (``time_boot_ms``, mapped by TIMESYNC) and on
        #: the trajectory's, at the first and the last tick, and the trajectory's origin
        #: (world frame): what aligns a recording of the vehicle's own positions with the
        #: reference (``bridge.json``'s ``trajectory_clock``).
        self.trajectory_clock: dict[str, Any] | None = None
        #: The loop's state is set up (:meth:`fly` began): :meth:`steer` can fly the vehicle.
        self.steerable = False
        self._heading = math.nan
        self._zeta_prev: np.ndarray | None = None

    # -- before arming --------------------------------------------------------------------------
    def prepare(self) -> bool:
        """Ready before armed: whatever loading the allocator takes happens now, never between
        the arming command and the first setpoint (PX4 leaves offboard after 1 s without one);
        then the garbage collector frozen and the memory locked (if configured)."""
        s = self.session
        heading = s.vehicle.state.attitude[2]
        if self.autopilot_control:
            self.bounds = s.setpoints.bounds = self.flight_bounds(heading)  # the idle stream's
            s.event("flying the autopilot's own position controller (position targets)")
        else:
            try:
                self.prepare_allocator(heading)
            except (NativeUnavailableError, ValueError) as exc:
                s.outcome = f"allocator unavailable: {exc}"
                return False
        # The flight loop freezes the garbage collector after a full collection; collected and
        # frozen now, that collection costs microseconds at take-off instead of tens of ms.
        gc.collect()
        gc.freeze()
        if s.config.lock_memory:
            # Locking faults in every page of the process: 0.1-0.2 s measured, so before
            # arming, never between two setpoints (it was a 200 ms gap at take-off).
            self.memory_locked = lock_memory()
            s.event("memory locked" if self.memory_locked else "memory locking refused")
        return not s.aborting()

    def flight_bounds(self, heading: float) -> AllocationBounds:
        """Table II at the loop period, yaw around ``heading``, roll and pitch within the
        configured tilt (Table II's 14 deg by default), U1 relative to hover thrust and never
        above what normalises to full thrust."""
        s = self.session
        hover_fraction = s.setpoints.hover_fraction
        assert hover_fraction is not None
        paper = AllocationBounds.paper().rescaled(s.period)
        hover = s.params.hover_thrust
        u1_max = min(s.config.thrust_max_ratio * hover, hover / hover_fraction)
        shift = np.array([0.0, 0.0, heading, 0.0])
        lower = paper.lower + shift
        upper = paper.upper + shift
        tilt = math.radians(s.config.tilt_max)
        lower[:2], upper[:2] = -tilt, tilt
        upper[3] = u1_max
        return AllocationBounds(lower, upper, paper.rate, paper.sample_time)

    def prepare_allocator(self, heading: float) -> AllocatorBase:
        """Construct the allocator for ``heading`` and warm it with one allocation at hover
        (then forget that warm start)."""
        s = self.session
        cfg = s.config
        self.bounds = s.setpoints.bounds = bounds = self.flight_bounds(heading)
        allocator: AllocatorBase
        if cfg.allocator == "tilt-limited":
            allocator = TiltLimitedAllocator(s.params, bounds, heading, on_invalid="hold")
        elif cfg.allocator == "analytic-saturated":
            allocator = SaturatedClosedFormAllocator(s.params, bounds, heading, on_invalid="hold")
        else:
            allocator = SQPAllocator(
                s.params,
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
            s.event(f"allocator ready: {allocator.name}, {engine_of(allocator)} engine")
        self.allocator, self._allocator_heading = allocator, heading
        return allocator

    # -- the loop -------------------------------------------------------------------------------
    def fly(self, duration: float | None = None) -> LoopStats:
        """The fixed-rate loop; returns its statistics."""
        s = self.session
        st = s.vehicle.state
        assert st.position is not None
        cfg = s.config
        self._start = self.ground or st.position
        self._heading = heading = st.attitude[2]
        self.start_height = self._start[2]
        allocator = self.allocator
        if not self.autopilot_control and (allocator is None or heading != self._allocator_heading):
            # The heading moved since setup (estimator drift on the ground): the same engine,
            # already loaded, for the new yaw box (tens of microseconds, no compilation).
            allocator = self.prepare_allocator(heading)
        self._allocator = allocator
        bounds = self.bounds
        assert bounds is not None
        # The SQP's own clock (its deadline is on it); the closed forms ignore the deadline.
        self._clock = getattr(allocator, "clock", time.perf_counter)
        traj = self.trajectory
        self._duration = T = (
            duration if duration is not None else (traj.duration if traj else math.inf)
        )
        n_rows = int(min(T, 3600.0) * cfg.rate) + 10
        self._rec = self.flightlog.allocate(n_rows)
        zeta = np.clip([0.0, 0.0, heading, s.params.hover_thrust], bounds.lower, bounds.upper)
        self._zeta_prev = zeta
        self._saturated = False  # the last allocation could not realise tau: anti-windup (eq 21)
        self._unmet = (0.0, 0.0, 0.0)  # tau - B(zeta) of the last allocation (back-calculation)
        self._back_calculation = self.position_controller.anti_windup is AntiWindup.BACK_CALCULATION
        self._sat_tol = ControllerConfig().saturation_tolerance
        self._failsafe_since: float | None = None
        self._max_height = 0.0
        self._error_since = math.inf
        self.position_controller.reset()  # integrators start with the trajectory
        self._t_start = s.now() - self.trajectory_from
        self._budget = cfg.allocation_fraction * s.period
        self._ref0 = traj.sample(0.0) if traj else (0.0,) * 9
        self._row: tuple[Any, ...] | None = None  # the last tick's, until _prepare logs it
        self._tau = np.zeros(3)  # the allocator's input, refilled each tick
        self.steerable = True
        s.set_stage("flying")
        # The first tick at once: the idle stream of the spool-up was sent one period ago.
        loop = FixedRateLoop(
            cfg.rate, self._tick, spin_threshold=100e-6, start_delay=0.0,
            realtime_priority=cfg.rt_priority, cpu=cfg.cpu, measure_waits=True,
            prepare=self._prepare, prepare_lead=PREPARE_LEAD, idle=s.receive_for,
        )  # fmt: skip
        before = link_snapshot(s.link, s.now())
        self._note_clock("start")
        stats = loop.run(duration=T - self.trajectory_from)
        self._log_row()  # the last tick's
        self._note_clock("end")
        stats.realtime["memory_locked"] = self.memory_locked
        self.loop_stats = stats
        self.link_in_flight = link_usage(s.link, before, s.now())
        return stats

    def _note_clock(self, when: str) -> None:
        s = self.session
        now = s.now()
        clock = s.vehicle.clock
        offset = clock.offset_low()
        vehicle = (now - offset) / clock.rate if math.isfinite(offset) else math.nan
        tc = self.trajectory_clock = self.trajectory_clock or {
            "origin_world_m": list(self._start),
            "reference_origin_m": list(self._ref0[:3]),
            "heading_rad": self._heading,
        }
        tc[when] = {
            "trajectory_s": now - self._t_start,
            "vehicle_s": vehicle if math.isfinite(vehicle) else None,
        }

    def _prepare(self) -> None:
        """Work before a tick's deadline that need not be in it: the log, the receive queue,
        and our heartbeat and TIMESYNC requests."""
        self._log_row()
        self.session.poll()
        self.session.heartbeat()

    def _tick(self, k: int, deadline: float) -> bool | None:
        """One tick of the loop: False ends the flight."""
        s = self.session
        s.poll()
        now = s.now()
        if s.stop_reason:
            return False
        if self._failsafe_since is None and not self._check_failsafes(now):
            return False
        if self._failsafe_since is not None:
            # Level hover first, then hand over to the autopilot (LAND, in securing).
            if now - self._failsafe_since < s.config.failsafe_level_time:
                self._hold()
                return None
            s.stop_reason = "failsafe"
            return False
        t = now - self._t_start
        if t > self._duration:
            return False
        st = s.vehicle.state
        pos = st.position
        assert pos is not None
        if self.trajectory is not None and s.setpoint_link is None:
            r = self.trajectory.sample(t)
            start, ref0 = self._start, self._ref0
            ref = (start[0] + r[0] - ref0[0], start[1] + r[1] - ref0[1],
                   start[2] + r[2] - ref0[2], *r[3:])  # fmt: skip
            tau = self.position_controller.update(
                ref, pos, st.velocity, self._saturated, self._unmet
            )
            if not self._tracking_ok(t, now, ref, pos):
                return None
        else:
            accel = s.setpoint_accel
            fresh = now - s.setpoint_time < SETPOINT_FRESH and accel is not None
            tau = accel if fresh and accel is not None else (0.0, 0.0, 0.0)
            ref = (*pos, math.nan, math.nan, math.nan, *tau)
        self._allocate_and_send(t, tau, ref, pos)
        return None

    def _hold(self) -> None:
        """The failsafe's first step: level hover (attitude), or a hold where the vehicle is
        (position targets)."""
        s = self.session
        if self.autopilot_control:
            st = s.vehicle.state
            pos = st.position or self._start
            s.setpoints.send_position(pos, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), self._heading)
        else:
            s.setpoints.send_level()

    def _allocate_and_send(
        self,
        t: float,
        tau: tuple[float, float, float],
        ref: tuple[float, ...],
        pos: tuple[float, float, float],
    ) -> None:
        s = self.session
        result = self.command(tau, ref)
        st = s.vehicle.state
        state = (*pos, *st.velocity, *st.attitude, *st.body_rates)
        # Its log row, the state's age and the chunk writer's step go in before the next tick
        # (_prepare): the setpoint is out, nothing in the row changes by waiting.
        self._row = (t, state, ref, tau, result, s.vehicle.state_age())

    def _log_row(self) -> None:
        """The last tick's row (:meth:`_allocate_and_send`), and the chunk writer's step."""
        row, self._row = self._row, None
        if row is None:
            return
        t, state, ref, tau, result, age = row
        self.state_ages.add(age)
        flog = self.flightlog
        if flog.full():  # chunks could not be written for a long while: the row is lost
            flog.dropped_rows += 1
        u1 = float(result.zeta[3])
        self._rec.record_values(t, state, ref, tau, result, (u1, math.nan, math.nan, math.nan))
        flog.tick(t)

    def command(
        self,
        tau: tuple[float, float, float],
        ref: tuple[float, ...],
        thrust_cap: float = math.inf,
    ) -> AllocationResult:
        """One setpoint: ``tau`` allocated and sent as an attitude target (U1 at most
        ``thrust_cap``, which then counts as saturated for the anti-windup), or (the autopilot's
        own controller) the reference sample ``ref`` sent as a position target."""
        s = self.session
        if self.autopilot_control:  # the autopilot's own controller: the reference as is
            s.setpoints.send_position(ref[0:3], ref[3:6], ref[6:9], self._heading)
            return _NO_ALLOCATION
        assert self._allocator is not None
        # A float64 vector: the compiled engine takes it as is (a tuple is converted, checked,
        # on a slower path: p50 66 us a tick against 25 us, against the peer's PX4 traffic).
        tau_v = self._tau
        tau_v[0], tau_v[1], tau_v[2] = tau
        result = self._allocator.allocate(
            tau_v, self._zeta_prev, deadline=self._clock() + self._budget
        )
        z = result.zeta.tolist()
        capped = z[3] > thrust_cap
        if capped:
            z[3] = thrust_cap
        s.setpoints.send_attitude(z[0], z[1], z[2], z[3])
        self._zeta_prev = np.array(z) if capped else result.zeta  # what was sent: the rate bound's
        self._saturated = capped or result.residual > self._sat_tol
        if self._back_calculation:
            self._unmet = unmet_acceleration(tau, z, s.params)
        return result

    @property
    def heading(self) -> float:
        """The heading the flight holds (its start's) [rad]."""
        return self._heading

    def last_thrust(self) -> float:
        """U1 of the last allocation [N] (hover thrust before the first)."""
        zeta = self._zeta_prev
        return float(zeta[3]) if zeta is not None else self.session.params.hover_thrust

    def steer(self, ref: tuple[float, ...], thrust_cap: float = math.inf) -> None:
        """One setpoint toward the reference sample ``ref`` (9 floats, world frame) from the
        state now, without a log row: the position loop (eq 21) and :meth:`command`. The tick of
        the daemon's own descent (:mod:`firmware_bridge.descent`)."""
        st = self.session.vehicle.state
        assert st.position is not None
        tau = self.position_controller.update(
            ref, st.position, st.velocity, self._saturated, self._unmet
        )
        self.command(tau, ref, thrust_cap)

    def _check_failsafes(self, now: float) -> bool:
        """False: stop commanding now; a failsafe starts the level hover (``_failsafe_since``)."""
        reason = self._failsafe_reason(now)
        if reason == "stop":
            return False
        if reason is not None:
            s = self.session
            self.failsafe_reason = reason
            s.event(f"{reason}: failsafe")
            self._failsafe_since = now
        return True

    def _failsafe_reason(self, now: float) -> str | None:
        """Why the flight must fail safe now, ``"stop"`` to stop commanding, or None."""
        s = self.session
        v, cfg = s.vehicle, s.config
        st = v.state
        if now - st.heartbeat_time > cfg.heartbeat_timeout:
            return "vehicle heartbeat lost"
        if st.custom_mode not in s.flavor.offboard_modes or not st.armed:
            s.stop_reason = "pilot took over" if st.armed else "vehicle disarmed"
            s.event(f"{s.stop_reason}: stop commanding")
            return "stop"
        return self.state.flight_problem()

    def _tracking_ok(
        self, t: float, now: float, ref: tuple[float, ...], pos: tuple[float, float, float]
    ) -> bool:
        """Lift-off and tracking checks; False once the flight was stopped by one of them."""
        s = self.session
        cfg = s.config
        height = pos[2] - self.start_height
        self._max_height = max(self._max_height, height)
        wants_air = ref[2] - self.start_height > _LIFTOFF_REF
        if t > cfg.liftoff_timeout and wants_air and self._max_height < _LIFTOFF_HEIGHT:
            self.failsafe_reason = f"no lift-off after {cfg.liftoff_timeout:.1f} s"
            s.event(f"{self.failsafe_reason}: aborting")
            s.stop_reason = "no lift-off"
            return False
        if math.dist(ref[:3], pos) > cfg.max_position_error:
            self._error_since = min(self._error_since, now)
            if now - self._error_since >= cfg.tracking_error_time:
                self.failsafe_reason = (
                    f"tracking error above {cfg.max_position_error} m for "
                    f"{cfg.tracking_error_time} s"
                )
                s.event(f"{self.failsafe_reason}: failsafe")
                s.stop_reason = "failsafe"
                return False
        else:
            self._error_since = math.inf
        return True


def link_snapshot(link: MavLink, now: float) -> _LinkSnapshot:
    c = link.counters
    return (now, c["rx_bytes"], c["tx_bytes"], c["bad_frame"],
            dict(link.rx_bytes_by_id), dict(link.tx_bytes_by_id))  # fmt: skip


def link_usage(link: MavLink, before: _LinkSnapshot, now: float) -> dict[str, Any]:
    """Bytes per second each way since ``before``, per message, and the share of the link's
    capacity they used (where it is known)."""
    t0, rx0, tx0, bad0, rx_ids, tx_ids = before
    dt = max(now - t0, 1e-3)
    c, cap = link.counters, link.capacity

    def per_message(current: dict[int, int], then: dict[int, int]) -> dict[str, float]:
        rates = {i: (n - then.get(i, 0)) / dt for i, n in current.items()}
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


def _message_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)

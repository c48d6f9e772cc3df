"""SET_ATTITUDE_TARGET (or, for comparison, SET_POSITION_TARGET_LOCAL_NED) from paper-frame
references, and nothing unsafe ever sent.

:meth:`SetpointSender.send_attitude` checks every setpoint before it leaves (finite, below
90 deg of tilt, inside the flight's bounds, a unit quaternion, thrust in [0, 1]) and sends level
hover instead of one that fails (counted in ``unsafe_setpoints``). It also keeps the gaps
between setpoints, which PX4 watches (it leaves offboard after 1 s without one).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_bridge import frames
from firmware_bridge.link import MavLink
from firmware_bridge.link import mavlink2 as M
from firmware_bridge.state_age import Histogram
from firmware_bridge.vehicle import Commander, StateFilter
from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams

#: SET_POSITION_TARGET_LOCAL_NED's type_mask for position, velocity, acceleration and yaw (the
#: yaw rate ignored).
POSITION_VELOCITY_ACCELERATION = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_ZERO = (0.0, 0.0, 0.0)


class SetpointSender:
    """Attitude setpoints to the vehicle (see the module docstring).

    Parameters
    ----------
    link : MavLink
    vehicle : StateFilter
        The current yaw (level hover keeps it) and tilt (angle boost).
    commander : Commander
        The target system and component.
    params : QuadParams
        U1 at hover maps to the hover throttle.
    counts : dict
        ``setpoints_sent`` and ``unsafe_setpoints`` are counted in it.
    now : callable
        The daemon's clock [s].
    """

    def __init__(
        self,
        link: MavLink,
        vehicle: StateFilter,
        commander: Commander,
        params: QuadParams,
        counts: dict[str, int],
        now: Callable[[], float],
    ) -> None:
        self.link = link
        self.vehicle = vehicle
        self.commander = commander
        self.params = params
        self.counts = counts
        self.now = now
        self.hover_fraction: float | None = None
        self._thrust_model: frames.ThrustModel | None = None
        #: The autopilot multiplies thrust by 1/cos(tilt) (ArduCopter ``ATC_ANG_BOOST``).
        self.angle_boost = False
        #: The flight's bounds (roll, pitch and U1 are checked against them), once known.
        self.bounds: AllocationBounds | None = None
        #: The stage (gaps in flight are kept apart), the ARM command sent (gaps count from
        #: then), securing (the stream ends on purpose: LAND takes over).
        self.stage = ""
        self.arm_sent = False
        self.securing = False
        #: The longest the armed vehicle went without a setpoint (from the ARM command until
        #: the hand-over to LAND), and the stage it happened in.
        self.max_gap: tuple[float, str] = (0.0, "")
        #: In flight: the gaps between setpoints.
        self.gaps_in_flight = Histogram()
        self._last_at: float | None = None
        #: When the last setpoint of any stage went out [s].
        self.sent_at = -math.inf
        #: Called after every setpoint (the session's TIMESYNC request follows it when due).
        self.after_send: Callable[[], None] = lambda: None
        #: Position targets (:meth:`send_position`): the largest distance from the origin [m],
        #: speed [m/s] and acceleration [m/s^2] sent as asked.
        self.max_distance, self.max_speed, self.max_acceleration = 1.0e4, 50.0, 2.0 * 9.81

    def use_hover(self, hover: float) -> None:
        """The hover throttle, and the thrust model built from it once (not per setpoint)."""
        self.hover_fraction = hover
        self._thrust_model = frames.ThrustModel(self.params.hover_thrust, hover)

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
        self.link.send_attitude_target(
            int(self.now() * 1000) & 0xFFFFFFFF, ts, tc, frames.IGNORE_BODY_RATES, q,
            _ZERO, thrust,
        )  # fmt: skip
        self.counts["setpoints_sent"] += 1
        self._note_gap()
        return ok

    def send_position(
        self,
        position: tuple[float, ...],
        velocity: tuple[float, ...],
        acceleration: tuple[float, ...],
        yaw: float,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED for paper-frame (z up) position, velocity and
        acceleration at heading ``yaw`` (the autopilot's own position controller flies it);
        refuses (and sends a hold at the vehicle's position instead, or nothing while that is
        unknown) anything not finite, a position farther than :attr:`max_distance` from the
        origin, a speed above :attr:`max_speed` or an acceleration above
        :attr:`max_acceleration`. Returns True if sent as asked."""
        vals = (*position, *velocity, *acceleration, yaw)
        ok = len(vals) == 10 and all(map(math.isfinite, vals))
        if ok:
            ok = (
                math.hypot(*position) <= self.max_distance
                and math.hypot(*velocity) <= self.max_speed
                and math.hypot(*acceleration) <= self.max_acceleration
            )
        if not ok:
            self.counts["unsafe_setpoints"] += 1
            st = self.vehicle.state
            if st.position is None:  # no position to hold at: nothing (never the origin)
                return False
            position, velocity, acceleration, yaw = st.position, _ZERO, _ZERO, st.attitude[2]
        p, v, a = (frames.world_to_ned(*x) for x in (position, velocity, acceleration))
        ts, tc = self.commander.target()
        self.link.mav.set_position_target_local_ned_send(
            int(self.now() * 1000) & 0xFFFFFFFF, ts, tc, M.MAV_FRAME_LOCAL_NED,
            POSITION_VELOCITY_ACCELERATION, *p, *v, *a, frames.yaw_world_to_ned(yaw), 0.0,
        )  # fmt: skip
        self.counts["setpoints_sent"] += 1
        self._note_gap()
        return ok

    def send_level(self, idle: bool = False) -> None:
        """Level attitude at the current yaw: hover thrust, or zero thrust when ``idle``."""
        if self.hover_fraction is None:
            return
        u1 = 0.0 if idle else self.params.hover_thrust
        self.send_attitude(0.0, 0.0, self.vehicle.state.attitude[2], u1)

    def _note_gap(self) -> None:
        """Gaps count from the last setpoint before the ARM command; while securing the stream
        ends on purpose (LAND takes over), so none count."""
        now, last = self.now(), self._last_at
        if self.arm_sent and last is not None:
            if now - last > self.max_gap[0]:
                self.max_gap = (now - last, self.stage)
            if self.stage == "flying":
                self.gaps_in_flight.add(now - last)
        self._last_at = None if self.securing else now
        self.sent_at = now
        self.after_send()

"""The daemon's own descent, for a vehicle in the air whose autopilot refuses LAND.

PX4 SITL was seen to answer LAND with TEMPORARILY_REJECTED in flight ("No valid data from
Baro/Compass"), every one of the daemon's attempts. Giving up there leaves the vehicle armed in
the offboard mode with no setpoints: the autopilot's offboard-loss failsafe, which on PX4 asks
for the same LAND. While the daemon still has a usable state and the vehicle is still in its
offboard mode, it can do better: fly the vehicle down itself, with the flight's own position
loop (eq 21) and allocator (:meth:`~firmware_bridge.flight.Flight.steer`), and disarm it once on
the ground. It is a flagged fallback: counted (``own_descents``), said in the events, and the
vehicle's state at the end says the daemon landed it.

The reference goes straight down from where the descent starts at ``own_descent_speed`` (half
of it in the last :data:`SLOW_HEIGHT`), to :data:`PRESS_DEPTH` below the flight's start height.
Within :data:`TOUCHDOWN_HEIGHT` of the start height the touchdown begins: the loop flies on
under a thrust cap that falls from the last allocation's U1 to zero over :data:`RAMP_TIME` (as
``1 - (t/T)^2``: gently at first, while the vehicle may not have touched yet), then stays at
zero. An autopilot's landing detector wants low thrust and no vertical movement, and the
position loop alone does not give it: on PX4 SITL the estimator's height drifted by +-0.4 m
with the vehicle on the ground, the loop chased it at 60-75 % of hover thrust, and PX4 never
reported it landed. On the ground (:meth:`~firmware_bridge.securing.Securer.on_ground`: the
vehicle's landed state, or near the start height and still) for :data:`SETTLE_TIME`, the
descent ends and the caller disarms, streaming level at zero thrust meanwhile.

While LAND is being asked for, :meth:`OwnDescent.hold` keeps the vehicle where it is with the
same loop: without setpoints PX4 leaves OFFBOARD after ``COM_OF_LOSS_T`` (PX4 SITL went to its
Position-mode failsafe during the refused attempts), and no own descent is possible after that.

It ends without landing, and the daemon stops commanding, when flying on would be blind or
unwanted: the state stale or unusable, the heartbeat lost (the autopilot's own failsafe is then
the better pilot), the vehicle out of the offboard mode (LAND accepted after all, or a pilot)
or disarmed, two more stop signals, or the time up (the height at the descent speed, plus
``landing_timeout``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_bridge.flight import Flight
from firmware_bridge.session import Session
from firmware_bridge.state_check import StateCheck
from rtalloc.rt.realtime import FixedRateLoop

#: How far below the start height the reference ends [m]: the loop presses on the ground.
PRESS_DEPTH = 1.0
#: Height above the start below which the reference descends at half the speed [m].
SLOW_HEIGHT = 0.6
#: Height above the start at which the touchdown begins [m], and its thrust ramp to zero [s].
TOUCHDOWN_HEIGHT, RAMP_TIME = 0.3, 3.0
#: On the ground this long without a break ends the descent [s].
SETTLE_TIME = 1.0
#: What :meth:`OwnDescent.fly` returns when the vehicle is down.
ON_GROUND, DISARMED = "on the ground", "disarmed"


class OwnDescent:
    """The own descent of one session (see the module docstring).

    Parameters
    ----------
    session : Session
    state : StateCheck
        Whether the state is usable.
    flight : Flight
        Its position loop and allocator fly the descent.
    on_ground : callable
        True while the vehicle is on the ground.
    """

    def __init__(
        self,
        session: Session,
        state: StateCheck,
        flight: Flight,
        on_ground: Callable[[], bool],
    ) -> None:
        self.session = session
        self.state = state
        self.flight = flight
        self.on_ground = on_ground
        self.result = ""

    def possible(self, need_speed: bool = True) -> str | None:
        """Why the daemon cannot fly the vehicle down itself (``need_speed``: and may not, by
        ``own_descent_speed``), or None if it can."""
        s = self.session
        cfg, v = s.config, s.vehicle
        if need_speed and cfg.own_descent_speed <= 0.0:
            return "own_descent_speed is 0"
        if not self.flight.steerable:
            return "the flight loop never started"
        if v.state.custom_mode not in s.flavor.offboard_modes:
            return f"the vehicle is in {s.flavor.mode_name(v.state.custom_mode or 0)}"
        return self.state.flight_problem()

    def fly(self) -> str:
        """Fly down until on the ground (:data:`ON_GROUND`), disarmed by the autopilot
        (:data:`DISARMED`) or stopped (the reason); returns it, also kept in ``result``."""
        s = self.session
        cfg, st = s.config, s.vehicle.state
        assert st.position is not None
        speed = cfg.own_descent_speed
        x0, y0, z0 = st.position
        start = self.flight.start_height
        floor = start - PRESS_DEPTH
        autopilot = self.flight.autopilot_control  # its own controller touches down
        touchdown: tuple[float, float] | None = None  # (since, thrust at its start [N])
        t0 = s.now()
        ref = [z0, t0]  # the reference height [m] and when it was [s]
        timeout = (max(z0 - floor, 0.0) + SLOW_HEIGHT) / speed + cfg.landing_timeout
        signals = s.signals
        settled_since = math.inf
        s.count("own_descents")
        s.event(
            f"own descent from {z0 - self.flight.start_height:.2f} m above the start at "
            f"{speed:g} m/s"
        )

        def tick(k: int, deadline: float) -> bool | None:
            nonlocal settled_since, touchdown
            s.poll()
            s.heartbeat()
            now = s.now()
            self.result = self._stop_reason(now - t0, timeout, signals)
            if self.result:
                return False
            if self.on_ground():
                settled_since = min(settled_since, now)
                if now - settled_since >= SETTLE_TIME:
                    self.result = ON_GROUND
                    return False
            else:
                settled_since = math.inf
            pos = st.position
            assert pos is not None
            if touchdown is None and not autopilot and pos[2] - start < TOUCHDOWN_HEIGHT:
                touchdown = (now, self.flight.last_thrust())
                s.event(f"own descent: touchdown at {pos[2] - start:.2f} m above the start")
            cap = math.inf
            if touchdown is not None:
                # Quadratic: gentle while the vehicle may still be in the air, zero at the end.
                cap = max(0.0, 1.0 - ((now - touchdown[0]) / RAMP_TIME) ** 2) * touchdown[1]
            # The reference's own descent: half speed in the last SLOW_HEIGHT, down to the floor.
            v = speed if ref[0] - start > SLOW_HEIGHT else 0.5 * speed
            ref[0] = max(ref[0] - v * (now - ref[1]), floor)
            ref[1] = now
            vz = -v if ref[0] > floor else 0.0
            self.flight.steer((x0, y0, ref[0], 0.0, 0.0, vz, 0.0, 0.0, 0.0), cap)
            return None

        FixedRateLoop(
            cfg.rate, tick, spin_threshold=100e-6, start_delay=0.0,
            realtime_priority=cfg.rt_priority, cpu=cfg.cpu,
        ).run(duration=timeout + 1.0)  # fmt: skip
        self.result = self.result or "time up"
        s.event(f"own descent ended: {self.result}")
        if self.result == ON_GROUND:
            s.stream = "idle"  # level at zero thrust keeps the offboard mode while disarming
        return self.result

    def hold(self) -> bool:
        """While LAND is asked for: hold the vehicle where it is with the flight's loop (the
        waits' setpoint stream), where the daemon can fly it (:meth:`possible`). Without
        setpoints PX4 leaves OFFBOARD after ``COM_OF_LOSS_T`` (PX4 SITL went to its Position
        mode failsafe while its LAND was refused), and then no own descent is possible.
        True if holding; :meth:`release` ends it."""
        s = self.session
        st = s.vehicle.state
        if self.possible(need_speed=False) is not None or st.position is None:
            return False
        x, y, z = st.position
        here = (x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

        def steer_here() -> None:
            if self.state.flight_problem() is None:
                self.flight.steer(here)
            else:  # blind: stop commanding, as without the hold
                s.stream = None

        s.stream = steer_here
        return True

    def release(self) -> None:
        """End the stream of :meth:`hold` or :meth:`fly` (LAND confirmed, the disarm
        confirmed or given up)."""
        self.session.stream = None

    def _stop_reason(self, elapsed: float, timeout: float, signals: int) -> str:
        s = self.session
        st = s.vehicle.state
        if not st.armed:
            return DISARMED
        if st.custom_mode not in s.flavor.offboard_modes:
            return f"the vehicle left the offboard mode ({s.flavor.mode_name(st.custom_mode or 0)})"
        if s.signals >= signals + 2:
            return "stopped by two more signals"
        if elapsed > timeout:
            return f"not on the ground after {timeout:.1f} s"
        return self.state.flight_problem() or ""

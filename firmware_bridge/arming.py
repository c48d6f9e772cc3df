"""From a set-up vehicle on the ground to one armed, in the offboard mode, with its motors
giving thrust. Each command until acknowledged *and* its effect shown in the heartbeat
(:class:`~firmware_bridge.vehicle.Commander`).

1. (service mode) wait for the planner's first setpoint: nothing arms before it has spoken;
2. **pre-stream** idle setpoints (PX4 needs them before OFFBOARD), the state usable throughout;
3. **arm** and switch to the offboard mode (ArduPilot: the mode first, since a vehicle left in
   LAND by an earlier flight refuses to arm);
4. **spool-up**: idle until the flavor's spool-up time has passed (ArduCopter keeps the motors
   stopped for 2 s after arming); the trajectory clock starts after it;
5. (position targets, ArduCopter) **take-off** by the autopilot to the trajectory's first
   height; the trajectory starts there.

Every step returns False when it refuses or fails, with the reason in the session's
``outcome``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from firmware_bridge.link import mavlink2
from firmware_bridge.session import SETPOINT_FRESH, Session
from firmware_bridge.state_check import StateCheck
from rtalloc.sim.trajectory import Trajectory

if TYPE_CHECKING:
    from firmware_bridge.flight import Flight

M = mavlink2


class Arming:
    """The stages between set-up and flight (see the module docstring)."""

    def __init__(self, session: Session, state: StateCheck) -> None:
        self.session = session
        self.state = state

    def in_offboard(self) -> bool:
        s = self.session
        return s.vehicle.state.custom_mode in s.flavor.offboard_modes

    def await_setpoints(self) -> bool:
        """Service mode: nothing arms before the planner has spoken. Wait (``setpoint_wait``,
        0: for ever, a stop ends it) for its first valid setpoint, keeping the state checks
        running so that the arming decision sees the state of the whole wait."""
        s = self.session
        if s.setpoint_link is None:
            return True
        cfg = s.config
        s.set_stage("waiting for setpoints")
        wait = cfg.setpoint_wait if cfg.setpoint_wait > 0 else math.inf

        def heard() -> bool:
            self.state.steady(0.0)
            return s.now() - s.setpoint_time < SETPOINT_FRESH

        if not s.wait_for(heard, wait, "the planner's first setpoint"):
            if not s.aborting():
                s.outcome = f"no setpoint from the planner in {cfg.setpoint_wait:g} s"
            return False
        s.event("planner heard: arming")
        return True

    def arm_and_switch(self) -> bool:
        s = self.session
        cfg, f = s.config, s.flavor
        st = s.vehicle.state
        s.set_stage("pre-stream")
        s.stream = "idle"
        prestream_start = s.now()
        if f.needs_prestream or cfg.prestream_time > 0:
            end = s.now() + cfg.prestream_time
            s.wait(
                lambda: not self.state.steady(0.0) or s.now() >= end,
                cfg.prestream_time + 1,
            )
        if s.aborting():
            return False
        steady = self.state.steady(0.0)
        since = self.state.ok_since  # set whenever steady
        if not steady or since is None or since > prestream_start:
            # The pre-stream loads the uplink: the state must have stayed usable throughout.
            s.outcome = f"refusing to arm: {self.state.trouble}"
            return False
        if f.mode_before_arm and not self._switch_to_offboard():
            return False
        s.set_stage("arming")
        s.setpoints.arm_sent = True
        arm = s.commander.command(
            "arm", M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), effect=lambda: st.armed
        )
        if not arm.ok:
            s.outcome = f"arming failed ({arm.describe()})"
            return False
        s.event("armed")
        if s.aborting():
            return False
        if not f.mode_before_arm and not self._switch_to_offboard():
            return False
        return not s.aborting()

    def _switch_to_offboard(self) -> bool:
        """The flavor's offboard mode (for position targets, its ``position_mode``), until
        acknowledged and shown in the heartbeat."""
        s = self.session
        f = s.flavor
        s.set_stage("mode switch")
        target = f.position_mode if s.config.control == "position" else f.offboard_mode
        mode = f.mode_name(target)
        switch = s.commander.command(
            f"mode {mode}",
            M.MAV_CMD_DO_SET_MODE,
            f.set_mode_params(target),
            effect=lambda: s.vehicle.state.custom_mode == target,
        )
        if not switch.ok:
            s.outcome = f"mode {mode} refused ({switch.describe()})"
            return False
        s.event(f"in {mode}")
        return not s.aborting()

    def spool_up(self) -> bool:
        """Idle on the ground until the motors give thrust (the flavor's spool-up time)."""
        s = self.session
        cfg, f = s.config, s.flavor
        wait = f.spool_up_time if cfg.spool_up_time is None else cfg.spool_up_time
        s.set_stage("spool-up")
        end = s.now() + wait
        s.wait(lambda: s.now() >= end or not self.in_offboard(), wait + 1.0)
        s.stream = None
        if not self.in_offboard() or not s.vehicle.state.armed:
            s.outcome = "vehicle left the offboard mode before take-off"
            return False
        return not s.aborting()

    def take_off(self, flight: Flight) -> bool:
        """Position targets on an autopilot that follows them only in the air (the flavor's
        ``position_takeoff``: ArduCopter): MAV_CMD_NAV_TAKEOFF to the height the trajectory
        reaches at the end of its first climb, until the vehicle is there (within
        :data:`TAKEOFF_REACHED`); the trajectory then starts at that time, relative to where
        the vehicle stood. Elsewhere nothing to do."""
        s = self.session
        traj = flight.trajectory
        if not (s.config.control == "position" and s.flavor.position_takeoff and traj):
            return True
        st = s.vehicle.state
        ground = st.position
        assert ground is not None
        t_top = climb_end(traj)
        height = traj.sample(t_top)[2] - traj.sample(0.0)[2]
        flight.ground, flight.trajectory_from = ground, t_top
        s.set_stage("take-off")
        nan = math.nan
        out = s.commander.command(
            "take-off", M.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, 0.0, 0.0, height), effect=None
        )
        if not out.ok:
            s.outcome = f"take-off refused ({out.describe()})"
            return False
        s.event(f"taking off to {height:.2f} m (the trajectory's height at {t_top:.2f} s)")

        def there() -> bool:
            pos = st.position
            up = pos is not None and pos[2] - ground[2] >= height - TAKEOFF_REACHED
            return up or not (self.in_offboard() and st.armed)

        if not s.wait(there, TAKEOFF_TIME + height / TAKEOFF_SPEED) or not there():
            s.outcome = "take-off not completed"
            return False
        if not (self.in_offboard() and st.armed):
            s.outcome = "vehicle left the offboard mode during take-off"
            return False
        return not s.aborting()


#: A take-off is done this close to its height [m]; it may take TAKEOFF_TIME plus the height at
#: TAKEOFF_SPEED (ArduCopter climbs at WPNAV_SPEED_UP, 2.5 m/s by default) [s, m/s].
TAKEOFF_REACHED, TAKEOFF_TIME, TAKEOFF_SPEED = 0.15, 10.0, 0.5


def climb_end(traj: Trajectory, step: float = 0.02) -> float:
    """The trajectory time at which its first climb ends: the reference rose, then stopped
    rising (the duration if it never does)."""
    rose = False
    t = 0.0
    while t < traj.duration:
        vz = traj.sample(t)[5]
        if vz > 1e-3:
            rose = True
        elif rose:
            return t
        t += step
    return traj.duration

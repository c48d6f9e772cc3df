"""Ending a flight safely, whatever ended it: the vehicle is left disarmed on the ground or
landing in the air, every command confirmed, and the result said in words
(``Securer.vehicle_state``). Then the parameters changed for the flight are put back, once
they no longer affect it."""

from __future__ import annotations

from collections.abc import Callable

from firmware_bridge.config import BridgeConfig
from firmware_bridge.descent import DISARMED, ON_GROUND, OwnDescent
from firmware_bridge.flavors import Flavor
from firmware_bridge.link import mavlink2
from firmware_bridge.vehicle import Commander, StateFilter

M = mavlink2

#: On the ground when no landed state is known: this close to the start height, this slow.
_GROUND_HEIGHT, _GROUND_SPEED = 0.15, 0.3
#: Sends of LAND and DISARM before giving up: more than any other command's, because a radio
#: that corrupts 1 % of its bytes loses about half of the command/ACK round trips (a 45-byte
#: COMMAND_LONG and its 22-byte ACK), and an unconfirmed LAND leaves the vehicle armed.
SECURE_ATTEMPTS = 10
#: Vehicle states that count as secured (the daemon's exit status 0, 1 or 3).
SECURED = (
    "landed and disarmed",
    LANDED_BY_DAEMON := "landed by the daemon (LAND refused) and disarmed",
    "disarmed on the ground",
    "disarmed",
    "never armed",
    "never connected",
)


class Securer:
    """Secures the vehicle at the end of the daemon's run.

    Parameters
    ----------
    vehicle, commander : StateFilter, Commander
        The daemon's view of the vehicle and its command channel.
    flavor : Flavor
    config : BridgeConfig
    wait : callable
        ``wait(predicate, timeout) -> bool`` (polls the link, keeps the heartbeat going).
    event : callable
        Receives one line per noteworthy thing.
    signals : callable
        The number of stop signals so far; two more during a wait for the disarm end the wait.
    """

    def __init__(
        self,
        vehicle: StateFilter,
        commander: Commander,
        flavor: Flavor,
        config: BridgeConfig,
        wait: Callable[[Callable[[], bool], float], bool],
        event: Callable[[str], None],
        signals: Callable[[], int],
    ) -> None:
        self.vehicle = vehicle
        self.commander = commander
        self.flavor = flavor
        self.config = config
        self.wait = wait
        self.event = event
        self.signals = signals
        self.start_height = 0.0
        self.vehicle_state = "never armed"
        #: Flies the vehicle down when the autopilot refuses LAND (None: no own descent).
        self.descent: OwnDescent | None = None

    def on_ground(self) -> bool:
        st = self.vehicle.state
        if st.landed_state is not None and st.landed_state != M.MAV_LANDED_STATE_UNDEFINED:
            return st.landed_state == M.MAV_LANDED_STATE_ON_GROUND
        if st.position is None:
            return False
        return (
            st.position[2] - self.start_height < _GROUND_HEIGHT
            and abs(st.velocity[2]) < _GROUND_SPEED
        )

    def secure(self, stop_reason: str | None, arm_sent: bool) -> str:
        """Secure the vehicle after a run stopped for ``stop_reason`` (None: the trajectory
        ran out); returns ``vehicle_state``."""
        v, cfg = self.vehicle, self.config
        st = v.state
        self.wait(lambda: False, 0.1)  # fresh state
        if stop_reason == "pilot took over":
            mode = self.flavor.mode_name(st.custom_mode or 0)
            return self._say(f"in the pilot's hands ({mode})")
        if not v.heard_within(cfg.heartbeat_timeout):
            self._secure_lost_vehicle()
            return self.vehicle_state
        if arm_sent:
            # An ARM may have taken effect after a stop cut its wait short: decide on a
            # heartbeat sent after the vehicle processed it.
            after = self.commander.last_processed.get(M.MAV_CMD_COMPONENT_ARM_DISARM, v.now())
            self.wait(lambda: st.heartbeat_time > after, cfg.confirm_timeout)
        if not st.armed:
            return self._say("disarmed" if arm_sent else "never armed")
        done = stop_reason is None
        if done and cfg.land_on_exit:
            # The usual hand-over, also on the ground: the autopilot's landing detector disarms.
            if not self._land() and self.on_ground():
                self._disarm_on_ground()
        elif self.on_ground():
            self._disarm_on_ground()
        elif not done:
            self._land()
        else:
            mode = self.flavor.mode_name(st.custom_mode or 0)
            self._say(f"armed in the air in {mode} (land_on_exit is off)")
        return self.vehicle_state

    def _say(self, state: str) -> str:
        self.vehicle_state = state
        return state

    def _disarm_on_ground(self, land_if_refused: bool = True) -> None:
        st = self.vehicle.state
        out = self.commander.command(
            "disarm",
            M.MAV_CMD_COMPONENT_ARM_DISARM,
            (0.0,),
            effect=lambda: not st.armed,
            attempts=max(self.config.command_attempts, SECURE_ATTEMPTS),
        )
        if out.ok:
            self._say("disarmed on the ground")
            return
        if land_if_refused:
            self.event(f"{out.describe()}: asking for LAND instead")
            self._land()

    def _land(self) -> bool:
        """LAND until the mode shows it, then wait for the disarm; False if not confirmed."""
        st, f = self.vehicle.state, self.flavor
        d = self.descent
        holding = d is not None and d.hold()
        try:
            out = self.commander.command(
                "land",
                M.MAV_CMD_NAV_LAND,
                (),
                effect=lambda: st.custom_mode == f.land_mode or not st.armed,
                attempts=max(self.config.command_attempts, SECURE_ATTEMPTS),
            )
        finally:
            if holding and d is not None:
                d.release()
        if not out.ok:
            if self._descend_instead(out.describe()):
                return True
            self._say(f"ARMED, LAND not confirmed ({out.describe()})")
            return False
        self.event("LAND confirmed")
        self._say("landing")
        if self._wait_or_two_signals(lambda: not st.armed, self.config.landing_timeout):
            self._say("landed and disarmed")
        return True

    def _descend_instead(self, refusal: str) -> bool:
        """LAND was not confirmed: the daemon's own descent (:mod:`firmware_bridge.descent`)
        where it can fly one, then DISARM; True once the vehicle is down and disarmed."""
        d = self.descent
        if d is None or not self.vehicle.state.armed or self.on_ground():
            return False
        why = d.possible()
        if why is not None:
            self.event(f"{refusal}; no own descent: {why}")
            return False
        self.event(f"{refusal}: the daemon flies the vehicle down itself")
        result = d.fly()
        try:
            if result == ON_GROUND:
                self._disarm_on_ground(land_if_refused=False)
            if not self.vehicle.state.armed and result in (ON_GROUND, DISARMED):
                self._say(LANDED_BY_DAEMON)
                return True
            return False
        finally:
            d.release()

    def _wait_or_two_signals(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait for ``predicate``; two more stop signals end the wait (returns predicate())."""
        base = self.signals()
        self.wait(lambda: predicate() or self.signals() >= base + 2, timeout)
        return predicate()

    def _secure_lost_vehicle(self) -> None:
        """No heartbeat: ask for LAND blind, and again (confirmed) if the vehicle comes back."""
        v = self.vehicle
        self.commander.send_command(M.MAV_CMD_NAV_LAND)
        self.event("vehicle silent: LAND sent unconfirmed; waiting for it to come back")
        if self._wait_or_two_signals(lambda: v.heard_within(1.5), self.config.connect_timeout):
            if v.state.armed:
                self._land()
            else:
                self._say("disarmed")
            return
        self._say("UNKNOWN: vehicle lost (LAND sent, not confirmed)")

    def restore(self, changed: dict[str, tuple[float, int]]) -> None:
        """Put back the parameters changed in setup, once they no longer affect the flight."""
        st = self.vehicle.state
        for name, (value, ptype) in changed.items():
            if st.armed and st.custom_mode in self.flavor.offboard_modes:
                self.event(f"{name} left at its flight value: the vehicle is still in offboard")
                continue
            if self.commander.set_param(name, value, ptype, self.config.param_attempts):
                self.event(f"{name} restored to {value:g}")
            else:
                self.event(f"{name} NOT restored to {value:g} (no confirmation)")

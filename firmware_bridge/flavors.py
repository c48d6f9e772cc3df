"""What differs between PX4 and ArduPilot Copter at the MAVLink level (see the project's
mavlink-notes): mode encoding, the offboard mode, the thrust semantics of SET_ATTITUDE_TARGET,
timeouts and parameter names."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3

# PX4 main modes (custom_mode = main << 16 | sub << 24).
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_OFFBOARD = 1, 2, 3, 4, 6
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND = 2, 3, 6

# ArduPilot Copter modes (custom_mode is the mode number).
APM_STABILIZE, APM_GUIDED, APM_LAND, APM_GUIDED_NOGPS = 0, 4, 9, 20

#: ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is raw thrust, not a climb rate.
GUID_OPTIONS_RAW_THRUST = 8


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavor:
    """One autopilot family's conventions."""

    name: str
    autopilot: int
    #: custom_mode values in which SET_ATTITUDE_TARGET is followed.
    offboard_modes: tuple[int, ...]
    #: custom_mode the bridge switches to.
    offboard_mode: int
    land_mode: int
    hold_mode: int
    initial_mode: int
    #: custom_mode of an automatic take-off, or None where take-off happens in ``hold_mode``.
    takeoff_mode: int | None
    #: Seconds without a target before the autopilot's own failsafe.
    target_timeout: float
    #: Parameter holding the hover throttle.
    hover_param: str
    #: Whether setpoints must be streaming before the offboard switch is accepted.
    needs_prestream: bool
    #: Parameter holding ``target_timeout`` (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT).
    timeout_param: str
    #: What the autopilot does when targets stop: True lands (PX4), False levels, keeps yaw
    #: and holds climb rate 0 in the offboard mode (ArduPilot).
    lands_on_target_loss: bool
    #: Bitmask parameter whose RAW_THRUST bit makes thrust raw; None: thrust is always raw.
    raw_thrust_param: str | None
    #: Seconds from arming until the motors give thrust: ArduCopter keeps them stopped for 2 s
    #: and then spools up (at flight level by 2.3 s, observed); PX4's COM_SPOOLUP_TIME is 1 s.
    spool_up_time: float
    #: Parameter enabling the autopilot's own angle boost of raw thrust (ArduCopter
    #: ATC_ANG_BOOST: thrust / cos(tilt)), which the bridge must undo; None: no such boost.
    angle_boost_param: str | None

    def known_modes(self) -> set[int]:
        """The custom modes this flavor's SITL peer implements."""
        modes = {self.offboard_mode, self.land_mode, self.hold_mode, self.initial_mode}
        modes.update(self.offboard_modes)
        if self.takeoff_mode is not None:
            modes.add(self.takeoff_mode)
        return modes

    def mode_name(self, custom_mode: int) -> str:
        names = _PX4_NAMES if self.name == "px4" else _APM_NAMES
        return names.get(custom_mode, f"mode {custom_mode:#x}")

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """p1..p3 of MAV_CMD_DO_SET_MODE (176) for ``custom_mode``."""
        base = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.name == "px4":
            return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        return base, float(custom_mode), 0.0

    def custom_mode_from_command(self, p2: float, p3: float) -> int:
        if self.name == "px4":
            return px4_custom_mode(int(p2), int(p3))
        return int(p2)


PX4 = Flavor(
    name="px4",
    autopilot=MAV_AUTOPILOT_PX4,
    offboard_modes=(px4_custom_mode(PX4_OFFBOARD),),
    offboard_mode=px4_custom_mode(PX4_OFFBOARD),
    land_mode=px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND),
    hold_mode=px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER),
    initial_mode=px4_custom_mode(PX4_POSCTL),
    takeoff_mode=px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF),
    target_timeout=1.0,  # COM_OF_LOSS_T
    hover_param="MPC_THR_HOVER",
    needs_prestream=True,
    timeout_param="COM_OF_LOSS_T",
    lands_on_target_loss=True,
    raw_thrust_param=None,
    spool_up_time=1.0,
    angle_boost_param=None,
)

ARDUPILOT = Flavor(
    name="ardupilot",
    autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    offboard_modes=(APM_GUIDED, APM_GUIDED_NOGPS),
    offboard_mode=APM_GUIDED_NOGPS,
    land_mode=APM_LAND,
    hold_mode=APM_GUIDED,
    initial_mode=APM_STABILIZE,
    takeoff_mode=None,  # ArduPilot takes off in GUIDED
    target_timeout=3.0,  # GUID_TIMEOUT
    hover_param="MOT_THST_HOVER",
    needs_prestream=False,
    timeout_param="GUID_TIMEOUT",
    lands_on_target_loss=False,
    raw_thrust_param="GUID_OPTIONS",
    spool_up_time=2.5,
    angle_boost_param="ATC_ANG_BOOST",
)

FLAVORS = {"px4": PX4, "ardupilot": ARDUPILOT}

_PX4_NAMES = {
    px4_custom_mode(PX4_MANUAL): "MANUAL",
    px4_custom_mode(PX4_ALTCTL): "ALTCTL",
    px4_custom_mode(PX4_POSCTL): "POSCTL",
    px4_custom_mode(PX4_OFFBOARD): "OFFBOARD",
    px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER): "AUTO.LOITER",
    px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND): "AUTO.LAND",
}
_APM_NAMES = {
    APM_STABILIZE: "STABILIZE",
    APM_GUIDED: "GUIDED",
    APM_LAND: "LAND",
    APM_GUIDED_NOGPS: "GUIDED_NOGPS",
}


def get_flavor(name: str) -> Flavor:
    try:
        return FLAVORS[name]
    except KeyError:
        raise ValueError(f"unknown flavor {name!r}; choose px4 or ardupilot") from None

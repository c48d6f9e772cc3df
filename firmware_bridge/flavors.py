"""What differs between PX4 and ArduPilot Copter at the MAVLink level (see the project's
mavlink-notes), one :class:`Flavor` subclass each: mode encoding (from pymavlink's own mode
maps), the offboard mode, the thrust semantics of SET_ATTITUDE_TARGET, timeouts, the parameter
table with each autopilot's ranges, its tilt and rate limits, its spool-up after arming and how
it notifies the user. The daemon and the SITL peer ask the flavor; neither compares names."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.framing import OutgoingExtra

M = mavlink2
REAL32, INT32 = M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT32

# PX4 main and sub modes (custom_mode = main << 16 | sub << 24), pymavlink's names.
PX4_MANUAL = mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL
PX4_ALTCTL = mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL
PX4_POSCTL = mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL
PX4_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
PX4_OFFBOARD = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
PX4_AUTO_TAKEOFF = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
PX4_AUTO_LOITER = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER
PX4_AUTO_LAND = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND

# ArduPilot Copter modes (custom_mode is the mode number), from pymavlink's ArduCopter map.
_ACM = {name: number for number, name in mavutil.mode_mapping_acm.items()}
APM_STABILIZE, APM_GUIDED = _ACM["STABILIZE"], _ACM["GUIDED"]
APM_LAND, APM_GUIDED_NOGPS = _ACM["LAND"], _ACM["GUIDED_NOGPS"]

#: ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is raw thrust, not a climb rate.
GUID_OPTIONS_RAW_THRUST = 8
#: ArduPilot's length of a TIMESYNC frame in its receive-time estimate, PAYLOAD_SIZE(chan,
#: TIMESYNC): the MAVLink 2 header and checksum (12 bytes) and the payload with its
#: extensions (18 bytes), whatever the frame's trimmed length.
TIMESYNC_NOMINAL_BYTES = 12 + 18
#: ArduPilot SITL's SERIAL0_BAUD default, the nominal baud of its TCP port.
SITL_SERIAL0_BAUD = 115_200
#: Fault injection, as the real SITLs' SIM_* parameters: 1 stops LOCAL_POSITION_NED on every link.
SIM_POS_BLOCK = "SIM_POS_BLOCK"
#: Fault injection (ArduPilot SITL's name): the motors give this share of the commanded thrust.
SIM_ENGINE_MUL = "SIM_ENGINE_MUL"
#: Fault injection (the peer's own): 1 answers LAND with TEMPORARILY_REJECTED, as PX4 SITL did
#: in flight with "No valid data from Baro/Compass".
SIM_LAND_REFUSE = "SIM_LAND_REFUSE"


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Param:
    """One autopilot parameter: value, MAVLink type and the autopilot's own range."""

    value: float
    ptype: int
    lo: float
    hi: float

    def with_value(self, value: float) -> Param:
        return Param(value, self.ptype, self.lo, self.hi)


#: Reads a parameter's current value by name.
ParamReader = Callable[[str], float]


@dataclass(frozen=True)
class Flavor:
    """One autopilot family's conventions (subclassed per family)."""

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
    #: Seconds from arming until the motors give thrust (the bridge waits this long).
    spool_up_time: float
    #: Parameter enabling the autopilot's own angle boost of raw thrust (ArduCopter
    #: ATC_ANG_BOOST: thrust / cos(tilt)), which the bridge must undo; None: no such boost.
    angle_boost_param: str | None
    #: Switch to the offboard mode before arming (ArduCopter: a vehicle left in LAND by an
    #: earlier flight refuses to arm, "Arm: LAND mode not armable"; GUIDED_NOGPS arms), or
    #: arm first (PX4).
    mode_before_arm: bool
    #: custom_modes in which arming is refused (the SITL peer models it).
    unarmable_modes: tuple[int, ...]
    #: ``control = "position"``: the mode that follows SET_POSITION_TARGET_LOCAL_NED (PX4
    #: OFFBOARD; ArduCopter GUIDED, where GUIDED_NOGPS follows attitude targets only), and
    #: whether the vehicle must take off by itself first (MAV_CMD_NAV_TAKEOFF: ArduCopter's
    #: GUIDED holds a landed vehicle on the ground whatever position it is sent).
    position_mode: int
    position_takeoff: bool
    #: SITL peer: leave one PARAM_REQUEST_READ in this many unanswered (0: answer all).
    unanswered_param_every: int
    #: SITL peer over ``tcpin``: hold received bytes this long and lose them on a disconnect.
    tcp_parse_delay: float | None
    #: How much earlier than the reply its TIMESYNC ``tc1`` may be [s]: ArduPilot dates it at
    #: the request's estimated arrival, the port's last read less the request's nominal
    #: length and every byte buffered after it at the port's nominal baud; PX4 at the reply.
    #: The daemon sends nothing right after a request (``Session._request_timesync``).
    timesync_early: float
    #: SITL peer: the nominal baud of that estimate (ArduPilot's SERIAL0_BAUD on SITL's TCP
    #: port, where bytes do not arrive at any baud), or None (PX4: the time of the reply).
    timesync_receive_baud: int | None

    def known_modes(self) -> set[int]:
        """The custom modes this flavor's SITL peer implements."""
        modes = {self.offboard_mode, self.land_mode, self.hold_mode, self.initial_mode}
        modes.update(self.offboard_modes)
        if self.takeoff_mode is not None:
            modes.add(self.takeoff_mode)
        return modes

    def mode_name(self, custom_mode: int) -> str:
        raise NotImplementedError

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """p1..p3 of MAV_CMD_DO_SET_MODE (176) for ``custom_mode``."""
        raise NotImplementedError

    def custom_mode_from_command(self, p2: float, p3: float) -> int:
        raise NotImplementedError

    def parameters(self, hover: float) -> dict[str, Param]:
        """The peer's parameter table with the ranges the autopilot documents."""
        raise NotImplementedError

    def tilt_limit(self, param: ParamReader) -> float:
        """Largest tilt of an attitude target [rad]."""
        raise NotImplementedError

    def rate_limits(self, param: ParamReader) -> tuple[float, float, float]:
        """Largest body rates of a rate target [rad/s]."""
        raise NotImplementedError

    def spool_factor(self, since_arming: float, param: ParamReader) -> float:
        """Share of the commanded thrust the motors give ``since_arming`` seconds after arming."""
        raise NotImplementedError

    def notify(
        self, mav: mavlink2.MAVLink, text: str, event_id: int, severity: int, seq: int, ms: int
    ) -> None:
        """Send one user notification the way this autopilot does."""
        raise NotImplementedError


def _ramp(t: float, stopped: float, ramp: float) -> float:
    if t < stopped:
        return 0.0
    return 1.0 if ramp <= 0.0 or t >= stopped + ramp else (t - stopped) / ramp


_PX4_NAMES = {px4_custom_mode(main, sub): name for name, (_, main, sub) in mavutil.px4_map.items()}
_PX4_NAMES.update({px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER): "AUTO.LOITER",
                   px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND): "AUTO.LAND",
                   px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF): "AUTO.TAKEOFF"})  # fmt: skip


@dataclass(frozen=True)
class PX4Flavor(Flavor):
    """PX4: OFFBOARD, normalised thrust, COM_OF_LOSS_T lands, EVENT notifications."""

    def mode_name(self, custom_mode: int) -> str:
        return _PX4_NAMES.get(custom_mode, f"mode {custom_mode:#x}")

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        base = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)

    def custom_mode_from_command(self, p2: float, p3: float) -> int:
        return px4_custom_mode(int(p2), int(p3))

    def parameters(self, hover: float) -> dict[str, Param]:
        return {
            "MPC_THR_HOVER": Param(hover, REAL32, 0.1, 0.8),
            "COM_OF_LOSS_T": Param(self.target_timeout, REAL32, 0.0, 60.0),
            "COM_DISARM_LAND": Param(2.0, REAL32, -1.0, 20.0),
            "COM_OBL_RC_ACT": Param(0.0, INT32, 0.0, 7.0),  # offboard loss, no RC: position
            "COM_SPOOLUP_TIME": Param(self.spool_up_time, REAL32, 0.0, 30.0),
            "MPC_TILTMAX_AIR": Param(45.0, REAL32, 20.0, 89.0),  # deg
            "MC_ROLLRATE_MAX": Param(220.0, REAL32, 0.0, 1800.0),  # deg/s
            "MC_PITCHRATE_MAX": Param(220.0, REAL32, 0.0, 1800.0),
            "MC_YAWRATE_MAX": Param(200.0, REAL32, 0.0, 1800.0),
            SIM_POS_BLOCK: Param(0.0, INT32, 0.0, 1.0),
            SIM_ENGINE_MUL: Param(1.0, REAL32, 0.0, 1.0),
            SIM_LAND_REFUSE: Param(0.0, INT32, 0.0, 1.0),
        }

    def tilt_limit(self, param: ParamReader) -> float:
        return math.radians(param("MPC_TILTMAX_AIR"))

    def rate_limits(self, param: ParamReader) -> tuple[float, float, float]:
        r, p, y = (param(n) for n in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX"))
        return math.radians(r), math.radians(p), math.radians(y)

    def spool_factor(self, since_arming: float, param: ParamReader) -> float:
        return _ramp(since_arming, 0.0, param("COM_SPOOLUP_TIME"))

    def notify(
        self, mav: mavlink2.MAVLink, text: str, event_id: int, severity: int, seq: int, ms: int
    ) -> None:
        # PX4's events interface: the id is what a ground station looks up in its metadata.
        mav.send(OutgoingExtra(410, id=event_id, event_time_boot_ms=ms, sequence=seq,
                               log_levels=(severity << 4) | severity))  # fmt: skip


@dataclass(frozen=True)
class ArduPilotFlavor(Flavor):
    """ArduPilot Copter: GUIDED_NOGPS, climb-rate or raw thrust, GUID_TIMEOUT holds,
    STATUSTEXT notifications."""

    def mode_name(self, custom_mode: int) -> str:
        return mavutil.mode_mapping_acm.get(custom_mode, f"mode {custom_mode:#x}")

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        return float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode), 0.0

    def custom_mode_from_command(self, p2: float, p3: float) -> int:
        return int(p2)

    def parameters(self, hover: float) -> dict[str, Param]:
        return {
            "GUID_OPTIONS": Param(0.0, INT32, 0.0, 65535.0),
            "GUID_TIMEOUT": Param(self.target_timeout, REAL32, 0.1, 5.0),
            "FRAME_CLASS": Param(1.0, INT32, 0.0, 15.0),  # 1: quad
            "MOT_THST_HOVER": Param(hover, REAL32, 0.125, 0.6875),
            "WPNAV_SPEED_UP": Param(250.0, REAL32, 10.0, 1000.0),  # cm/s
            "WPNAV_SPEED_DN": Param(150.0, REAL32, 10.0, 500.0),
            "DISARM_DELAY": Param(10.0, INT32, 0.0, 127.0),
            "ANGLE_MAX": Param(3000.0, INT32, 1000.0, 8000.0),  # cdeg
            "ATC_ANG_BOOST": Param(1.0, INT32, 0.0, 1.0),
            # ArduCopter's default 0 means "no limit"; the peer integrates rate targets and
            # needs one.
            "ATC_RATE_R_MAX": Param(360.0, REAL32, 0.0, 1080.0),  # deg/s
            "ATC_RATE_P_MAX": Param(360.0, REAL32, 0.0, 1080.0),
            "ATC_RATE_Y_MAX": Param(360.0, REAL32, 0.0, 1080.0),
            SIM_POS_BLOCK: Param(0.0, INT32, 0.0, 1.0),
            SIM_ENGINE_MUL: Param(1.0, REAL32, 0.0, 1.0),
            SIM_LAND_REFUSE: Param(0.0, INT32, 0.0, 1.0),
        }

    def tilt_limit(self, param: ParamReader) -> float:
        return math.radians(param("ANGLE_MAX") / 100.0)

    def rate_limits(self, param: ParamReader) -> tuple[float, float, float]:
        r, p, y = (
            param(n) or 1080.0 for n in ("ATC_RATE_R_MAX", "ATC_RATE_P_MAX", "ATC_RATE_Y_MAX")
        )
        return math.radians(r), math.radians(p), math.radians(y)

    def spool_factor(self, since_arming: float, param: ParamReader) -> float:
        return _ramp(since_arming, 2.0, 0.3)  # stopped 2 s, then 0.3 s (ArduCopter SITL)

    def notify(
        self, mav: mavlink2.MAVLink, text: str, event_id: int, severity: int, seq: int, ms: int
    ) -> None:
        mav.statustext_send(severity, text.encode()[:50])


PX4 = PX4Flavor(
    name="px4",
    autopilot=M.MAV_AUTOPILOT_PX4,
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
    spool_up_time=1.0,  # COM_SPOOLUP_TIME
    angle_boost_param=None,
    mode_before_arm=False,
    unarmable_modes=(),
    position_mode=px4_custom_mode(PX4_OFFBOARD),
    position_takeoff=False,
    unanswered_param_every=5,  # PX4 SITL left one request in five unanswered
    tcp_parse_delay=None,
    timesync_early=0.0,
    timesync_receive_baud=None,
)

ARDUPILOT = ArduPilotFlavor(
    name="ardupilot",
    autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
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
    spool_up_time=2.5,  # motors stopped 2 s after arming, at flight level by 2.3 s (observed)
    angle_boost_param="ATC_ANG_BOOST",
    mode_before_arm=True,
    unarmable_modes=(APM_LAND,),
    position_mode=APM_GUIDED,
    position_takeoff=True,
    unanswered_param_every=0,
    tcp_parse_delay=0.02,  # ArduCopter SITL drops unparsed bytes when the client disconnects
    # receive_time_constraint_us(PAYLOAD_SIZE(TIMESYNC)): 30 bytes at SERIAL0_BAUD 115,200
    # (measured on ArduCopter SITL over TCP: 150 bytes sent after a request moved it 13 ms)
    timesync_early=TIMESYNC_NOMINAL_BYTES * 10 / SITL_SERIAL0_BAUD,
    timesync_receive_baud=SITL_SERIAL0_BAUD,
)

FLAVORS: dict[str, Flavor] = {"px4": PX4, "ardupilot": ARDUPILOT}


def get_flavor(name: str) -> Flavor:
    try:
        return FLAVORS[name]
    except KeyError:
        raise ValueError(f"unknown flavor {name!r}; choose px4 or ardupilot") from None

"""The bridge daemon's options, validated (type and range) before anything connects.

Each field of :class:`BridgeConfig` carries its range or choices
(:func:`rtalloc.core.options.option`, the mechanism the campaign specs use too);
:func:`validate` checks every field against its annotated type and range and names the key in the
error, so a TOML value of the wrong type (``rate = "50"``) or out of range (``hover_fraction = 5``)
fails at start-up with one line, never after arming.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.transports.serial import MAX_BAUD, MIN_BAUD
from rtalloc.core.options import OptionError, check_dataclass, check_keys, option
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp_settings import YAW_RETURN_WEIGHT, Engine

#: Table II's U1 maximum (20 N) as a multiple of the paper vehicle's hover thrust.
PAPER_THRUST_RATIO = 20.0 / (QuadParams().mass * QuadParams().g)


#: Table II's roll and pitch bound [deg].
TABLE_II_TILT_DEG = 14.0

#: The allocators the daemon can fly: the SQP and the two baselines of rtalloc.sim.methods.
BRIDGE_ALLOCATORS = ("sqp", "tilt-limited", "analytic-saturated")


@dataclass
class BridgeConfig:
    """Options of :class:`~firmware_bridge.daemon.BridgeDaemon` (a TOML ``--config`` file, in a
    ``[bridge]`` table or at top level, sets any of them). Ranges are inclusive.

    Thrust is sent normalised by the vehicle's hover throttle, so the bridge never needs the
    vehicle's mass: U1 is bounded relative to the hover thrust ``m g``
    (``thrust_max_ratio``), and never above the thrust that normalises to 1.
    """

    rate: float = option(50.0, 1.0, 1000.0, doc="setpoint (outer loop) rate [Hz]")
    baud: int | None = option(
        None, MIN_BAUD, MAX_BAUD, doc="serial speed of a device link [bit/s]; unset: 115200"
    )
    link_capacity: float | None = option(
        None,
        1.0,
        1e9,
        doc="bytes/s the link carries each way, where it is slower than its port (a radio's "
        "air rate); a serial line carries baud / 10; unset on UDP/TCP: no budget",
    )
    link_window: float = option(
        2.0,
        0.5,
        600.0,
        doc="where the link's capacity is known, how long what the vehicle sends and the share "
        "of its frames lost are measured before flying [s]; while frames are lost it goes on "
        "up to 10 s (or this) for the runs they come in. Errors in bursts seconds apart need "
        "a window longer than their spacing to show",
    )
    udp_kernel_filter: bool = option(
        True,
        doc="udpin: once the vehicle is heard, connect the socket to it so the kernel drops "
        "every other sender's datagrams (a flood from elsewhere costs nothing)",
    )
    link_margin: float = option(
        0.8, 0.1, 1.0, doc="share of the link's capacity the budget may plan to use"
    )
    min_state_rate: float = option(
        10.0, 1.0, 1000.0, doc="slowest position/attitude stream the loop flies on [Hz]"
    )
    max_state_age: float = option(
        0.25,
        0.01,
        10.0,
        doc="oldest position/attitude (since the vehicle measured it) the loop flies on [s]",
    )
    allow_unsynced_clock: bool = option(
        False,
        doc="fly on state ages that are only lower bounds when the vehicle does not answer "
        "TIMESYNC (a router that drops it); unset: refuse to arm without its answers, and fail "
        "safe when they stop for 10 s in flight (a queue on the downlink would go unseen)",
    )
    state_wait: float = option(
        5.0, 0.0, 600.0, doc="before arming, wait this long for state young and frequent enough [s]"
    )
    system_id: int = option(1, 1, 255, doc="this end's MAVLink system id")
    component_id: int = option(
        mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER, 1, 255, doc="this end's MAVLink component id"
    )
    mass: float = option(
        QuadParams().mass, 0.01, 1000.0, doc="vehicle mass [kg] (scales U1 in the logs only)"
    )
    hover_fraction: float | None = option(
        None,
        0.05,
        0.95,
        doc="hover throttle to assume when the vehicle's hover parameter cannot be read; "
        "unset: refuse to fly without it",
    )
    thrust_max_ratio: float = option(
        PAPER_THRUST_RATIO, 1.05, 10.0, doc="U1 upper bound as a multiple of the hover thrust"
    )
    tilt_max: float = option(
        TABLE_II_TILT_DEG,
        1.0,
        60.0,
        doc="roll and pitch bound of the references [deg] (Table II: 14); the rate limits "
        "stay Table II's",
    )
    yaw_mode: str = option(
        "hold",
        choices=("hold", "free"),
        doc="'hold': yaw fixed at the heading at take-off; 'free': yaw allocated within "
        "Table II's +-7 deg around that heading",
    )
    allocator: str = option(
        "sqp",
        choices=BRIDGE_ALLOCATORS,
        doc="'sqp' (the paper's allocator), or a baseline with yaw held: 'tilt-limited' "
        "(PX4-style tilt limit) or 'analytic-saturated' (closed form clipped per axis)",
    )
    control: str = option(
        "attitude",
        choices=("attitude", "position"),
        doc="'attitude': rtalloc's position loop and allocation, SET_ATTITUDE_TARGET; "
        "'position', for comparison: the trajectory as position, velocity and acceleration "
        "targets (SET_POSITION_TARGET_LOCAL_NED) to the autopilot's own position controller "
        "(ArduCopter first takes off to the path's first height by itself)",
    )
    engine: str = option(
        "auto",
        choices=[e.value for e in Engine],
        doc="SQP engine: 'auto' (native when available), 'native' or 'python'",
    )
    yaw_preference: float = option(
        YAW_RETURN_WEIGHT,
        0.0,
        1e3,
        doc="with yaw_mode 'free': pull toward the take-off heading (0: the paper's problem)",
    )
    rate_smoothing: float = option(0.0, 0.0, 1e3, doc="weight on reference changes (0: none)")
    state_timeout: float = option(0.5, 0.05, 10.0, doc="position/attitude age that fails safe [s]")
    heartbeat_timeout: float = option(3.0, 1.5, 60.0, doc="heartbeat silence that fails safe [s]")
    failsafe_level_time: float = option(1.0, 0.0, 10.0, doc="level hover before LAND [s]")
    prestream_time: float = option(1.2, 0.0, 10.0, doc="setpoints streamed before the switch [s]")
    connect_timeout: float = option(60.0, 0.1, 3600.0, doc="wait for heartbeat and position [s]")
    land_on_exit: bool = option(True, doc="ask for LAND at the end of the trajectory")
    allocation_fraction: float = option(0.5, 0.01, 0.9, doc="share of the period for the SQP")
    ack_timeout: float = option(1.0, 0.05, 10.0, doc="wait for one COMMAND_ACK [s]")
    confirm_timeout: float = option(
        2.5, 1.1, 30.0, doc="wait for a command's effect in the 1 Hz heartbeat [s]"
    )
    command_attempts: int = option(3, 1, 20, doc="sends of a command before giving up")
    param_attempts: int = option(5, 1, 50, doc="requests of a parameter before giving up")
    spool_up_time: float | None = option(
        None, 0.0, 30.0, doc="wait after arming before the trajectory starts [s]; unset: flavor's"
    )
    liftoff_timeout: float = option(
        6.0, 0.5, 120.0, doc="trajectory time by which the vehicle must have lifted off [s]"
    )
    max_position_error: float = option(
        1.5, 0.05, 1000.0, doc="tracking error that, held for tracking_error_time, fails safe [m]"
    )
    tracking_error_time: float = option(1.0, 0.0, 60.0, doc="see max_position_error [s]")
    landing_timeout: float = option(30.0, 0.0, 600.0, doc="wait for disarm after LAND [s]")
    own_descent_speed: float = option(
        0.5, 0.0, 3.0, doc="the daemon's own descent when LAND is refused [m/s]; 0: none"
    )
    max_distance: float = option(1.0e4, 1.0, 1.0e6, doc="plausible |position| [m]")
    max_speed: float = option(50.0, 1.0, 1000.0, doc="plausible speed [m/s]")
    log_chunk_period: float = option(1.0, 0.05, 60.0, doc="flight log written every [s]")
    rt_priority: int | None = option(
        None, 1, 99, doc="SCHED_FIFO priority of the flight loop (warns if refused); unset: none"
    )
    cpu: int | None = option(None, 0, 4095, doc="pin the flight loop to this CPU; unset: any")
    lock_memory: bool = option(False, doc="lock the daemon's memory (mlockall; warns if refused)")
    setpoint_wait: float = option(
        0.0,
        0.0,
        1e6,
        doc="service mode: wait this long for the planner's first setpoints before arming "
        "[s]; 0: for ever (the vehicle is never armed before a planner speaks)",
    )

    def __post_init__(self) -> None:
        validate(self)
        if self.allocator != "sqp" and self.yaw_mode != "hold":
            raise OptionError(
                f"bridge option allocator: {self.allocator!r} holds the yaw; "
                "it needs yaw_mode 'hold'"
            )

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> BridgeConfig:
        """Options from a TOML file (top level or a ``[bridge]`` table) and overrides."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from None
        table = data.get("bridge", data)
        if not isinstance(table, dict):
            raise ValueError(f"{path}: [bridge] must be a table")
        check_keys(f"{path}: bridge option", table, [f.name for f in fields(cls)])
        table = dict(table)
        table.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**table)


def validate(cfg: Any) -> None:
    """Check every option (type, finiteness, range or choices); ValueError
    (:class:`~rtalloc.core.options.OptionError`) naming the first bad key."""
    check_dataclass(cfg, "bridge option")

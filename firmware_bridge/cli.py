"""``firmware-bridge``: the SITL-style peer (``sitl``) and the bridge daemon (``run``)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from firmware_bridge.config import BRIDGE_ALLOCATORS
from firmware_bridge.transports.serial import MAX_BAUD, MIN_BAUD
from rtalloc import __version__
from rtalloc.cli_args import DURATION, TIME_CONSTANT, number, parse_args, run_command
from rtalloc.core.sqp_settings import Engine

CONNECTIONS = """connection strings (pymavlink/MAVProxy syntax):
  udpin:HOST:PORT    listen for UDP datagrams on HOST:PORT; reply to every sender of valid MAVLink
  udpout:HOST:PORT   send UDP to HOST:PORT and receive the replies
  tcp:HOST:PORT      connect to a TCP server (e.g. ArduPilot SITL: tcp:127.0.0.1:5760)
  tcpin:HOST:PORT    accept one TCP client
  /dev/ttyUSB0       a serial device at --baud (default 115200); ArduPilot's telemetry ports
                     default to 57600, PX4's TELEM2 is usually 921600

flavors:
  px4        PX4 conventions: OFFBOARD mode (custom_mode 0x60000), normalised thrust,
             setpoints pre-streamed before the switch, COM_OF_LOSS_T 1 s
  ardupilot  ArduPilot Copter: GUIDED_NOGPS (20) / GUIDED (4), raw thrust via GUID_OPTIONS bit 3
             (climb-rate thrust otherwise), GUID_TIMEOUT 3 s
"""


def under_journald() -> bool:
    """stderr goes to the systemd journal (systemd sets JOURNAL_STREAM to its device:inode)."""
    stream = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError):
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


#: Python logging levels as syslog priorities.
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                    logging.CRITICAL: 2}  # fmt: skip


class JournalFormatter(logging.Formatter):
    """One line per record with its syslog priority as a ``<N>`` prefix (systemd reads it as
    the entry's priority) and no time stamp (the journal adds its own)."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record).replace("\n", " | ")
        return f"<{_SYSLOG_PRIORITY.get(record.levelno, 6)}>{record.name}: {text}"


#: A serial speed [bit/s]: a whole number that a UART can run at.
BAUD = number(MIN_BAUD, MAX_BAUD, integer=True)


def _key(path: str | None) -> bytes | None:
    from firmware_bridge.link import load_signing_key

    return None if path is None else load_signing_key(path)


def _sitl(args: argparse.Namespace) -> int:
    from firmware_bridge.flavors import get_flavor
    from firmware_bridge.sitl import SitlConfig, SitlPeer
    from firmware_bridge.sitl.clock import ClockModel
    from rtalloc.sim.disturbances import INTENSITY_W20, Disturbances, DrydenTurbulence

    turbulence = None
    if args.turbulence != "none":
        turbulence = DrydenTurbulence(
            INTENSITY_W20[args.turbulence], 5.0, max(1.0, math.hypot(*args.wind[:2]))
        )
    dist = Disturbances(
        wind_mean=tuple(args.wind), turbulence=turbulence, drag_linear=args.drag[0],
        drag_quadratic=args.drag[1], seed=args.seed,
    )  # fmt: skip
    cfg = SitlConfig(
        rate=args.rate,
        baud=None if args.baud is None else int(args.baud),
        signing_key=_key(args.signing_key),
        motor_time_constant=args.motor_lag,
        spool_up=not args.no_spool_up,
        disturbances=dist if dist.has_wind or args.drag != [0.0, 0.0] else None,
        engine=args.engine,
        missing_params=tuple(args.without_param),
        vehicle_clock=ClockModel(
            args.clock_rate,
            tuple(map(tuple, args.clock_step)),
            tuple(map(tuple, args.clock_stall)),
        ),
        answer_timesync=not args.no_timesync,
        state_latency=args.state_latency,
        traffic=args.traffic,
    )
    peer = SitlPeer(args.connect, get_flavor(args.flavor), cfg)
    bound = ", ".join(link.bound_url for link in peer.links)
    print(f"SITL peer ({args.flavor}) on {bound}; Ctrl-C stops", flush=True)
    peer.run(duration=args.duration)
    print(json.dumps({"counters": peer.counters(), "targets": peer.targets_received}), flush=True)
    return 0


def _run(args: argparse.Namespace) -> int:
    from firmware_bridge.daemon import BridgeConfig, BridgeDaemon
    from firmware_bridge.flavors import get_flavor
    from rtalloc.sim.trajectory import (
        ScaledTrajectory,
        Trajectory,
        load_waypoints,
        paper_trajectory,
    )

    # Everything is checked before anything connects: a bad option never fails after arming.
    overrides = {
        "rate": args.rate,
        "baud": None if args.baud is None else int(args.baud),
        "link_capacity": args.link_capacity,
        "link_window": args.link_window,
        "hover_fraction": args.hover_fraction,
        "engine": args.engine,
        "allocator": args.allocator,
        "control": args.control,
        "rt_priority": args.rt_priority,
        "cpu": args.cpu,
        "lock_memory": args.lock_memory or None,
    }
    cfg = (
        BridgeConfig.from_toml(args.config, **overrides)
        if args.config
        else BridgeConfig(**{k: v for k, v in overrides.items() if v is not None})
    )
    traj: Trajectory | None = None
    if args.setpoints is None or args.trajectory != "paper":
        traj = paper_trajectory() if args.trajectory == "paper" else load_waypoints(args.trajectory)
    if traj is not None and args.time_scale != 1.0:
        traj = ScaledTrajectory(traj, args.time_scale, 1.0 / args.time_scale**2)
    out = Path(args.log_dir) if args.log_dir else None
    daemon = BridgeDaemon(
        args.connect,
        get_flavor(args.flavor),
        traj,
        cfg,
        setpoints_url=args.setpoints,
        signing_key=_key(args.signing_key),
        log_dir=out,
    )
    code = daemon.run(duration=args.duration)
    stats = daemon.flight.loop_stats.summary() if daemon.flight.loop_stats else {}
    print(
        f"outcome: {daemon.outcome}; vehicle: {daemon.vehicle_state}; setpoints sent "
        f"{daemon.counts['setpoints_sent']}, unsafe {daemon.counts['unsafe_setpoints']}; "
        f"link {dict(daemon.link.counters)}"
    )
    gap, stage = daemon.max_setpoint_gap
    if stage:
        print(f"longest setpoint gap while armed: {1e3 * gap:.0f} ms (in {stage})")
    if stats:
        lat, comp = stats["lateness_us"], stats["compute_us"]
        print(
            f"loop: {stats['steps']} steps, missed {stats['missed']}; lateness p99 "
            f"{lat['p99']:.0f} us, compute p99 {comp['p99']:.0f} us"
        )
    if out:
        print(f"logs in {out}/ (bridge.tlog, bridge.npz, bridge.json)")
    return code


def _check(args: argparse.Namespace) -> int:
    from firmware_bridge.config import BridgeConfig
    from firmware_bridge.flavors import get_flavor
    from firmware_bridge.preflight import Preflight, format_report

    overrides = {
        "rate": args.rate,
        "baud": None if args.baud is None else int(args.baud),
        "link_capacity": args.link_capacity,
        "link_window": args.link_window,
        "hover_fraction": args.hover_fraction,
    }
    cfg = (
        BridgeConfig.from_toml(args.config, **overrides)
        if args.config
        else BridgeConfig(**{k: v for k, v in overrides.items() if v is not None})
    )
    flavor = None if args.flavor is None else get_flavor(args.flavor)
    check = Preflight(args.connect, flavor, cfg, args.timeout, args.apply, _key(args.signing_key))
    report = check.run()
    print(json.dumps(report.to_json(), indent=2) if args.json else format_report(report))
    return 0 if report.would_fly else 1


def _add_link_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", required=True, metavar="URL", help="the vehicle link")
    p.add_argument(
        "--baud", type=BAUD, default=None, help="serial speed of a device link (default 115200)"
    )
    p.add_argument(
        "--link-capacity",
        type=number(1.0, 1e9),
        default=None,
        metavar="BYTES_PER_S",
        help="what the link carries each way when it is slower than its port (a telemetry "
        "radio's air rate); a serial line carries baud/10",
    )
    p.add_argument(
        "--link-window",
        type=number(0.5, 600.0),
        default=None,
        metavar="SECONDS",
        help="how long the link is measured before the verdict where its capacity is known "
        "(default 2 s, up to 10 s while frames are lost); errors that come in bursts seconds "
        "apart need longer than their spacing to show",
    )
    p.add_argument("--config", default=None, help="TOML file with [bridge] options")
    p.add_argument(
        "--rate", type=number(1.0, 1000.0), default=None, help="setpoint rate [Hz] (default 50)"
    )
    p.add_argument(
        "--hover-fraction",
        type=number(0.05, 0.95),
        default=None,
        help="hover throttle to ASSUME if the vehicle's hover parameter cannot be read "
        "(default: refuse to fly without it)",
    )
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="firmware-bridge",
        description="Fly a MAVLink vehicle with rtalloc (run), check one before flying (check), "
        "or simulate one (sitl).",
        epilog=CONNECTIONS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "sitl",
        help="a simulated autopilot around rtalloc's plant",
        description="Run the internal 6-DOF plant in real time behind MAVLink, as a PX4- or "
        "ArduPilot-flavoured autopilot (sysid 1, compid 1) that MAVSDK, MAVProxy and the bridge "
        "can arm, switch to offboard/guided and fly with SET_ATTITUDE_TARGET.",
        epilog=CONNECTIONS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="URL",
        help="a link (repeat for several, like an autopilot's GCS and companion ports)",
    )
    s.add_argument("--flavor", choices=["px4", "ardupilot"], default="px4")
    s.add_argument("--baud", type=BAUD, default=None, help="speed of serial --connect devices")
    s.add_argument("--rate", type=number(10.0, 2000.0), default=250.0, help="inner loop rate [Hz]")
    s.add_argument("--motor-lag", type=TIME_CONSTANT, default=0.0, help="motor time constant [s]")
    s.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file")
    s.add_argument("--duration", type=DURATION, default=None, help="stop after this long [s]")
    s.add_argument(
        "--wind", type=number(-50.0, 50.0), nargs=3, default=[0.0, 0.0, 0.0],
        metavar=("VX", "VY", "VZ"), help="mean wind [m/s], world frame z up (default calm)",
    )  # fmt: skip
    s.add_argument(
        "--turbulence", choices=["none", "light", "moderate", "severe"], default="none",
        help="Dryden turbulence intensity (MIL-F-8785C)",
    )  # fmt: skip
    s.add_argument(
        "--drag", type=number(0.0, 10.0), nargs=2, default=[0.0, 0.0], metavar=("C1", "C2"),
        help="drag F = -(C1 + C2 |v|) v [N s/m, N s^2/m^2] (default none)",
    )  # fmt: skip
    s.add_argument("--seed", type=number(0, 2**31 - 1, integer=True), default=0,
                   help="seed of the turbulence")  # fmt: skip
    s.add_argument(
        "--without-param",
        action="append",
        default=[],
        metavar="NAME",
        help="a parameter this autopilot lacks (unanswered when read; repeat for several)",
    )
    s.add_argument(
        "--no-spool-up",
        action="store_true",
        help="motors respond at once after arming (default: the flavor's spool-up delay)",
    )
    s.add_argument(
        "--engine",
        choices=[e.value for e in Engine],
        default=Engine.AUTO.value,
        help="the plant in C (native), in Python, or auto (native where installed)",
    )
    s.add_argument(
        "--clock-rate", type=number(0.5, 2.0), default=1.0,
        help="vehicle seconds per host second of time_boot_ms and TIMESYNC (PX4 SIH ran 0.988)",
    )  # fmt: skip
    s.add_argument(
        "--clock-step", type=number(-1e6, 1e6), nargs=2, action="append", default=[],
        metavar=("T", "SECONDS"), help="the vehicle's clock steps by SECONDS at T s (repeatable)",
    )  # fmt: skip
    s.add_argument(
        "--clock-stall", type=number(0.0, 1e6), nargs=2, action="append", default=[],
        metavar=("T", "SECONDS"),
        help="the vehicle stands still (clock, links) for SECONDS at T s, as a lockstep "
        "simulation under load (repeatable)",
    )  # fmt: skip
    s.add_argument("--no-timesync", action="store_true", help="leave TIMESYNC requests unanswered")
    s.add_argument(
        "--traffic", choices=["peer", "px4"], default="peer",
        help="what it streams: its own streams, or PX4's onboard link (about 24 kB/s)",
    )  # fmt: skip
    s.add_argument(
        "--state-latency", type=number(0.0, 1.0), default=0.0, metavar="SECONDS",
        help="the estimator's latency: the state streamed is this old, and stamped so",
    )  # fmt: skip
    s.set_defaults(func=_sitl)
    r = sub.add_parser(
        "run",
        help="the bridge daemon: fly a trajectory with SET_ATTITUDE_TARGET",
        description="Connect, set up, arm, switch to offboard/guided and fly a trajectory "
        "relative to the start position: position PID, SQP allocation under Table II, "
        "SET_ATTITUDE_TARGET at --rate. Failsafes on stale state, lost heartbeat and lost "
        "tracking; SIGINT/SIGTERM at any stage leave the vehicle disarmed on the ground or "
        "landing in the air. Exit status: 0 flown and secured, 1 setup failed, 3 flight "
        "aborted, 4 vehicle not confirmed secured.",
        epilog=CONNECTIONS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_link_options(r)
    r.add_argument("--flavor", choices=["px4", "ardupilot"], default="px4")
    r.add_argument("--trajectory", default="paper", help="'paper' or a TOML/CSV waypoint file")
    r.add_argument(
        "--time-scale",
        type=number(0.0, 100.0, lo_open=True),
        default=1.0,
        help="fly the trajectory this many times faster, scaled down by its square "
        "(same accelerations)",
    )
    r.add_argument(
        "--engine",
        choices=[e.value for e in Engine],
        default=None,
        help="SQP engine (default auto: native when available)",
    )
    r.add_argument(
        "--allocator",
        choices=BRIDGE_ALLOCATORS,
        default=None,
        help="the SQP (default) or a baseline with yaw held: tilt-limited (PX4-style), "
        "analytic-saturated",
    )
    r.add_argument(
        "--control",
        choices=("attitude", "position"),
        default=None,
        help="attitude (default): rtalloc's position loop and allocation; position, for "
        "comparison: the trajectory as position, velocity and acceleration targets to the "
        "autopilot's own position controller",
    )
    r.add_argument(
        "--setpoints",
        default=None,
        metavar="URL",
        help="service mode: acceleration setpoints (SET_POSITION_TARGET_LOCAL_NED) "
        "from an upstream planner on this link",
    )
    r.add_argument(
        "--rt-priority", type=number(1, 99, integer=True), default=None,
        help="SCHED_FIFO priority of the flight loop (warns and carries on if refused)",
    )  # fmt: skip
    r.add_argument(
        "--cpu", type=number(0, 4095, integer=True), default=None,
        help="pin the daemon to this CPU",
    )  # fmt: skip
    r.add_argument(
        "--lock-memory", action="store_true",
        help="lock the daemon's memory (mlockall; warns and carries on if refused)",
    )  # fmt: skip
    r.add_argument("--log-dir", default=None, help="folder for bridge.tlog/.npz/.json")
    r.add_argument("--duration", type=DURATION, default=None, help="flight time limit [s]")
    r.set_defaults(func=_run)
    c = sub.add_parser(
        "check",
        help="preflight: what run would do with this vehicle and link (never arms)",
        description="Connect, identify the autopilot, read the parameters the flight depends "
        "on, measure the link (what the vehicle sends, frame loss, TIMESYNC round trip, "
        "RADIO_STATUS) and the state streams, and print what run would do: flavor, mode, "
        "thrust convention, stream rates, and every reason it would refuse. Never arms, never "
        "changes a mode; sets a parameter only with --apply (the one run sets: ArduPilot's "
        "GUID_OPTIONS raw-thrust bit). Exit status: 0 run would fly, 1 it would not (or no "
        "vehicle), 2 bad input.",
        epilog=CONNECTIONS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_link_options(c)
    c.add_argument(
        "--flavor", choices=["px4", "ardupilot"], default=None,
        help="default: from the vehicle's HEARTBEAT",
    )  # fmt: skip
    c.add_argument(
        "--timeout", type=number(0.5, 600.0), default=10.0,
        help="wait this long for the vehicle, and again for a position [s]",
    )  # fmt: skip
    c.add_argument("--json", action="store_true", help="the report as JSON")
    c.add_argument(
        "--apply", action="store_true", help="set the parameter run would set (left set)"
    )
    c.set_defaults(func=_check)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(build_parser(), argv)
    if isinstance(args, int):
        return args
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JournalFormatter() if under_journald() else logging.Formatter(
        "%(asctime)s %(name)s: %(message)s"))  # fmt: skip
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, handlers=[handler])
    logging.captureWarnings(True)  # a refused real-time request is one logged line too
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())

"""The bridge daemon (``firmware-bridge run``): fly a MAVLink vehicle with SET_ATTITUDE_TARGET.

Sequence: send its own HEARTBEAT (onboard computer, compid 191) at 1 Hz, wait for the vehicle's
heartbeat, request LOCAL_POSITION_NED and ATTITUDE_QUATERNION at the loop rate
(SET_MESSAGE_INTERVAL), read the hover throttle parameter (PX4 ``MPC_THR_HOVER``, ArduPilot
``MOT_THST_HOVER``), on ArduPilot set GUID_OPTIONS bit 3 (raw thrust), wait for a position,
pre-stream setpoints for ``prestream_time`` (PX4 needs them before OFFBOARD), arm, switch to the
offboard mode and verify it in the heartbeat, then fly the trajectory relative to the start
position in a :class:`~rtalloc.realtime.FixedRateLoop`: position PID (eq 21), SQP allocation
under Table II, SET_ATTITUDE_TARGET (type_mask 7: attitude and thrust, a unit quaternion and a
thrust in [0, 1]). At the end it asks the autopilot to LAND.

Safety:

* no LOCAL_POSITION_NED (or ATTITUDE_QUATERNION) for ``state_timeout``: failsafe -- stream a
  level attitude at hover thrust for ``failsafe_level_time``, then ask for LAND and stop;
* vehicle heartbeat lost for ``heartbeat_timeout``: failsafe as above, keep listening; if the
  heartbeat comes back the LAND request is repeated (the trajectory is not resumed);
* the vehicle leaves the offboard mode or disarms (pilot takes over): stop commanding at once;
* a setpoint that is not finite or out of range is never sent: the level-hover output is sent
  instead and counted (``unsafe_setpoints``);
* SIGINT/SIGTERM: stop streaming, ask for LAND (``land_on_exit``), flush the logs, exit 0.

Logs: a ``.tlog`` of everything sent and received, and ``<name>.npz`` with the arrays of
``rtalloc simulate`` (``controls`` holds U1 and NaN for the torques the autopilot computes).

Service mode: with ``setpoints_url``, SET_POSITION_TARGET_LOCAL_NED messages with only the
acceleration fields enabled (type_mask 0xC3F, or 0x3F with yaw fields set) replace the
built-in position loop; their NED accelerations are allocated directly.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import time
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge import frames
from firmware_bridge.flavors import GUID_OPTIONS_RAW_THRUST, Flavor
from firmware_bridge.link import MavLink, mavlink2
from rtalloc.bounds import AllocationBounds
from rtalloc.control import ControllerConfig, PositionController, default_position_gains
from rtalloc.params import QuadParams
from rtalloc.realtime import FixedRateLoop, LoopStats
from rtalloc.scenarios import save_log
from rtalloc.simulation import LogRecorder
from rtalloc.sqp import SQPAllocator, SQPSettings
from rtalloc.trajectory import Trajectory

log = logging.getLogger(__name__)
M = mavlink2

#: Accelerations only: position (1|2|4) and velocity (8|16|32) ignored, acceleration used.
ACCEL_ONLY_MASK = 0x3F
#: Everything but the acceleration bits (64|128|256) and FORCE (512) may be set (yaw fields).
_ACCEL_FIELDS = 0x1C0 | 0x200
MAV_COMP_ID_ONBOARD_COMPUTER = 191


@dataclass
class BridgeConfig:
    """Options of :class:`BridgeDaemon` (a TOML ``--config`` file sets any of them).

    Attributes
    ----------
    rate : float
        Setpoint (outer loop) rate [Hz].
    system_id, component_id : int
        This end's MAVLink ids.
    mass : float
        Vehicle mass [kg] for the U1 bounds of Table II (the thrust sent is normalised by the
        hover throttle, so the mass cancels there).
    hover_fraction : float
        Hover throttle used when the vehicle has no hover parameter.
    state_timeout, heartbeat_timeout : float
        Failsafe triggers [s].
    failsafe_level_time : float
        Level hover streamed before asking for LAND [s].
    prestream_time : float
        Setpoints streamed before the offboard switch [s].
    connect_timeout : float
        How long to wait for the vehicle's heartbeat and a first position [s].
    land_on_exit : bool
        Ask for LAND when stopped by a signal or at the end of the trajectory.
    allocation_fraction : float
        Share of the period given to the SQP as its deadline.
    """

    rate: float = 50.0
    system_id: int = 1
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    mass: float = QuadParams().mass
    hover_fraction: float = 0.5
    state_timeout: float = 0.5
    heartbeat_timeout: float = 3.0
    failsafe_level_time: float = 1.0
    prestream_time: float = 1.2
    connect_timeout: float = 60.0
    land_on_exit: bool = True
    allocation_fraction: float = 0.5

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> BridgeConfig:
        data = tomllib.loads(Path(path).read_text())
        data = data.get("bridge", data)
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown bridge options in {path}: {sorted(unknown)}")
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**data)


@dataclass
class VehicleState:
    """The newest state received, in the paper's frame (NWU / FLU)."""

    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_time: float = -math.inf
    attitude_time: float = -math.inf
    heartbeat_time: float = -math.inf
    custom_mode: int | None = None
    armed: bool = False
    position_boot_ms: int = -1
    attitude_boot_ms: int = -1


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
        Where ``bridge.tlog``, ``bridge.npz`` and ``bridge.json`` go.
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
        if not cfg.rate > 0.0:
            raise ValueError(f"rate must be > 0, got {cfg.rate!r}")
        self.flavor = flavor
        self.trajectory = trajectory
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        tlog = self.log_dir / "bridge.tlog" if self.log_dir is not None else None
        self.link = MavLink(
            url, cfg.system_id, cfg.component_id, signing_key=signing_key, tlog=tlog
        )
        self.setpoint_link = (
            MavLink(setpoints_url, cfg.system_id, cfg.component_id, signing_key=signing_key)
            if setpoints_url
            else None
        )
        self.params = QuadParams(mass=cfg.mass)
        self.period = 1.0 / cfg.rate
        self.bounds = AllocationBounds.paper().rescaled(self.period)
        self.allocator = SQPAllocator(
            self.params, self.bounds, settings=SQPSettings.realtime(), on_invalid="hold"
        )
        self.position_controller = PositionController(default_position_gains(), self.period)
        self.state = VehicleState()
        self.vehicle: tuple[int, int] | None = None
        self.hover_fraction = cfg.hover_fraction
        self.params_seen: dict[str, float] = {}
        self.acks: dict[int, int] = {}
        self.counts: dict[str, int] = {"setpoints_sent": 0, "unsafe_setpoints": 0}
        self.setpoint_accel: tuple[float, float, float] | None = None
        self.setpoint_time = -math.inf
        self.events: list[tuple[float, str]] = []
        self._last_hb_sent = -math.inf
        self._stop_reason: str | None = None
        self.t0 = time.monotonic()
        self.recorder: LogRecorder | None = None
        self.loop_stats: LoopStats | None = None
        self.outcome = "not started"

    # -- plumbing -------------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, text: str) -> None:
        log.info(text)
        self.events.append((round(self.now(), 3), text))

    def _time_boot_ms(self) -> int:
        return int(self.now() * 1000) & 0xFFFFFFFF

    def heartbeat(self, force: bool = False) -> None:
        now = self.now()
        if force or now - self._last_hb_sent >= 1.0:
            self.link.mav.heartbeat_send(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
            self._last_hb_sent = now

    def poll(self) -> None:
        """Receive and digest everything waiting on the links."""
        for msg in self.link.poll():
            try:
                self._digest(msg)
            except (ValueError, TypeError, OverflowError, ArithmeticError):
                self.counts["bad_content"] = self.counts.get("bad_content", 0) + 1
        if self.setpoint_link is not None:
            for msg in self.setpoint_link.poll():
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self._digest_setpoint(msg)

    def _from_vehicle(self, msg: Any) -> bool:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        return self.vehicle is None or src == self.vehicle

    def _digest(self, msg: Any) -> None:
        t = msg.get_type()
        now = self.now()
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != 1 or msg.type == M.MAV_TYPE_GCS:
                return  # autopilots speak from compid 1
            if self.vehicle is None:
                self.vehicle = (msg.get_srcSystem(), msg.get_srcComponent())
                self.event(f"vehicle heartbeat from system {self.vehicle[0]}")
            if not self._from_vehicle(msg):
                return
            self.state.heartbeat_time = now
            self.state.custom_mode = int(msg.custom_mode)
            self.state.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            return
        if not self._from_vehicle(msg) or self.vehicle is None:
            return
        if t == "LOCAL_POSITION_NED":
            if msg.time_boot_ms < self.state.position_boot_ms:
                self.counts["stale_state"] = self.counts.get("stale_state", 0) + 1
                return
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(v) for v in vals):
                self.counts["bad_state"] = self.counts.get("bad_state", 0) + 1
                return
            self.state.position = frames.ned_to_world(msg.x, msg.y, msg.z)
            self.state.velocity = frames.ned_to_world(msg.vx, msg.vy, msg.vz)
            self.state.position_time = now
            self.state.position_boot_ms = msg.time_boot_ms
        elif t == "ATTITUDE_QUATERNION":
            if msg.time_boot_ms < self.state.attitude_boot_ms:
                self.counts["stale_state"] = self.counts.get("stale_state", 0) + 1
                return
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
            try:
                self.state.attitude = frames.world_euler_from_ned_quaternion(q)
            except ValueError:
                self.counts["bad_state"] = self.counts.get("bad_state", 0) + 1
                return
            self.state.body_rates = (msg.rollspeed, -msg.pitchspeed, -msg.yawspeed)
            self.state.attitude_time = now
            self.state.attitude_boot_ms = msg.time_boot_ms
        elif t == "PARAM_VALUE":
            name = str(msg.param_id).rstrip("\x00")
            self.params_seen[name] = float(msg.param_value)
        elif t == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)

    def _digest_setpoint(self, msg: Any) -> None:
        mask = int(msg.type_mask)
        vals = (msg.afx, msg.afy, msg.afz)
        if (mask & ACCEL_ONLY_MASK) != ACCEL_ONLY_MASK or mask & _ACCEL_FIELDS:
            self.counts["rejected_setpoints"] = self.counts.get("rejected_setpoints", 0) + 1
            return
        if not all(math.isfinite(v) and abs(v) < 50.0 for v in vals):
            self.counts["rejected_setpoints"] = self.counts.get("rejected_setpoints", 0) + 1
            return
        self.setpoint_accel = frames.ned_to_world(*vals)
        self.setpoint_time = self.now()

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        ts, tc = self.vehicle or (1, 1)
        self.acks.pop(cmd, None)
        self.link.mav.command_long_send(ts, tc, cmd, 0, *p)

    def wait_for(self, predicate: Any, timeout: float, what: str, stream: bool = False) -> bool:
        """Poll (and keep heartbeating, optionally streaming a level setpoint) until
        ``predicate()`` or ``timeout``."""
        end = self.now() + timeout
        said = False
        while self.now() < end:
            self.poll()
            self.heartbeat()
            if predicate():
                return True
            if self._stop_reason:
                return False
            if not said:
                self.event(f"waiting for {what}")
                said = True
            if stream:
                self.send_level(idle=not self.state.armed)
            time.sleep(self.period if stream else 0.01)
        return predicate()

    def command_until_ack(self, cmd: int, *params: float, timeout: float = 3.0) -> int | None:
        for _ in range(3):
            self.command(cmd, *params)
            if self.wait_for(lambda: cmd in self.acks, timeout / 3, f"ACK of command {cmd}"):
                return self.acks[cmd]
        return None

    # -- setpoints ------------------------------------------------------------------------------
    def thrust_of(self, u1: float) -> float:
        """Normalised thrust for U1 [N] (the hover throttle maps to m g)."""
        model = frames.ThrustModel(self.params.hover_thrust, self.hover_fraction)
        return model.to_normalised(u1)

    def send_attitude(self, phi: float, theta: float, psi: float, u1: float) -> bool:
        """SET_ATTITUDE_TARGET for paper-frame references; refuses (and sends level hover
        instead) anything not finite or out of range. Returns True if sent as asked."""
        q = frames.attitude_quaternion_ned(phi, theta, psi)
        thrust = self.thrust_of(u1)
        n = math.sqrt(sum(v * v for v in q))
        lim = math.pi / 2
        ok = (
            all(math.isfinite(v) for v in (*q, thrust, phi, theta, psi, u1))
            and abs(n - 1.0) < 1e-6
            and abs(phi) < lim
            and abs(theta) < lim
            and 0.0 <= thrust <= 1.0
        )
        if not ok:
            self.counts["unsafe_setpoints"] += 1
            q = frames.attitude_quaternion_ned(0.0, 0.0, self.state.attitude[2])
            thrust = self.hover_fraction
        ts, tc = self.vehicle or (1, 1)
        self.link.mav.set_attitude_target_send(
            self._time_boot_ms(), ts, tc, 7, list(q), 0.0, 0.0, 0.0, thrust
        )
        self.counts["setpoints_sent"] += 1
        return ok

    def send_level(self, idle: bool = False) -> None:
        """Level attitude at the current yaw: hover thrust, or zero thrust when ``idle``."""
        u1 = 0.0 if idle else self.params.hover_thrust
        self.send_attitude(0.0, 0.0, self.state.attitude[2], u1)

    # -- the sequence ---------------------------------------------------------------------------
    def connect(self) -> bool:
        cfg, f = self.config, self.flavor
        if not self.wait_for(
            lambda: self.vehicle is not None, cfg.connect_timeout, "vehicle heartbeat"
        ):
            self.outcome = "no vehicle heartbeat"
            return False
        interval_us = 1e6 / cfg.rate
        for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
        self.request_param(f.hover_param)
        raw = f.raw_thrust_param
        if raw is not None:
            self.request_param(raw)
        self.wait_for(lambda: f.hover_param in self.params_seen, 2.0, f"parameter {f.hover_param}")
        hover = self.params_seen.get(f.hover_param)
        if hover is not None and 0.05 < hover < 0.95:
            self.hover_fraction = hover
            self.event(f"hover throttle {hover:.3f} from {f.hover_param}")
        else:
            self.event(f"no usable {f.hover_param}; assuming hover throttle {self.hover_fraction}")
        if raw is not None:
            # ArduPilot: SET_ATTITUDE_TARGET thrust is a climb rate unless this bit is set.
            self.wait_for(lambda: raw in self.params_seen, 2.0, raw)
            opts = int(self.params_seen.get(raw, 0)) | GUID_OPTIONS_RAW_THRUST
            self.set_param(raw, float(opts), M.MAV_PARAM_TYPE_INT32)
            if not self.wait_for(
                lambda: int(self.params_seen.get(raw, 0)) & GUID_OPTIONS_RAW_THRUST,
                3.0,
                f"{raw} raw thrust",
            ):
                self.outcome = f"could not set {raw}"
                return False
        if not self.wait_for(self.state_fresh, cfg.connect_timeout, "a valid position"):
            self.outcome = "no position"
            return False
        return True

    def request_param(self, name: str) -> None:
        ts, tc = self.vehicle or (1, 1)
        self.link.mav.param_request_read_send(ts, tc, name.encode(), -1)

    def set_param(self, name: str, value: float, ptype: int) -> None:
        ts, tc = self.vehicle or (1, 1)
        self.params_seen.pop(name, None)
        self.link.mav.param_set_send(ts, tc, name.encode(), value, ptype)

    def state_fresh(self) -> bool:
        now, timeout = self.now(), self.config.state_timeout
        return (
            self.state.position is not None
            and now - self.state.position_time <= timeout
            and now - self.state.attitude_time <= timeout
        )

    def in_offboard(self) -> bool:
        return self.state.custom_mode in self.flavor.offboard_modes

    def arm_and_switch(self) -> bool:
        cfg, f = self.config, self.flavor
        if f.needs_prestream or cfg.prestream_time > 0:
            end = self.now() + cfg.prestream_time
            self.wait_for(
                lambda: self.now() >= end, cfg.prestream_time + 1, "pre-stream", stream=True
            )
        if self.command_until_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) != M.MAV_RESULT_ACCEPTED:
            self.outcome = "arming refused"
            return False
        if not self.wait_for(lambda: self.state.armed, 3.0, "armed in heartbeat", stream=True):
            self.outcome = "not armed"
            return False
        self.event("armed")
        p1, p2, p3 = f.set_mode_params(f.offboard_mode)
        for _ in range(3):
            self.send_level(idle=True)
            self.command(M.MAV_CMD_DO_SET_MODE, p1, p2, p3)
            if self.wait_for(
                self.in_offboard, 1.0, f"mode {f.mode_name(f.offboard_mode)}", stream=True
            ):
                self.event(f"in {f.mode_name(f.offboard_mode)}")
                return True
        self.outcome = f"mode {f.mode_name(f.offboard_mode)} refused"
        return False

    def land(self) -> None:
        self.command(M.MAV_CMD_NAV_LAND)
        self.event("LAND requested")

    # -- the flight loop ------------------------------------------------------------------------
    def fly(self, duration: float | None = None) -> LoopStats:
        """The fixed-rate loop; returns its statistics."""
        assert self.state.position is not None
        start = self.state.position
        T = (
            duration
            if duration is not None
            else (self.trajectory.duration if self.trajectory else math.inf)
        )
        n_rows = int(min(T, 3600.0) * self.config.rate) + 10
        self.recorder = rec = LogRecorder(n_rows)
        zeta = np.array([0.0, 0.0, self.state.attitude[2], self.params.hover_thrust])
        zeta = np.clip(zeta, self.bounds.lower, self.bounds.upper)
        zeta_prev = [zeta]
        saturated = [False]  # the last allocation could not realise tau: anti-windup (eq 21)
        sat_tol = ControllerConfig().saturation_tolerance
        failsafe: dict[str, float] = {}
        t_start = self.now()
        budget = self.config.allocation_fraction * self.period
        ref0 = self.trajectory.sample(0.0) if self.trajectory else (0.0,) * 9

        def step(k: int, deadline: float) -> bool | None:
            self.poll()
            self.heartbeat()
            now = self.now()
            st = self.state
            if self._stop_reason:
                return False
            if "since" not in failsafe:
                if now - st.heartbeat_time > self.config.heartbeat_timeout:
                    self.event("vehicle heartbeat lost: failsafe")
                    failsafe["since"] = now
                elif not self.in_offboard() or not st.armed:
                    self._stop_reason = "pilot took over" if st.armed else "vehicle disarmed"
                    self.event(f"{self._stop_reason}: stop commanding")
                    return False
                elif not self.state_fresh():
                    self.event("state stale or missing: failsafe")
                    failsafe["since"] = now
            if "since" in failsafe:
                # Level hover first, then hand over to the autopilot's LAND and stop.
                if now - failsafe["since"] < self.config.failsafe_level_time:
                    self.send_level()
                    return None
                if "land" not in failsafe:
                    self.land()
                    failsafe["land"] = now
                self._stop_reason = "failsafe"
                return False
            t = now - t_start
            if t > T:
                return False
            if self.trajectory is not None and self.setpoint_link is None:
                r = self.trajectory.sample(t)
                ref = (
                    start[0] + r[0] - ref0[0],
                    start[1] + r[1] - ref0[1],
                    start[2] + r[2] - ref0[2],
                    *r[3:],
                )
                assert st.position is not None
                tau = self.position_controller.update(ref, st.position, st.velocity, saturated[0])
            else:
                fresh = now - self.setpoint_time < 0.5 and self.setpoint_accel is not None
                tau = self.setpoint_accel if fresh else (0.0, 0.0, 0.0)
                ref = (*(st.position or (math.nan,) * 3), math.nan, math.nan, math.nan, *tau)
            result = self.allocator.allocate(
                tau, zeta_prev[0], deadline=self.allocator.clock() + budget
            )
            z = result.zeta.tolist()
            self.send_attitude(z[0], z[1], z[2], z[3])
            zeta_prev[0] = result.zeta
            saturated[0] = result.residual > sat_tol
            state = (*(st.position or (math.nan,) * 3), *st.velocity, *st.attitude, *st.body_rates)
            rec.record_values(t, state, ref, tau, result, (z[3], math.nan, math.nan, math.nan))
            return None

        stats = FixedRateLoop(self.config.rate, step, spin_threshold=100e-6).run(duration=T)
        self.loop_stats = stats
        return stats

    def request_stop(self, *_: object) -> None:
        self._stop_reason = "signal"

    def run(self, duration: float | None = None) -> int:
        """The whole sequence; returns the exit code (0 also after a failsafe or a signal)."""
        old = {}
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                old[s] = signal.getsignal(s)
                signal.signal(s, self.request_stop)
        except ValueError:
            old = {}
        code = 0
        try:
            if not self.connect():
                self.event(f"giving up: {self.outcome}")
                code = 1 if not self._stop_reason else 0
                return code
            if not self.arm_and_switch():
                self.event(f"giving up: {self.outcome}")
                code = 1 if not self._stop_reason else 0
                return code
            self.event("flying")
            self.fly(duration)
            reason = self._stop_reason or "trajectory done"
            if reason == "failsafe" and self.now() - self.state.heartbeat_time > 1.5:
                # Reconnect: when the vehicle is heard again, repeat the LAND request.
                if self.wait_for(
                    lambda: self.now() - self.state.heartbeat_time < 1.5,
                    self.config.connect_timeout,
                    "the vehicle to come back",
                ):
                    self.land()
            self.outcome = reason
            self.event(f"flight ended: {reason}")
            if reason in ("trajectory done", "signal") and self.config.land_on_exit:
                self.land()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.write_logs()
            self.link.close()
            if self.setpoint_link is not None:
                self.setpoint_link.close()
        return code

    def write_logs(self) -> None:
        if self.log_dir is None:
            return
        if self.recorder is not None:
            save_log(self.recorder.log("bridge"), self.log_dir / "bridge.npz")
        summary = {
            "outcome": self.outcome,
            "flavor": self.flavor.name,
            "hover_fraction": self.hover_fraction,
            "config": asdict(self.config),
            "counts": self.counts,
            "link": dict(self.link.counters),
            "loop": self.loop_stats.summary() if self.loop_stats else None,
            "events": self.events,
        }
        (self.log_dir / "bridge.json").write_text(json.dumps(summary, indent=2) + "\n")

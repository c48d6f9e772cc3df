"""The SITL peer: links, message dispatch, commands, modes and arming, and the inner loop.

Its parts: :mod:`.parameters` (the parameter server), :mod:`.telemetry` (streams and message
builders), :mod:`.targets` (SET_ATTITUDE_TARGET input) and :mod:`.hold` (the autopilot's own
modes).
"""

from __future__ import annotations

import logging
import math
import signal
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

from firmware_bridge import frames
from firmware_bridge.flavors import (
    GUID_OPTIONS_RAW_THRUST,
    SIM_ENGINE_MUL,
    SIM_LAND_REFUSE,
    SIM_POS_BLOCK,
    TIMESYNC_NOMINAL_BYTES,
    Flavor,
)
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.sitl.clock import ClockModel
from firmware_bridge.sitl.hold import PositionHold, climb_rate_thrust
from firmware_bridge.sitl.parameters import ParameterServer
from firmware_bridge.sitl.targets import AttitudeTargetInput
from firmware_bridge.sitl.telemetry import TelemetryScheduler, send_message
from firmware_bridge.sitl.traffic import MIXES
from rtalloc.core.params import QuadParams
from rtalloc.core.sqp_settings import Engine
from rtalloc.rt.realtime import FixedRateLoop
from rtalloc.sim.control import AttitudeController, default_attitude_gains
from rtalloc.sim.disturbances import Disturbances
from rtalloc.sim.native_loop import NativePlant, make_plant
from rtalloc.sim.plant import PlantConfig, QuadrotorPlant

log = logging.getLogger(__name__)

M = mavlink2
ACCEPTED = M.MAV_RESULT_ACCEPTED
DENIED = M.MAV_RESULT_DENIED
FAILED = M.MAV_RESULT_FAILED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED


@dataclass
class SitlConfig:
    """Options of :class:`SitlPeer`.

    Attributes
    ----------
    rate : float
        Inner loop rate [Hz] (attitude PID and telemetry scheduling); the plant runs at 1 kHz.
    baud : int, optional
        Speed of serial links (default 115200).
    params : QuadParams
        The simulated vehicle.
    system_id, component_id : int
        MAVLink ids (1/1: what MAVSDK expects of an autopilot).
    signing_key : bytes, optional
        MAVLink 2 signing on every link.
    motor_time_constant : float
        Plant motor lag [s].
    spool_up : bool
        Model the motors' start after arming (ArduCopter: stopped for 2 s, then 0.3 s of ramp;
        PX4: a ramp over COM_SPOOLUP_TIME).
    unanswered_param_every : int, optional
        Leave one PARAM_REQUEST_READ in this many unanswered, starting with the first (PX4 SITL
        was seen to; default 5 for PX4, 0 = off for ArduPilot).
    initial_yaw : float
        Heading of the vehicle at boot [rad, paper frame].
    tcp_parse_delay : float, optional
        On a ``tcpin`` link, bytes wait this long before they are parsed, and bytes still
        waiting when the client disconnects are lost (ArduPilot SITL; default 20 ms for
        ArduPilot, None = off for PX4).
    vehicle_clock : ClockModel
        The clock of ``time_boot_ms`` and of TIMESYNC answers against the host's (a rate, steps,
        stalls during which the peer neither reads nor sends: :mod:`firmware_bridge.sitl.clock`).
    answer_timesync : bool
        Answer TIMESYNC requests (an autopilot or a router that does not: False).
    state_latency : float
        The estimator's latency [s]: the state streamed (position, velocity, attitude) is
        the plant's of this long ago, stamped (``time_boot_ms``) with its own time, as an
        estimator's output is (0: the state of the moment it is sent).
    traffic : str
        What the peer streams: ``"peer"``, its own streams (about 2.5 kB/s); ``"px4"``, PX4
        v1.15's onboard link, message by message (about 24 kB/s in 27 kinds, most of which the
        daemon does not read: :mod:`firmware_bridge.sitl.traffic`).
    missing_params : tuple of str
        Parameters this autopilot does not show (an older firmware, a different frame): absent
        from PARAM_REQUEST_LIST, unanswered when read or set; the simulation keeps using them.
    disturbances : Disturbances, optional
        Wind (mean, Dryden turbulence, gusts; time from boot), drag and a plant vehicle that
        differs from ``params`` (:mod:`rtalloc.sim.disturbances`); sensor models are not
        applied (the peer reports its true state, as an ideal estimator would).
    """

    rate: float = 250.0
    baud: int | None = None
    params: QuadParams = field(default_factory=QuadParams)
    system_id: int = 1
    component_id: int = 1
    signing_key: bytes | None = None
    motor_time_constant: float = 0.0
    spool_up: bool = True
    initial_yaw: float = 0.0
    unanswered_param_every: int | None = None
    tcp_parse_delay: float | None = -1.0  # -1: the flavor's default
    disturbances: Disturbances | None = None
    engine: str = Engine.AUTO.value
    missing_params: tuple[str, ...] = ()
    vehicle_clock: ClockModel = field(default_factory=ClockModel)
    answer_timesync: bool = True
    state_latency: float = 0.0
    traffic: str = "peer"

    def resolved(self, flavor: Flavor) -> SitlConfig:
        """The flavor's defaults where a field was left at its marker; ValueError for a
        traffic mix or an estimator latency that does not exist."""
        if self.traffic not in MIXES:
            raise ValueError(f"traffic {self.traffic!r}: one of {sorted(MIXES)}")
        if not 0.0 <= self.state_latency <= 1.0:
            raise ValueError(f"state_latency {self.state_latency!r} s: 0 to 1 s")
        every = self.unanswered_param_every
        if every is None:
            every = flavor.unanswered_param_every
        delay = self.tcp_parse_delay
        if delay is not None and delay < 0:
            delay = flavor.tcp_parse_delay
        return replace(self, unanswered_param_every=every, tcp_parse_delay=delay)


#: Event ids the PX4-flavoured peer sends (its own: PX4's ids live in PX4's event metadata).
_EVENT_ARMED, _EVENT_DISARMED, _EVENT_FAILSAFE, _EVENT_LANDED = 0x1000, 0x1001, 0x1002, 0x1003
_EVENT_ARM_REFUSED = 0x1004


class SitlPeer:
    """The simulated autopilot (see :mod:`firmware_bridge.sitl`)."""

    def __init__(
        self,
        urls: Sequence[str],
        flavor: Flavor,
        config: SitlConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not urls:
            raise ValueError("the SITL peer needs at least one --connect URL")
        self.config = cfg = (config or SitlConfig()).resolved(flavor)
        self.flavor = flavor
        self.params = cfg.params
        self.links = [
            MavLink(u, cfg.system_id, cfg.component_id, cfg.baud, cfg.signing_key, link_id=i)
            for i, u in enumerate(urls)
        ]
        for link in self.links:
            if link.tcp is not None and link.tcp.listen:
                link.tcp.parse_delay = cfg.tcp_parse_delay
        self.period = 1.0 / cfg.rate
        physics_dt = self.period / max(1, round(self.period / 1e-3))
        dist = cfg.disturbances
        plant_params = (
            self.params if dist is None or dist.plant_params is None else dist.plant_params
        )
        plant_cfg = PlantConfig(
            physics_dt=physics_dt,
            motor_time_constant=cfg.motor_time_constant,
            drag_linear=0.0 if dist is None else dist.drag_linear,
            drag_quadratic=0.0 if dist is None else dist.drag_quadratic,
        )
        # The plant in C where the native extension is installed (engine "auto"), or Python.
        self.plant: QuadrotorPlant | NativePlant = make_plant(plant_params, plant_cfg, cfg.engine)
        self._wind = None if dist is None else dist.wind_field(self.period)
        self._tick = 0
        self._n_phys = round(self.period / physics_dt)
        #: (time, state) after each inner-loop step, as long as the estimator's latency asks.
        self._history: deque[tuple[float, list[float]]] = deque()
        self._bytes_after = 0  # of the read being handled, after the current message
        if cfg.initial_yaw:
            x0 = [0.0] * 12
            x0[8] = cfg.initial_yaw
            self.plant.reset(x0)
        hover_fraction = self.params.hover_thrust / self.params.max_thrust
        self.parameters = ParameterServer(
            flavor.parameters(hover_fraction),
            cfg.unanswered_param_every or 0,
            hidden=frozenset(cfg.missing_params),
        )
        self.telemetry = TelemetryScheduler(self.links, self.period, MIXES[cfg.traffic])
        self.attitude = AttitudeController(default_attitude_gains(), self.params, self.period)
        self.hold = PositionHold(self.params, self.period)
        self.targets = AttitudeTargetInput()
        self.armed = False
        self.custom_mode = flavor.initial_mode
        self.clock = clock
        self.t_boot = clock()
        self.notifications_sent = 0
        self._event_seq = 0
        self.armed_time = -math.inf
        self._ground_since: float | None = None
        #: What the inner loop flies this period (streamed as ATTITUDE_TARGET).
        self.reference: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.reference_thrust = 0.0
        self._stop = False

    # -- state ----------------------------------------------------------------------------------
    def now(self) -> float:
        """Seconds since boot on the peer's clock (wall time; injectable for tests)."""
        return self.clock() - self.t_boot

    def vehicle_time(self) -> float:
        """The vehicle's own clock [s] (:attr:`SitlConfig.vehicle_clock` of :meth:`now`)."""
        return self.config.vehicle_clock.vehicle(self.now())

    def time_boot_ms(self) -> int:
        return int(self.vehicle_time() * 1000) & 0xFFFFFFFF

    def estimate(self) -> tuple[int, list[float]]:
        """The state the estimator reports and its ``time_boot_ms``: the plant's of
        :attr:`SitlConfig.state_latency` ago (the newest at least that old)."""
        latency = self.config.state_latency
        if latency <= 0.0 or not self._history:
            return self.time_boot_ms(), self.plant.state_values()
        cut, h = self.now() - latency, self._history
        while len(h) > 1 and h[1][0] <= cut:
            h.popleft()
        t, x = h[0]
        return int(self.config.vehicle_clock.vehicle(t) * 1000) & 0xFFFFFFFF, x

    def param(self, name: str) -> float:
        return self.parameters[name]

    @property
    def param_values(self) -> dict[str, Any]:
        """The parameter table (name -> :class:`~firmware_bridge.flavors.Param`), writable."""
        return self.parameters.values

    @property
    def target(self) -> tuple[float, float, float]:
        """The attitude target being followed (world-frame Euler angles)."""
        return self.targets.angles

    @property
    def targets_received(self) -> int:
        return self.targets.received

    @property
    def rejected_targets(self) -> int:
        return self.targets.rejected

    @property
    def refused_params(self) -> int:
        return self.parameters.refused

    @property
    def thrust_model(self) -> frames.ThrustModel:
        hover = self.param(self.flavor.hover_param)
        return frames.ThrustModel(self.params.hover_thrust, min(max(hover, 0.05), 0.95))

    def in_offboard(self) -> bool:
        return self.custom_mode in self.flavor.offboard_modes

    def param_timeout(self) -> float:
        return self.param(self.flavor.timeout_param)

    # -- modes and arming -----------------------------------------------------------------------
    def _set_mode(self, mode: int) -> int:
        """Change mode; returns the MAV_RESULT."""
        f = self.flavor
        if mode not in f.known_modes():
            return UNSUPPORTED
        if mode == f.land_mode and mode != self.custom_mode and self.param(SIM_LAND_REFUSE):
            return TEMPORARILY_REJECTED
        stale = self.now() - self.targets.time > 0.5
        if f.needs_prestream and mode in f.offboard_modes and stale:
            return DENIED  # PX4: no OFFBOARD without a setpoint stream
        if mode != self.custom_mode:
            log.info("mode %s -> %s", f.mode_name(self.custom_mode), f.mode_name(mode))
            self._enter_mode(mode)
        return ACCEPTED

    def _enter_mode(self, mode: int) -> None:
        self.custom_mode = mode
        self.hold.capture(self.plant.state_values())

    def _arm(self, arm: bool, force: bool = False) -> int:
        if arm:
            if not self.armed and self.custom_mode in self.flavor.unarmable_modes:
                name = self.flavor.mode_name(self.custom_mode)
                self.notify(f"Arm: {name} mode not armable", _EVENT_ARM_REFUSED)
                return FAILED
            if not self.armed:
                self.armed_time = self.now()
                self.notify("armed", _EVENT_ARMED)
            self.armed = True
            self._ground_since = self.now()
            self.hold.capture(self.plant.state_values())
            return ACCEPTED
        if not self.plant.on_ground and not force:
            return DENIED
        self._disarm("disarmed by command")
        return ACCEPTED

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.notify(why, _EVENT_DISARMED)
        self.armed = False

    def _takeoff(self, altitude: float) -> int:
        if not self.armed:
            return DENIED
        alt = float(altitude) if math.isfinite(altitude) and altitude > 0.5 else 2.5
        f = self.flavor
        if f.takeoff_mode is not None:
            self._enter_mode(f.takeoff_mode)
        elif self.custom_mode != f.hold_mode:
            return DENIED  # ArduPilot takes off in GUIDED only
        self.hold.take_off(self.plant.state_values(), alt)
        return ACCEPTED

    def notify(self, text: str, event_id: int, severity: int = M.MAV_SEVERITY_INFO) -> None:
        """A user notification on every link: PX4 sends EVENT (its events interface; the id
        is what a ground station looks up in PX4's event metadata), ArduPilot STATUSTEXT."""
        self.notifications_sent += 1
        self._event_seq = (self._event_seq + 1) % 65536
        for link in self.links:
            self.flavor.notify(
                link.mav, text, event_id, severity, self._event_seq, self.time_boot_ms()
            )

    # -- messages in ----------------------------------------------------------------------------
    def handle(self, link: MavLink, msg: Any) -> None:
        t = msg.get_type()
        handler = self._handlers.get(t)
        if handler is None:
            return
        try:
            handler(self, link, msg)
        except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
            # A well-formed message with absurd content (NaN where an integer belongs...) must
            # not stop the autopilot: drop it and count it.
            link.counters["bad_content"] += 1
            log.warning("ignored %s: %s", t, exc)

    def _on_set_attitude_target(self, link: MavLink, msg: Any) -> None:
        self.targets.accept(msg, self.now())

    def _on_set_mode(self, link: MavLink, msg: Any) -> None:
        self._set_mode(int(msg.custom_mode))

    def _on_param_request_list(self, link: MavLink, msg: Any) -> None:
        self.parameters.on_request_list(link)

    def _on_param_request_read(self, link: MavLink, msg: Any) -> None:
        self.parameters.on_request_read(link, msg)

    def _on_param_set(self, link: MavLink, msg: Any) -> None:
        self.parameters.on_set(link, msg)

    def _on_timesync(self, link: MavLink, msg: Any) -> None:
        # Answer requests (tc1 = 0) with the boot clock in ns, the clock of time_boot_ms, as
        # ArduPilot and PX4 do: the daemon aligns the state's time stamps with it.
        if int(msg.tc1) == 0 and self.config.answer_timesync:
            tc1 = self.vehicle_time() - self._timesync_dated_back()
            link.mav.timesync_send(int(tc1 * 1e9), int(msg.ts1))

    def _timesync_dated_back(self) -> float:
        """How far before now the answer is dated [s]: PX4 dates it now; ArduPilot at the
        request's estimated arrival, the read less the request's nominal length and the bytes
        read after it at the port's nominal baud (a serial link's own baud)."""
        baud = self.flavor.timesync_receive_baud
        if baud is None:
            return 0.0
        baud = self.config.baud or baud
        return (TIMESYNC_NOMINAL_BYTES + self._bytes_after) * 10.0 / baud

    def _on_command_long(self, link: MavLink, msg: Any) -> None:
        result = self._command(link, int(msg.command), msg)
        link.mav.command_ack_send(
            int(msg.command), result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _command(self, link: MavLink, cmd: int, msg: Any) -> int:
        """Carry out one COMMAND_LONG; the MAV_RESULT to acknowledge."""
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(msg.param1 > 0.5, force=_as_int(msg.param2) == 21196)
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return self._set_mode(
                self.flavor.custom_mode_from_command(_as_int(msg.param2), _as_int(msg.param3))
            )
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(msg.param7)
        if cmd == M.MAV_CMD_NAV_LAND:
            return self._set_mode(self.flavor.land_mode)
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.telemetry.set_interval(link, _as_int(msg.param1), msg.param2)
            return ACCEPTED if ok else UNSUPPORTED
        requested = {
            M.MAV_CMD_REQUEST_MESSAGE: (_as_int(msg.param1), UNSUPPORTED),
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, DENIED),
            M.MAV_CMD_GET_HOME_POSITION: (M.MAVLINK_MSG_ID_HOME_POSITION, DENIED),
        }.get(cmd)
        if requested is None:
            return UNSUPPORTED
        msg_id, refusal = requested
        return ACCEPTED if send_message(self, msg_id, [link]) else refusal

    _handlers: ClassVar[dict[str, Callable[[SitlPeer, MavLink, Any], None]]] = {
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
        "SET_MODE": _on_set_mode,
        "COMMAND_LONG": _on_command_long,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
    }

    # -- the inner loop -------------------------------------------------------------------------
    def _offboard_references(self, x: list[float]) -> tuple[tuple[float, float, float], float]:
        """Attitude and thrust from the offboard target: the flavor's rate and tilt limits, and
        its thrust semantics (a thrust model, or ArduPilot's climb rate without GUID_OPTIONS
        bit 3)."""
        f = self.flavor
        angles = self.targets.advance(
            self.period, f.rate_limits(self.param), f.tilt_limit(self.param)
        )
        raw_param = f.raw_thrust_param
        if raw_param is None or int(self.param(raw_param)) & GUID_OPTIONS_RAW_THRUST:
            u1 = self.thrust_model.to_newton(self.targets.thrust)
            boost = f.angle_boost_param
            if boost is not None and self.param(boost):
                # ArduCopter boosts raw thrust by 1/cos(tilt) of the measured attitude.
                u1 /= min(max(math.cos(x[6]) * math.cos(x[7]), 0.5), 1.0)
            return angles, u1
        return angles, self._climb_rate_thrust(self.targets.thrust, x, angles)

    def _climb_rate_thrust(self, thrust: float, x: list[float], angles: tuple[float, ...]) -> float:
        up = self.param("WPNAV_SPEED_UP") / 100.0
        dn = self.param("WPNAV_SPEED_DN") / 100.0
        return climb_rate_thrust(self.params, thrust, x[5], angles, up, dn)

    def _references(self, now: float, x: list[float]) -> tuple[tuple[float, float, float], float]:
        """This period's attitude and thrust references, by mode and target freshness."""
        f = self.flavor
        if self.in_offboard() and now - self.targets.time <= self.param_timeout():
            return self._offboard_references(x)
        if self.in_offboard() and not f.lands_on_target_loss and self.targets.time > -math.inf:
            # GUID_TIMEOUT: level, keep yaw, climb rate 0, stay in the mode.
            angles = (0.0, 0.0, self.targets.angles[2])
            return angles, self._climb_rate_thrust(0.5, x, angles)
        if self.in_offboard() and f.lands_on_target_loss:
            # COM_OF_LOSS_T without setpoints: PX4's failsafe lands.
            log.warning("offboard setpoints lost; switching to %s", f.mode_name(f.land_mode))
            self.notify("failsafe: offboard lost, landing", _EVENT_FAILSAFE, M.MAV_SEVERITY_WARNING)
            self._enter_mode(f.land_mode)
        # Autopilot modes, and GUIDED before the first target: hold, take off or land.
        return self.hold.references(now, x, landing=self.custom_mode == f.land_mode)

    def control_step(self, now: float) -> None:
        """One inner-loop period: choose references, attitude PID, fly the plant."""
        if self._wind is not None:
            self.plant.wind = self._wind.velocity(self._tick)
        self._tick += 1
        x = self.plant.state_values()
        if not self.armed:
            self.reference, self.reference_thrust = (0.0, 0.0, x[8]), 0.0
            self.plant.set_command(0.0, 0.0, 0.0, 0.0)
        else:
            angles, u1 = self._references(now, x)
            u1 = min(max(u1, 0.0), self.params.max_thrust) * self._spool(now)
            u1 *= self.param(SIM_ENGINE_MUL)
            self.reference, self.reference_thrust = angles, u1
            u2, u3, u4 = self.attitude.update(angles, x[6:9], x[9:12], self.plant.rotors_saturated)
            self.plant.set_command(u1, u2, u3, u4)
        if isinstance(self.plant, NativePlant):
            self.plant.steps(self._n_phys)  # one call into C
        else:
            for _ in range(self._n_phys):
                self.plant.step()
        if self.config.state_latency > 0.0:
            self._history.append((self.now(), self.plant.state_values()))
        if self.armed:
            self._auto_disarm(now)

    def _spool(self, now: float) -> float:
        """Share of the commanded thrust the motors give since arming (0 while stopped)."""
        if not self.config.spool_up:
            return 1.0
        return self.flavor.spool_factor(now - self.armed_time, self.param)

    def _auto_disarm(self, now: float) -> None:
        if not self.plant.on_ground:
            self._ground_since = None
            return
        if self._ground_since is None:
            self._ground_since = now
        landed_for = now - self._ground_since
        if self.custom_mode == self.flavor.land_mode and landed_for > 1.0:
            log.info("landed: disarming")
            self._disarm("landed: disarmed")
        elif "DISARM_DELAY" in self.parameters:  # ArduPilot's auto-disarm on the ground
            delay = self.param("DISARM_DELAY")
            if delay > 0 and landed_for > delay:
                log.info("armed on the ground for %.0f s (DISARM_DELAY): disarming", delay)
                self._disarm("disarming: DISARM_DELAY")

    # -- running --------------------------------------------------------------------------------
    def tick(self, k: int, deadline: float) -> bool | None:
        """The FixedRateLoop step: receive, control, telemetry (none of it in a stall of the
        vehicle's clock: a lockstep simulation stands still, its links queue)."""
        if self.config.vehicle_clock.stalled(self.now()):
            return not self._stop
        for link in self.links:
            msgs = link.poll()
            # Bytes of this read after each message (ArduPilot's TIMESYNC answer counts them;
            # PX4's does not, and they are not counted).
            counted = self.flavor.timesync_receive_baud is not None
            self._bytes_after = sum(len(m.get_msgbuf()) for m in msgs) if counted else 0
            for msg in msgs:
                if counted:
                    self._bytes_after -= len(msg.get_msgbuf())
                self.handle(link, msg)
        now = self.now()
        self.control_step(now)
        blocked = self.param(SIM_POS_BLOCK) != 0.0
        for link, msg_id in self.telemetry.due(now):
            if not (blocked and msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
                send_message(self, msg_id, [link])
        return not self._stop

    def stop(self, *_: object) -> None:
        self._stop = True

    def run(self, duration: float | None = None) -> None:
        """Serve until SIGINT/SIGTERM (or ``duration`` seconds)."""
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            signal.signal(signal.SIGTERM, self.stop)
            signal.signal(signal.SIGINT, self.stop)
        except ValueError:  # not the main thread
            old = {}
        try:
            FixedRateLoop(self.config.rate, self.tick, spin_threshold=0.0).run(duration=duration)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            for link in self.links:
                link.close()

    def counters(self) -> dict[str, int]:
        total: dict[str, int] = {"rejected_targets": self.rejected_targets}
        for link in self.links:
            for k, v in link.counters.items():
                total[k] = total.get(k, 0) + v
        return total


def _as_int(v: float) -> int:
    """A COMMAND_LONG parameter as an integer; NaN (MAVSDK's "unused") and inf give 0."""
    return int(v) if math.isfinite(v) else 0

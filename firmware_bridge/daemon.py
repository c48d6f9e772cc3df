"""The bridge daemon (``firmware-bridge run``): fly a MAVLink vehicle with SET_ATTITUDE_TARGET.

Sequence (each step's effect is confirmed on the vehicle, see
:class:`~firmware_bridge.vehicle.Commander`), one module per stage, all sharing one
:class:`~firmware_bridge.session.Session` (the links, the view of the vehicle, the clock, the
events, and the house-keeping of steps 1 and 2 that goes on in every stage):

1. **connect** (:mod:`~firmware_bridge.vehicle_setup`): send HEARTBEAT (onboard computer,
   compid 191) at 1 Hz and TIMESYNC requests (:mod:`firmware_bridge.state_age`), answer the
   vehicle's own, wait for its heartbeat; on ``udpin`` lock the link onto the vehicle's address;
2. **setup** (:mod:`~firmware_bridge.vehicle_setup`): the link budget; request
   LOCAL_POSITION_NED, ATTITUDE_QUATERNION and EXTENDED_SYS_STATE at the budget's rate; read the
   hover throttle (PX4 ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``), retried; without it,
   refuse to fly unless ``hover_fraction`` is configured (then say loudly that it is assumed);
   on ArduPilot read ``ATC_ANG_BOOST`` and set GUID_OPTIONS bit 3 (raw thrust), restored at the
   end; wait for a valid position; load the allocator
   (:meth:`~firmware_bridge.flight.Flight.prepare`), then wait for the state to be young and
   frequent without a break (:mod:`~firmware_bridge.state_check`);
3. **arm** (:mod:`~firmware_bridge.arming`): pre-stream setpoints (PX4 needs them before
   OFFBOARD), ARM, then the offboard mode (ArduPilot: the offboard mode first, since a vehicle
   left in LAND by an earlier flight refuses to arm), each until acknowledged and shown in the
   heartbeat;
4. **spool-up** (:mod:`~firmware_bridge.arming`): the trajectory clock and the integrators start
   only after the flavor's spool-up time (ArduCopter keeps the motors stopped for 2 s after
   arming);
5. **fly** (:mod:`~firmware_bridge.flight`) the trajectory relative to the start position and
   heading in a :class:`~rtalloc.rt.realtime.FixedRateLoop`: position PID (eq 21), SQP
   allocation, SET_ATTITUDE_TARGET (type_mask 7, :mod:`~firmware_bridge.setpoints`). Yaw is held
   at the start heading (``yaw_mode = "hold"``) or allocated within Table II's +-7 deg around it
   (``"free"``); U1 is bounded relative to the hover thrust;
6. **secure** (:mod:`~firmware_bridge.securing`) the vehicle, whatever ended the flight: armed
   in the air -> LAND until confirmed, then wait for the disarm; armed on the ground -> DISARM
   until confirmed; the outcome says what the vehicle did (``vehicle_state``).

Failsafes (level hover for ``failsafe_level_time``, then step 6): state stale, vehicle heartbeat
lost, tracking error beyond ``max_position_error`` for ``tracking_error_time``. No lift-off by
``liftoff_timeout`` aborts (disarm). A vehicle that leaves the offboard mode or disarms (pilot
takes over) is not commanded any further. A setpoint that is not finite or out of range is never
sent: level hover is sent instead (``unsafe_setpoints``).

Signals: SIGINT/SIGTERM at any stage stop the sequence; the handlers stay installed until the
logs are written and the links closed, so a burst of signals cannot cut step 6 or the logs short
(two more signals while step 6 waits for the disarm skip only that wait).

Exit codes: 0 flown (or stopped by a signal) and the vehicle secured; 1 setup failed, vehicle
secured; 3 flight aborted (failsafe, no lift-off, pilot took over), vehicle secured or in the
pilot's hands; 4 the vehicle could not be confirmed secured (see ``vehicle_state``).

Logs (:mod:`firmware_bridge.flightlog`, :mod:`firmware_bridge.report`): ``bridge.tlog``,
``bridge.npz`` (with chunks readable after a kill), ``bridge.json`` (rewritten at every stage).

For comparison, ``control = "position"`` flies the trajectory through the autopilot's own
position controller instead (steps 5: SET_POSITION_TARGET_LOCAL_NED with position, velocity and
acceleration, the heading held; in PX4's OFFBOARD, in ArduCopter's GUIDED after a take-off of
its own to the trajectory's first height), with the same set-up, checks and ending.

Service mode: with ``setpoints_url``, SET_POSITION_TARGET_LOCAL_NED messages with only the
acceleration fields enabled (type_mask 0xC3F, or 0x3F with yaw fields set) replace the
built-in position loop; their NED accelerations are allocated directly.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import Any

from firmware_bridge import report
from firmware_bridge.arming import Arming
from firmware_bridge.config import BridgeConfig, validate
from firmware_bridge.descent import OwnDescent
from firmware_bridge.flavors import Flavor
from firmware_bridge.flight import Flight
from firmware_bridge.flightlog import FlightLog
from firmware_bridge.securing import SECURED, Securer
from firmware_bridge.session import Session
from firmware_bridge.state_check import StateCheck
from firmware_bridge.vehicle_setup import VehicleSetup
from rtalloc.sim.trajectory import Trajectory

log = logging.getLogger(__name__)

__all__ = ["BridgeConfig", "BridgeDaemon"]

_SETUP_FAILURES_CODE, _ABORT_CODE, _UNSECURED_CODE = 1, 3, 4


class BridgeDaemon:
    """The bridge (see the module docstring): the stages, run in order, and what they found.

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
        Where ``bridge.tlog``, ``bridge.npz`` and ``bridge.json`` go. A folder that cannot be
        created or written at start is a ValueError (nothing is sent to the vehicle); a write
        that fails in flight degrades logging (warned, counted) and never stops the flight.

    Attributes
    ----------
    session : Session
        Shared by the stages: links, vehicle view, commands, events, counters.
    setup, arming, flight : VehicleSetup, Arming, Flight
        The stages.
    securer : Securer
        The ending, whatever the reason.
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
        cfg = config or BridgeConfig()
        validate(cfg)  # also after changes made to the object since it was built
        if cfg.control == "position" and setpoints_url is not None:
            raise ValueError("control 'position' flies a trajectory, not a planner's setpoints")
        self.log_dir = Path(log_dir) if log_dir is not None else None
        tlog = self._prepare_log_dir()
        self.session = s = Session(url, flavor, cfg, setpoints_url, signing_key, tlog)
        self.flightlog = FlightLog(self.log_dir, cfg.log_chunk_period)
        if self.flightlog.set_aside is not None:
            s.event(f"an unfinished earlier flight's log moved to {self.flightlog.set_aside}")
        self.state_check = StateCheck(s)
        self.setup = VehicleSetup(s, self.state_check)
        self.arming = Arming(s, self.state_check)
        self.flight = Flight(s, self.state_check, trajectory, self.flightlog)
        self.securer = Securer(
            s.vehicle, s.commander, flavor, cfg, s.wait, s.event, lambda: s.signals
        )
        self.securer.descent = OwnDescent(
            s, self.state_check, self.flight, on_ground=self.securer.on_ground
        )
        self.vehicle_state = "never armed"
        s.on_stage = lambda _stage: self.flightlog.write_summary(self.summary())

    def _prepare_log_dir(self) -> Path | None:
        if self.log_dir is None:
            return None
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            tlog = self.log_dir / "bridge.tlog"
            tlog.touch()
            return tlog
        except OSError as exc:  # a wrong setting at start: refuse before touching the vehicle
            raise ValueError(f"log folder {self.log_dir} is unusable: {exc}") from exc

    # -- what the stages found (read by the CLI, check and the tests) ---------------------------
    @property
    def config(self) -> BridgeConfig:
        return self.session.config

    @property
    def flavor(self) -> Flavor:
        return self.session.flavor

    @flavor.setter
    def flavor(self, flavor: Flavor) -> None:
        self.session.flavor = self.securer.flavor = flavor

    @property
    def outcome(self) -> str:
        return self.session.outcome

    @property
    def stage(self) -> str:
        return self.session.stage

    @property
    def events(self) -> list[tuple[float, str]]:
        return self.session.events

    @property
    def counts(self) -> dict[str, int]:
        return self.session.counts

    @property
    def link(self) -> Any:
        return self.session.link

    @property
    def vehicle(self) -> Any:
        return self.session.vehicle

    @property
    def commander(self) -> Any:
        return self.session.commander

    @property
    def failsafe_reason(self) -> str | None:
        return self.flight.failsafe_reason

    @property
    def max_setpoint_gap(self) -> tuple[float, str]:
        return self.session.setpoints.max_gap

    # -- the sequence ---------------------------------------------------------------------------
    def request_stop(self, *_: object) -> None:
        self.session.request_stop()

    def run(self, duration: float | None = None) -> int:
        """The whole sequence; returns the exit code (see the module docstring)."""
        s = self.session
        old = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.getsignal(sig)
                signal.signal(sig, self.request_stop)
        except ValueError:
            old = {}  # not the main thread
        flown = False
        try:
            ok = (
                self.setup.connect()
                and self.setup.setup()
                # Loaded before the steady-state wait: its pause (a compilation, a full
                # collection: 0.4 s seen on a loaded machine) leaves a backlog on the link
                # that the wait drains, instead of the pre-stream's first look seeing the
                # last state read before the pause and refusing to arm on its age.
                and self.flight.prepare()
                and self.state_check.wait_steady()
                and self.arming.await_setpoints()
                and self.arming.arm_and_switch()
                and self.arming.spool_up()
                and self.arming.take_off(self.flight)
            )
            if ok:
                self.flight.fly(duration)
                flown = True
                s.outcome = s.stop_reason or "trajectory done"
            elif s.stop_reason and s.outcome == "not started":
                s.outcome = s.stop_reason
            elif s.stop_reason:
                s.outcome = f"{s.stop_reason} ({s.outcome})"
            s.event(f"flight ended: {s.outcome}")
        except Exception as exc:  # a bug must still end in a secured vehicle and logs
            log.exception("daemon error")
            s.outcome = f"internal error: {exc!r}"
        finally:
            try:
                self.secure_vehicle()
                self.securer.restore(self.setup.restore)
            except Exception as exc:
                log.exception("error while securing the vehicle")
                self.vehicle_state = f"UNKNOWN: error while securing ({exc!r})"
            s.set_stage("done")
            s.event(f"vehicle: {self.vehicle_state}")
            self.write_logs()
            s.close()
            for sig, h in old.items():
                signal.signal(sig, h)
        return self.exit_code(flown)

    def secure_vehicle(self) -> None:
        """Leave the vehicle disarmed on the ground or landing in the air
        (:mod:`firmware_bridge.securing`)."""
        s = self.session
        s.securing = s.setpoints.securing = True
        s.stream = None
        if s.vehicle.vehicle is None:
            self.vehicle_state = "never connected"
            return
        s.set_stage("securing")
        self.securer.start_height = self.flight.start_height
        self.vehicle_state = self.securer.secure(s.stop_reason, s.setpoints.arm_sent)

    def exit_code(self, flown: bool) -> int:
        vs = self.vehicle_state
        if vs.startswith("in the pilot's hands"):
            return _ABORT_CODE
        secured = vs in SECURED or (vs == "landing" and self.config.landing_timeout == 0)
        left_flying = vs.startswith("armed in the air")  # land_on_exit off: the user's choice
        if not (secured or left_flying):
            return _UNSECURED_CODE
        if not flown:
            return 0 if self.session.stop_reason == "signal" else _SETUP_FAILURES_CODE
        return 0 if self.outcome in ("trajectory done", "signal") else _ABORT_CODE

    # -- logs -----------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        return report.summary(self.session, self.flight, self.vehicle_state)

    def write_logs(self) -> None:
        flog, counts = self.flightlog, self.session.counts
        if flog.errors:
            counts["log_errors"] = counts.get("log_errors", 0) + flog.errors
        if flog.dropped_rows:
            counts["log_dropped_rows"] = flog.dropped_rows
        report.write_metrics(self.log_dir, flog.finish(self.summary()), self.session, self.flight)

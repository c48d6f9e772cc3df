"""``firmware-bridge check``: what ``run`` would do with this vehicle on this link, without
flying.

It goes through the daemon's own set-up steps (the same code, so the verdict cannot drift from
what ``run`` does) and stops before arming:

1. connect: the vehicle's HEARTBEAT identifies the autopilot (its ``autopilot`` field picks the
   flavor unless one is given) and its type; AUTOPILOT_VERSION's firmware version is asked for;
2. the link: what the vehicle sends on its own and the share of its frames lost (sequence
   numbers), TIMESYNC round trips, a RADIO_STATUS where a radio sends one, and the budget that
   ``run`` would plan (:mod:`firmware_bridge.budget`);
3. the parameters the flight depends on: the hover throttle, the offboard/guided timeout, the
   raw-thrust option and angle boost (ArduPilot), the frame class and offboard-loss action;
4. the state: the streams are requested at the budget's rates (SET_MESSAGE_INTERVAL, as
   ``run`` does; not a parameter) and their age and rate must hold for 2 s.

It never arms and never changes a mode. The only parameter it may set is the one ``run`` sets
for the flight (ArduPilot's GUID_OPTIONS raw-thrust bit), and only with ``apply``; without it,
the report says that ``run`` would set it and put it back.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from firmware_bridge.config import BridgeConfig
from firmware_bridge.daemon import BridgeDaemon
from firmware_bridge.flavors import ARDUPILOT, GUID_OPTIONS_RAW_THRUST, PX4, Flavor
from firmware_bridge.link import mavlink2
from rtalloc.sim.trajectory import paper_trajectory

__all__ = ["Preflight", "Report", "firmware_version", "format_report"]
M = mavlink2

#: Parameters read for the report only (never a reason to refuse), per flavor name.
INFO_PARAMS = {"px4": ("COM_OBL_RC_ACT", "COM_DISARM_LAND"), "ardupilot": ("FRAME_CLASS",)}
_FLAVORS = {M.MAV_AUTOPILOT_PX4: PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT}


@dataclass
class Report:
    """What ``check`` found; :attr:`reasons` empty means ``run`` would fly."""

    url: str
    vehicle: dict[str, Any] | None = None
    flavor: dict[str, Any] | None = None
    parameters: dict[str, float | None] = field(default_factory=dict)
    link: dict[str, Any] = field(default_factory=dict)
    budget: dict[str, Any] | None = None
    state: dict[str, Any] | None = None
    applied: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)

    @property
    def would_fly(self) -> bool:
        return not self.reasons

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "would_fly": self.would_fly}


def firmware_version(v: int | None) -> str | None:
    """AUTOPILOT_VERSION.flight_sw_version as ``major.minor.patch`` and its release type."""
    if not v:
        return None
    kinds = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}
    kind = kinds.get(v & 0xFF, f"type {v & 0xFF}")
    return f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF} ({kind})"


def _enum_name(enum: str, value: int) -> str:
    entry = M.enums[enum].get(value)
    return entry.name if entry is not None else str(value)


class Preflight:
    """One check (see the module docstring).

    Parameters
    ----------
    url : str
        The vehicle link.
    flavor : Flavor, optional
        None: from the vehicle's HEARTBEAT.
    config : BridgeConfig, optional
        The configuration ``run`` would fly with (rates, bounds, the hover fallback).
    timeout : float
        Wait this long for the vehicle's heartbeat, and as long again for a position [s].
    apply : bool
        Set the parameter ``run`` sets for the flight (and leave it set).
    """

    def __init__(
        self,
        url: str,
        flavor: Flavor | None = None,
        config: BridgeConfig | None = None,
        timeout: float = 10.0,
        apply: bool = False,
        signing_key: bytes | None = None,
    ) -> None:
        cfg = replace(config or BridgeConfig(), connect_timeout=timeout)
        self.given_flavor = flavor
        self.apply = apply
        self.timeout = timeout
        self.report = Report(url)
        # The daemon's own steps; the trajectory is never flown (nothing arms).
        self.daemon = BridgeDaemon(
            url, flavor or PX4, paper_trajectory(), cfg, signing_key=signing_key
        )

    def run(self) -> Report:
        try:
            if self._identify():
                self._check_link_and_params()
        finally:
            self.daemon.link.close()
        return self.report

    # -- steps ----------------------------------------------------------------------------------
    def _identify(self) -> bool:
        d, r = self.daemon, self.report
        if not d.setup.connect():
            r.reasons.append(f"no vehicle heartbeat within {self.timeout:g} s")
            return False
        v = d.vehicle
        autopilot, vtype = v.identity or (M.MAV_AUTOPILOT_INVALID, M.MAV_TYPE_GENERIC)
        detected = _FLAVORS.get(autopilot)
        flavor = self.given_flavor or detected
        r.vehicle = {
            "system": v.vehicle[0] if v.vehicle else None,
            "autopilot": _enum_name("MAV_AUTOPILOT", autopilot),
            "type": _enum_name("MAV_TYPE", vtype),
            "armed": v.state.armed,
        }
        if flavor is None:
            r.reasons.append(f"unknown autopilot {r.vehicle['autopilot']}: give --flavor")
            return False
        if detected is not None and detected is not flavor:
            r.reasons.append(
                f"--flavor {flavor.name} but the vehicle says {r.vehicle['autopilot']}"
            )
        if vtype != M.MAV_TYPE_QUADROTOR:
            r.notes.append(f"vehicle type {r.vehicle['type']}: rtalloc models a quadrotor")
        if v.state.armed:
            r.notes.append("the vehicle is ARMED: run would take it over in flight")
        # The flavor decides every later step: the daemon adopts the detected one.
        d.flavor = flavor
        r.vehicle["mode"] = flavor.mode_name(v.state.custom_mode or 0)
        d.commander.command(
            "request AUTOPILOT_VERSION",
            M.MAV_CMD_REQUEST_MESSAGE,
            (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,),
            effect=None,
            attempts=2,
        )
        d.session.wait_for(
            lambda: v.firmware_version is not None, d.config.ack_timeout, "its version"
        )
        r.vehicle["firmware"] = firmware_version(v.firmware_version)
        r.flavor = {
            "name": flavor.name,
            "mode": flavor.mode_name(flavor.offboard_mode),
            "thrust": "normalised thrust"
            if flavor.raw_thrust_param is None
            else f"raw thrust ({flavor.raw_thrust_param} bit 3)",
            "target_timeout_param": flavor.timeout_param,
        }
        return True

    def _check_link_and_params(self) -> None:
        d, r = self.daemon, self.report
        planned = d.setup.plan_link(measure=True)
        b = d.session.budget
        assert b is not None
        r.budget = {**b.to_json(), "summary": b.describe()}
        link = d.link
        r.link = {
            "kind": type(link.transport).__name__.removesuffix("Transport").lower(),
            "capacity_bytes_per_s": link.capacity,
            "vehicle_sends_bytes_per_s": round(b.vehicle_sends, 1),
            "frame_loss": round(b.frame_loss, 4),
            "loss_run_frames": round(b.loss_run, 2),
            "measured_s": round(b.measured_for, 2),
        }
        if not planned:
            r.reasons.append(f"link budget: {b.refusal}")
        self._read_parameters()
        if planned:
            self._check_state()
        rtt = d.vehicle.clock.round_trip()
        r.link["timesync_round_trip_ms"] = round(rtt * 1e3, 2) if math.isfinite(rtt) else None
        r.link["radio_status"] = self._radio_status()
        if not d.vehicle.clock.synced and d.config.allow_unsynced_clock:
            r.notes.append(
                "TIMESYNC unanswered: state ages are lower bounds (arrival history); "
                "allow_unsynced_clock lets run fly on them"
            )

    def _read_parameters(self) -> None:
        d, r = self.daemon, self.report
        f, cfg = d.flavor, d.config
        names = [f.hover_param, f.timeout_param, f.raw_thrust_param, f.angle_boost_param]
        for name in [n for n in names if n is not None]:
            r.parameters[name] = d.commander.read_param(name, cfg.param_attempts)
        for name in INFO_PARAMS.get(f.name, ()):  # informative: not worth run's retries
            r.parameters[name] = d.commander.read_param(name, min(2, cfg.param_attempts))
        hover = r.parameters[f.hover_param]
        if hover is None or not 0.05 < hover < 0.95:
            if cfg.hover_fraction is None:
                r.reasons.append(
                    f"no usable {f.hover_param} (got {hover}): run refuses to fly without it "
                    "(or set hover_fraction to assume one)"
                )
            else:
                r.notes.append(f"{f.hover_param} unusable: run would ASSUME {cfg.hover_fraction}")
        raw = f.raw_thrust_param
        if raw is None:
            return
        current = r.parameters[raw]
        if current is None:
            r.reasons.append(f"{raw} unreadable: run cannot switch to raw thrust")
            return
        wanted = float(int(current) | GUID_OPTIONS_RAW_THRUST)
        if wanted == current:
            return
        if not self.apply:
            r.notes.append(f"run sets {raw} {int(current)} -> {int(wanted)} and restores it")
        elif d.commander.set_param(raw, wanted, M.MAV_PARAM_TYPE_INT32, cfg.param_attempts):
            r.applied.append(f"{raw} {int(current)} -> {int(wanted)}")
            r.parameters[raw] = wanted
        else:
            r.reasons.append(f"{raw} could not be set to {int(wanted)} (no confirmation)")

    def _check_state(self) -> None:
        d, r = self.daemon, self.report
        d.setup.request_streams()
        v = d.vehicle
        if not d.session.wait_for(
            lambda: v.fresh(d.config.state_timeout), self.timeout, "a position"
        ):
            r.reasons.append(f"no valid position within {self.timeout:g} s")
        elif not d.state_check.wait_steady():
            r.reasons.append(d.outcome)
        age = v.state_age()
        r.state = {
            "rate_hz": round(v.state_rate(), 1),
            "age_ms": round(age * 1e3, 1) if math.isfinite(age) else None,
            "age_source": v.clock.source,
            "planned_rate_hz": d.session.budget.state_rate_hz if d.session.budget else None,
        }

    def _radio_status(self) -> dict[str, int] | None:
        rs = self.daemon.vehicle.radio_status
        if rs is None:
            return None
        keys = ("rssi", "remrssi", "txbuf", "noise", "remnoise", "rxerrors", "fixed")
        return {k: int(getattr(rs, k)) for k in keys}


def format_report(r: Report) -> str:
    """The report as lines of text (what ``check`` prints without ``--json``)."""
    lines = [f"check of {r.url}"]
    if r.vehicle:
        v = r.vehicle
        lines.append(
            f"  vehicle:    system {v['system']}, {v['autopilot']}, {v['type']}, mode "
            f"{v.get('mode')}, {'ARMED' if v['armed'] else 'disarmed'}, firmware "
            f"{v.get('firmware') or 'not reported'}"
        )
    if r.flavor:
        f = r.flavor
        lines.append(f"  run would:  flavor {f['name']}, mode {f['mode']}, {f['thrust']}")
    if r.parameters:
        shown = ", ".join(f"{k} = {'unanswered' if v is None else f'{v:g}'}"
                          for k, v in r.parameters.items())  # fmt: skip
        lines.append(f"  parameters: {shown}")
    if r.link:
        k = r.link
        cap = k["capacity_bytes_per_s"]
        lines.append(
            f"  link:       {k['kind']}, "
            + ("capacity unknown" if cap is None else f"{cap / 1e3:.2f} kB/s each way")
            + f"; the vehicle sends {k['vehicle_sends_bytes_per_s'] / 1e3:.2f} kB/s on its own"
            f"; {k['frame_loss']:.1%} of its frames lost"
            + (f" (in runs of {k['loss_run_frames']:g})" if k["frame_loss"] else "")
            + (f" over {k['measured_s']:g} s" if k["measured_s"] else "")
            + "; TIMESYNC round trip "
            f"{k.get('timesync_round_trip_ms')} ms; RADIO_STATUS {k.get('radio_status')}"
        )
    if r.budget:
        lines.append(f"  budget:     {r.budget['summary']}")
    if r.state:
        s = r.state
        lines.append(
            f"  state:      {s['rate_hz']} Hz (planned {s['planned_rate_hz']:.3g} Hz), "
            f"{s['age_ms']} ms old (by {s['age_source']})"
        )
    lines += [f"  applied:    {a}" for a in r.applied]
    lines += [f"  note:       {n}" for n in r.notes]
    if r.would_fly:
        lines.append("verdict: run would fly")
    else:
        lines.append("verdict: run would NOT fly:")
        lines += [f"  - {why}" for why in r.reasons]
    return "\n".join(lines)

"""Connecting and setting the vehicle up, before anything arms.

1. **connect**: wait for the vehicle's heartbeat (the session's house-keeping sends ours and
   TIMESYNC meanwhile); on ``udpin`` the link locks onto the vehicle's address;
2. **setup**: the link budget (:mod:`firmware_bridge.budget`; refuse a link that cannot carry
   the flight), the state streams at the budget's rate, the hover throttle (PX4
   ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``; without it refuse unless ``hover_fraction``
   is configured, and then say loudly that it is assumed), ArduPilot's angle boost
   (``ATC_ANG_BOOST``) and raw thrust (GUID_OPTIONS bit 3, restored at the end), then a valid
   position. (The daemon then loads the allocator and waits for the state to be steady:
   :class:`~firmware_bridge.state_check.StateCheck`.)

Every step returns False when it refuses, with the reason in the session's ``outcome``.
"""

from __future__ import annotations

import logging
from dataclasses import replace

from firmware_bridge import budget
from firmware_bridge.flavors import GUID_OPTIONS_RAW_THRUST
from firmware_bridge.link import mavlink2
from firmware_bridge.session import Session
from firmware_bridge.state_check import StateCheck

log = logging.getLogger(__name__)
M = mavlink2

#: The vehicle's own traffic is measured for the link budget for ``link_window`` (2 s by
#: default); on a link that loses frames, longer, until :data:`LOSS_RUNS_WANTED` gaps were seen
#: (losses come in runs, and the mean run is what the budget needs: a few gaps tell little),
#: at most :data:`LOSS_WINDOW_MAX` (or ``link_window`` where that is longer) [s].
LOSS_WINDOW_MAX, LOSS_RUNS_WANTED = 10.0, 10


class VehicleSetup:
    """The connect and setup stages of one session (see the module docstring)."""

    def __init__(self, session: Session, state: StateCheck) -> None:
        self.session = session
        self.state = state
        #: Parameters changed for the flight: name -> (value before, type), put back at the end.
        self.restore: dict[str, tuple[float, int]] = {}

    def connect(self) -> bool:
        s = self.session
        s.set_stage("connecting")
        if not s.wait_for(
            lambda: s.vehicle.vehicle is not None, s.config.connect_timeout, "vehicle"
        ):
            s.outcome = "no vehicle heartbeat"
            return False
        return True

    def setup(self) -> bool:
        s = self.session
        cfg, f, cmd = s.config, s.flavor, s.commander
        s.set_stage("setup")
        if not self.plan_link():
            return False
        self.request_streams()
        if not self._read_hover():
            return False
        if f.angle_boost_param is not None:
            boost = cmd.read_param(f.angle_boost_param, cfg.param_attempts)
            s.setpoints.angle_boost = boost is None or boost != 0.0
            s.event(
                f"{f.angle_boost_param} = {boost}: "
                + ("undoing the autopilot's angle boost" if s.setpoints.angle_boost else "no boost")
            )
        if f.raw_thrust_param is not None and not self._set_raw_thrust(f.raw_thrust_param):
            return False
        if not s.wait_for(
            lambda: s.vehicle.fresh(cfg.state_timeout), cfg.connect_timeout, "a valid position"
        ):
            s.outcome = "no position"
            return False
        return not s.aborting()

    def plan_link(self, measure: bool = False) -> bool:
        """The link budget (:mod:`firmware_bridge.budget`). Where the capacity is known (or
        ``measure``), what the vehicle sends on its own, the share of its frames lost and the
        mean run they are lost in are measured for ``link_window``, longer on a lossy link
        (up to :data:`LOSS_WINDOW_MAX` or ``link_window``; elsewhere the loss since connecting is
        used); commands are then retried enough for the loss. False: refused (the outcome says
        why)."""
        s = self.session
        cfg, link = s.config, s.link
        key = s.vehicle.vehicle or (0, 0)
        counts = (link.frames_from, link.lost_from, link.loss_runs_from)
        before = dict(link.rx_bytes_by_id), [c[key] for c in counts]
        sends = frame_rate = span = 0.0
        got, lost, runs = (c[key] for c in counts)
        if link.capacity is not None or measure:
            start, longest = s.now(), max(LOSS_WINDOW_MAX, cfg.link_window)

            def measured() -> bool:
                span, gaps = s.now() - start, link.loss_runs_from[key] - before[1][2]
                enough = gaps == 0 or gaps >= LOSS_RUNS_WANTED or span >= longest
                return span >= cfg.link_window and enough

            s.wait_for(measured, longest + 1.0, "the vehicle's own traffic to be measured")
            sent = sum(
                n - before[0].get(i, 0)
                for i, n in link.rx_bytes_by_id.items()
                if i not in budget.ANSWERS
            )
            span = max(s.now() - start, 1e-3)
            sends = sent / span
            got, lost, runs = (c[key] - b for c, b in zip(counts, before[1], strict=True))
            frame_rate = (got + lost) / span
        loss = lost / (got + lost) if got + lost else 0.0
        run = lost / runs if runs else 1.0
        planned = budget.plan(
            link.capacity, cfg.link_margin, cfg.rate, cfg.min_state_rate, sends, s.signed,
            loss, cfg.max_state_age, run, frame_rate,
        )  # fmt: skip
        s.budget = b = replace(planned, measured_for=span)
        s.event(b.describe())
        attempts = budget.command_attempts(loss, cfg.command_attempts)
        if attempts > s.commander.attempts:
            s.event(f"{loss:.1%} of the vehicle's frames lost: commands sent up to {attempts}x")
            s.commander.attempts = attempts
        if b.refusal is not None:
            s.outcome = f"link budget: {b.refusal}; refusing to fly"
            return False
        return not s.aborting()

    def request_streams(self) -> None:
        """SET_MESSAGE_INTERVAL for the state streams at the budget's rate (acknowledged; a
        refusal is an event: the streams' default rates may do, the state checks decide)."""
        s = self.session
        for msg_id, interval in s.stream_intervals():
            out = s.commander.command(
                f"interval of message {msg_id}",
                M.MAV_CMD_SET_MESSAGE_INTERVAL,
                (msg_id, interval),
                effect=None,
                attempts=2,
            )
            if not out.ok:
                s.event(f"SET_MESSAGE_INTERVAL {msg_id}: {out.describe()}; continuing")
        s.streams_requested_at = s.now()

    def _read_hover(self) -> bool:
        s = self.session
        cfg, f = s.config, s.flavor
        hover = s.commander.read_param(f.hover_param, cfg.param_attempts)
        if hover is not None and 0.05 < hover < 0.95:
            s.setpoints.use_hover(hover)
            s.event(f"hover throttle {hover:.3f} from {f.hover_param}")
            return True
        if cfg.hover_fraction is None:
            s.outcome = f"no usable {f.hover_param} (got {hover}); refusing to fly"
            return False
        s.setpoints.use_hover(cfg.hover_fraction)
        s.count("hover_assumed")
        msg = (
            f"WARNING: {f.hover_param} unreadable after {cfg.param_attempts} requests "
            f"(got {hover}); ASSUMING hover throttle {cfg.hover_fraction} from the config"
        )
        log.warning(msg)
        s.event(msg)
        return True

    def _set_raw_thrust(self, raw: str) -> bool:
        s = self.session
        cfg = s.config
        current = s.commander.read_param(raw, cfg.param_attempts)
        if current is None:
            s.outcome = f"could not read {raw}"
            return False
        wanted = float(int(current) | GUID_OPTIONS_RAW_THRUST)
        if wanted != current:
            if not s.commander.set_param(raw, wanted, M.MAV_PARAM_TYPE_INT32, cfg.param_attempts):
                s.outcome = f"could not set {raw}"
                return False
            self.restore[raw] = (current, M.MAV_PARAM_TYPE_INT32)
            s.event(f"{raw} {int(current)} -> {int(wanted)} (raw thrust); restored at the end")
        return True

"""What every stage of the daemon shares: the links, the view of the vehicle, the command
channel, the clock, the events and counters, and the house-keeping that goes on whatever the
stage (our HEARTBEAT, TIMESYNC both ways, the state streams kept at their rate).

A stage waits with :meth:`Session.wait`, which keeps the house-keeping going and, while
:attr:`Session.stream` is set, streams level setpoints (PX4 leaves its offboard mode after
1 s without one); a stop (a signal, a failsafe) ends every wait early
(:meth:`Session.aborting`).
"""

from __future__ import annotations

import logging
import math
import select
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_bridge import budget, frames
from firmware_bridge.config import BridgeConfig
from firmware_bridge.flavors import Flavor
from firmware_bridge.link import POLL_BUDGET, MavLink, mavlink2
from firmware_bridge.setpoints import SetpointSender
from firmware_bridge.vehicle import Commander, StateFilter
from rtalloc.core.params import QuadParams

log = logging.getLogger(__name__)
M = mavlink2

#: Accelerations only: position (1|2|4) and velocity (8|16|32) ignored, acceleration used.
ACCEL_ONLY_MASK = 0x3F
#: Everything but the acceleration bits (64|128|256) and FORCE (512) may be set (yaw fields).
_ACCEL_FIELDS = 0x1C0 | 0x200
#: A setpoint sent within this long: a stream runs, and our TIMESYNC requests follow its
#: setpoints (``Session._request_timesync``) [s].
STREAMING = 0.1
#: Service mode: a planner's setpoint is used for this long [s].
SETPOINT_FRESH = 0.5
#: Streams below this share of the planned rate are requested again, at most this often [s].
RE_REQUEST_SHARE, RE_REQUEST_PERIOD = 0.7, 2.0


class Session:
    """The daemon's links and shared state (see the module docstring).

    Parameters
    ----------
    url : str
        Connection string of the vehicle link.
    flavor : Flavor
    config : BridgeConfig
        Already validated.
    setpoints_url : str, optional
        Service mode: the planner's link.
    signing_key : bytes, optional
        MAVLink 2 signing on both links.
    tlog : path, optional
        Where the vehicle link's telemetry log goes.
    """

    def __init__(
        self,
        url: str,
        flavor: Flavor,
        config: BridgeConfig,
        setpoints_url: str | None = None,
        signing_key: bytes | None = None,
        tlog: Path | None = None,
    ) -> None:
        cfg = self.config = config
        self.flavor = flavor
        self.t0 = time.monotonic()
        self.events: list[tuple[float, str]] = []
        self.counts: dict[str, int] = {"setpoints_sent": 0, "unsafe_setpoints": 0}
        self.link = MavLink(
            url,
            cfg.system_id,
            cfg.component_id,
            cfg.baud,
            signing_key=signing_key,
            tlog=tlog,
            capacity=cfg.link_capacity,
            kernel_filter=cfg.udp_kernel_filter,
        )
        self.link.decode_ids = StateFilter.message_ids()  # the rest is counted and logged only
        self.setpoint_link = (
            MavLink(setpoints_url, cfg.system_id, cfg.component_id, signing_key=signing_key)
            if setpoints_url
            else None
        )
        self.signed = signing_key is not None
        self.params = QuadParams(mass=cfg.mass)
        self.period = 1.0 / cfg.rate
        self.vehicle = StateFilter(self.now, cfg.max_distance, cfg.max_speed, self.event)
        self.vehicle.clock.reply_early = flavor.timesync_early
        self.commander = Commander(
            self.link,
            self.vehicle,
            self.wait,
            cfg.ack_timeout,
            cfg.confirm_timeout,
            cfg.command_attempts,
        )
        self.setpoints = SetpointSender(
            self.link, self.vehicle, self.commander, self.params, self.counts, self.now
        )
        self.setpoints.after_send = self._request_timesync
        #: Called with every new stage (the daemon rewrites bridge.json).
        self.on_stage: Callable[[str], None] = lambda _stage: None
        self.stage = "created"
        self.outcome = "not started"
        #: Why the sequence stops ("signal", "failsafe", "pilot took over", ...), or None.
        self.stop_reason: str | None = None
        self.signals = 0
        self.securing = False
        #: What :meth:`wait` streams: ``"idle"`` or ``"level"`` attitude, a function that sends
        #: one setpoint (the own descent's hold), or None (nothing).
        self.stream: str | Callable[[], None] | None = None
        #: The link budget (:mod:`firmware_bridge.budget`), once planned.
        self.budget: budget.LinkBudget | None = None
        self.streams_requested_at: float | None = None
        #: Service mode: the planner's last acceleration (world frame) and when it came.
        self.setpoint_accel: tuple[float, float, float] | None = None
        self.setpoint_time = -math.inf
        self._last_hb_sent = -math.inf
        self._last_rerequest = -math.inf
        self._timesync_answered: deque[float] = deque()

    # -- clock, events, counters ----------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, text: str) -> None:
        log.info(text)
        self.events.append((round(self.now(), 3), text))

    def count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    def set_stage(self, stage: str) -> None:
        self.stage = stage
        self.setpoints.stage = stage
        self.event(f"stage: {stage}")
        self.on_stage(stage)

    def aborting(self) -> bool:
        return self.stop_reason is not None and not self.securing

    def request_stop(self, *_: object) -> None:
        """A signal's handler: stop the sequence (securing goes on)."""
        self.signals += 1
        if self.stop_reason is None:
            self.stop_reason = "signal"

    # -- house-keeping --------------------------------------------------------------------------
    def heartbeat(self) -> None:
        """Our HEARTBEAT at 1 Hz, the streams kept up, and our TIMESYNC requests when due
        while no setpoint stream runs (while one does, they follow its setpoints)."""
        now = self.now()
        if now - self._last_hb_sent >= 1.0:
            self.link.mav.heartbeat_send(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
            self._last_hb_sent = now
        self._maintain_streams(now)
        if not self._setpoints_streaming(now):
            self._request_timesync()

    def _setpoints_streaming(self, now: float) -> bool:
        """Whether setpoints go out (one did within :data:`STREAMING`, or :meth:`wait` is about
        to stream level ones): our TIMESYNC requests then follow them. A stream of the own
        descent's holds counts by what it sent (it sends none while the position is unknown)."""
        if now - self.setpoints.sent_at <= max(STREAMING, 2.0 * self.period):
            return True
        return self.stream in ("idle", "level") and self.setpoints.hover_fraction is not None

    def _request_timesync(self) -> None:
        """Our TIMESYNC request when due, sent last: ArduPilot answers with the time it
        estimates the request arrived, its last read less the request and every byte still
        buffered after it at the port's nominal baud (SERIALn_BAUD, 115,200 on SITL's TCP
        port), so bytes sent just after a request date the answer before the request left
        (ArduCopter SITL over TCP: 150 bytes after it, 13 ms) and the daemon must refuse it."""
        now = self.now()
        if self.vehicle.clock.due(now):
            self.link.mav.timesync_send(0, self.vehicle.clock.request(now))

    def stream_intervals(self) -> list[tuple[int, float]]:
        """(message id, interval [us]) of the streams the daemon asks for."""
        assert self.budget is not None
        state_us = 1e6 / self.budget.state_rate_hz
        return [
            *((m, state_us) for m in budget.STATE_STREAMS),
            (budget.LANDED_STREAM, budget.LANDED_INTERVAL * 1e6),
        ]

    def _maintain_streams(self, now: float) -> None:
        """Request the state streams again when they come slower than planned (another client
        on the vehicle's port, a router, lowered them): at most every RE_REQUEST_PERIOD,
        fire-and-forget (the rate measured afterwards is the confirmation)."""
        b, since = self.budget, self.streams_requested_at
        if b is None or since is None or now - since < RE_REQUEST_PERIOD:
            return
        if now - self._last_rerequest < RE_REQUEST_PERIOD:
            return
        if self.vehicle.state_rate() >= RE_REQUEST_SHARE * b.state_rate_hz:
            return
        self._last_rerequest = now
        self.count("stream_rerequests")
        n = self.counts["stream_rerequests"]
        if n <= 3 or n % 100 == 0:
            self.event(
                f"state at {self.vehicle.state_rate():.1f} Hz, {b.state_rate_hz:.3g} Hz "
                f"planned: requesting the streams again ({n} times so far)"
            )
        for msg_id, interval in self.stream_intervals():
            self.commander.send_command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)

    def poll(self, budget: float = POLL_BUDGET, count_budget: bool = True) -> None:
        """Receive and digest everything waiting on the links (within about ``budget``
        seconds a link; ``count_budget``: :meth:`~firmware_bridge.link.MavLink.poll`'s)."""
        v = self.vehicle
        for msg in self.link.poll(budget, count_budget):
            known = v.vehicle is not None
            v.digest(msg, self.link.last_source)
            if not known and v.vehicle is not None and v.vehicle_address is not None:
                self.link.lock_peer(v.vehicle_address)
        if v.timesync_requests:
            self._answer_timesync()
        if self.setpoint_link is not None:
            for msg in self.setpoint_link.poll(budget, count_budget):
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self._digest_setpoint(msg)

    def receive_for(self, timeout: float) -> None:
        """Wait ``timeout`` seconds on the links, digesting what arrives as it arrives
        (:meth:`poll`, its budget the time left): the flight loop's wait between its prepare
        and its tick (:class:`~rtalloc.rt.realtime.FixedRateLoop`'s ``idle``), so that the
        tick's own poll finds only what came in its last moments (on PX4's onboard link the
        slowest 1 % of ticks had taken a burst of about 9 datagrams each, against 0.7 for the
        others, and the poll was half of their compute). Sleeps instead where there is nothing
        to wait on (a link being reopened, a descriptor beyond ``select``'s range) or what woke
        the wait gave nothing to read (a hang-up)."""
        clock = time.perf_counter
        end = clock() + timeout
        links = [self.link] if self.setpoint_link is None else [self.link, self.setpoint_link]
        while (left := end - clock()) > 0.0:
            fds = [fd for fd in (link.fileno() for link in links) if fd is not None]
            try:
                ready = select.select(fds, [], [], left)[0] if fds else None
            except (OSError, ValueError):  # closed under us, or beyond FD_SETSIZE
                ready = None
            if ready is None:
                time.sleep(max(end - clock(), 0.0))
                return
            if ready:
                before = sum(link.counters["rx_bytes"] for link in links)
                self.poll(max(end - clock(), 0.0), count_budget=False)
                if sum(link.counters["rx_bytes"] for link in links) == before:
                    time.sleep(max(end - clock(), 0.0))
                    return

    def _answer_timesync(self) -> None:
        """Answer the vehicle's TIMESYNC requests at once, as MAVLink specifies (``tc1`` = our
        time [ns], ``ts1`` = the request's): PX4 takes an answer only within 10 ms of its
        request. At most :data:`~firmware_bridge.budget.TIMESYNC_ANSWERS_PER_S` a second
        (PX4 asks ten a second until it has converged; fewer on a budgeted link), so a forged
        flood of requests cannot fill the uplink."""
        requests, now = self.vehicle.timesync_requests, self.now()
        answered = self._timesync_answered
        most = budget.TIMESYNC_ANSWERS_PER_S
        if self.link.capacity is not None:
            most = budget.TIMESYNC_ANSWERS_BUDGETED
        while answered and answered[0] < now - 1.0:
            answered.popleft()
        while requests and len(answered) < most:
            self.link.mav.timesync_send(max(int(now * 1e9), 1), requests.popleft())
            answered.append(now)
            self.count("timesync_answers")
        requests.clear()  # beyond the rate: dropped (a late answer would mislead the vehicle)

    def _digest_setpoint(self, msg: Any) -> None:
        mask = int(msg.type_mask)
        vals = (msg.afx, msg.afy, msg.afz)
        if (mask & ACCEL_ONLY_MASK) != ACCEL_ONLY_MASK or mask & _ACCEL_FIELDS:
            self.count("rejected_setpoints")
            return
        if not all(math.isfinite(v) and abs(v) < 50.0 for v in vals):
            self.count("rejected_setpoints")
            return
        self.setpoint_accel = frames.ned_to_world(*vals)
        self.setpoint_time = self.now()

    # -- waiting --------------------------------------------------------------------------------
    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Poll (heartbeat; the setpoint stream :attr:`stream` while it is set) until
        ``predicate()`` or ``timeout``; returns early when a stop is requested."""
        end = self.now() + timeout
        while True:
            self.poll()
            self.heartbeat()
            if predicate():
                return True
            if self.now() >= end or self.aborting():
                return predicate()
            if self.stream is not None:
                if callable(self.stream):
                    self.stream()
                else:
                    self.setpoints.send_level(idle=self.stream == "idle")
                time.sleep(self.period)
            else:
                time.sleep(0.01)

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> bool:
        self.event(f"waiting for {what}")
        return self.wait(predicate, timeout)

    def close(self) -> None:
        self.link.close()
        if self.setpoint_link is not None:
            self.setpoint_link.close()

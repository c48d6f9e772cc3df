"""How old the vehicle's state is, and how often it comes.

A sample's *age* is the time since the vehicle measured it: its ``time_boot_ms`` on the
vehicle's clock against our clock now. The vehicle's clock is mapped onto ours as
``T(v) = rate * v + offset`` (our time at which the vehicle's clock read ``v``): both the offset
and the **rate** are estimated, because a simulator in lockstep keeps the simulation's time
(PX4 SITL: 0.988 vehicle seconds per host second) and a crystal drifts by tens of ppm; with the
rate taken as 1, the error grows with the flight's length. Two kinds of evidence bound the map:

* **TIMESYNC** (the daemon sends ``tc1 = 0, ts1 = our time``; the vehicle answers with
  ``tc1`` = its time at the reply): the reply was made after we sent and before we received it,
  so ``s - rate c <= offset <= r - rate c`` (ArduPilot dates ``tc1`` at the request's estimated
  arrival, up to ``reply_early`` before it). The lower bound makes every age an **upper
  bound**: a queue on the downlink (a saturated radio) shows in full, whatever it was since
  the start.
  The rate is the median of the slopes between the window's replies at least
  :data:`RATE_SPAN` apart, on their send times (which a downlink queue does not move).
* **Arrivals**: a sample arrives after it was measured, so ``offset <= a - rate v``. Samples
  measured after a reply bound what that reply may claim (one claiming the vehicle's clock
  behind what they prove is refused); the window's arrivals cap the offset, so no age is
  negative. Alone (fewer than :data:`MIN_REPLIES` replies), the smallest ``a - rate v`` of the
  segment gives ages that are **lower bounds**: a queue that grows shows, a delay that was there
  from the first sample does not (flagged in :attr:`VehicleClock.source`).

The map is piecewise: a clock that **stalls** (lockstep under load) or **steps** moves the
offset. A reply above the offset by more than :data:`STEP`, or a sample much older on arrival
than the window's youngest, asks for a burst of :data:`MIN_REPLIES` requests at once, so the new
offset is known one round trip later; samples that arrive "before they were measured"
(:data:`CONFIRM_STEP` in a row) prove the replies wrong: they are dropped and requested anew. A
reboot (:meth:`VehicleClock.restart`) starts a new segment once, however many streams see it.

One forged or corrupted reply cannot make state look younger than it is: the offset is the
second largest of the recent replies' lower bounds, and a reply that contradicts the samples or
the other replies is refused and counted.

Memory is bounded whatever the flight's length: the windows are fixed, and distributions are
kept as histograms of 1 ms bins (:class:`Histogram`).
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

__all__ = ["Histogram", "RateMeter", "VehicleClock"]
_WRAP = 1 << 32
#: TIMESYNC requests while the rate is known; faster until then [s].
REQUEST_PERIOD, FIRST_REQUEST_PERIOD = 0.5, 0.25
#: TIMESYNC replies kept for the rate (4 s: a lockstep simulation's rate wanders by a couple
#: of per cent over seconds as the host's load changes; PX4 SIH: 1.01 to 1.025 in one flight).
REPLY_WINDOW = 8
#: The most recent replies whose lower bounds give the offset.
USE = 4
#: Replies needed before ages are upper bounds (one forged reply must not decide).
MIN_REPLIES = 2
#: Slopes between replies at least RATE_SPAN apart needed for a rate [s]; before, a
#: provisional one from replies PROVISIONAL_SPAN apart.
RATE_SPAN, MIN_RATE_SLOPES, PROVISIONAL_SPAN = 1.0, 3, 0.4
#: Rates believed (our seconds per vehicle second); outside, the estimate is refused.
RATE_LIMITS = (0.8, 1.25)
#: How wrong the rate may be, estimated or not (per second of extrapolation).
RATE_SLACK_KNOWN, RATE_SLACK_UNKNOWN = 0.02, 0.05
#: A reply or a sample this far off the offset is a step of the vehicle's clock [s].
STEP = 0.02
#: Samples in a row that arrived "before they were measured" before the replies are dropped.
CONFIRM_STEP = 3
#: A sample this much older on arrival than the window's youngest asks for a burst [s].
SUSPECT = 0.05
#: Bursts of requests at most this often [s].
BURST_PERIOD = 0.5
#: Arrivals kept for the bound on the offset [s].
ARRIVAL_WINDOW = 2.0
#: Without a reply this long, the ages are no longer called upper bounds [s].
REPLY_STALE = 10.0
#: Clock restarts seen by several streams within this long are one reboot [s].
RESTART_MERGE = 5.0
#: Outstanding requests remembered (answers to older ones are ignored), replies awaiting a
#: sample that checks them.
_OUTSTANDING, _PENDING = 8, 4
#: A reply waits this long for a sample measured after it [s].
PENDING_WAIT = 0.1
#: A reply may contradict a sample by this much: the vehicle's clock resolution (a lockstep
#: simulation's time advances in its steps, 4 ms in PX4 SIH) [s].
_TOLERANCE = 0.005
#: After the replies were dropped (a step), the ages still count as bounded this long while a
#: burst of requests finds the new offset [s].
SYNC_GRACE = 1.0


class _Reply(NamedTuple):
    vehicle: float  # the vehicle's time at the reply (tc1) [s]
    sent: float  # our time when the request left [s]
    received: float  # our time when the reply arrived [s]


class Histogram:
    """Counts of values in fixed bins (1 ms up to ``limit`` seconds, the rest in the last bin)."""

    def __init__(self, limit: float = 10.0, resolution: float = 1e-3) -> None:
        self.resolution = resolution
        self.counts = np.zeros(int(limit / resolution) + 1, dtype=np.int64)
        self.n = 0
        self.max = 0.0

    def add(self, value: float) -> None:
        last = len(self.counts) - 1
        if not math.isfinite(value):
            value = math.inf  # NaN: of unknown age, counted as the oldest
        i = last if value >= last * self.resolution else max(int(value / self.resolution), 0)
        self.counts[i] += 1
        self.n += 1
        self.max = max(self.max, value)

    def quantile(self, q: float) -> float:
        """The upper edge of the bin holding quantile ``q`` (NaN when empty)."""
        if self.n == 0:
            return math.nan
        i = int(np.searchsorted(np.cumsum(self.counts), q * self.n))
        return (i + 1) * self.resolution

    def summary_ms(self) -> dict[str, float | int | None]:
        def ms(v: float) -> float | None:
            return round(v * 1e3, 1) if math.isfinite(v) else None

        return {
            "n": self.n,
            "p50_ms": ms(self.quantile(0.5)),
            "p99_ms": ms(self.quantile(0.99)),
            "max_ms": ms(self.max) if self.n else None,
        }


class RateMeter:
    """Arrivals per second over the last ``window`` seconds."""

    def __init__(self, window: float = 1.0) -> None:
        self.window = window
        self._times: deque[float] = deque()

    def arrived(self, now: float) -> None:
        self._times.append(now)
        self._trim(now)

    def rate(self, now: float) -> float:
        self._trim(now)
        return len(self._times) / self.window

    def _trim(self, now: float) -> None:
        t = self._times
        while t and t[0] < now - self.window:
            t.popleft()


class VehicleClock:
    """The vehicle's boot clock on ours (see the module docstring). Times in seconds.

    Parameters
    ----------
    reply_early : float
        How much earlier than the reply was made its ``tc1`` may be [s]: ArduPilot dates it
        at the request's estimated arrival, its last read less the request's nominal length
        at the port's nominal baud (:attr:`firmware_bridge.flavors.Flavor.timesync_early`).
        The reply's lower bound is taken as if the request had left that much earlier, so
        the ages stay upper bounds.
    """

    def __init__(self, reply_early: float = 0.0) -> None:
        if not (math.isfinite(reply_early) and 0.0 <= reply_early < 1.0):
            raise ValueError(f"reply_early must lie in [0, 1) s, got {reply_early!r}")
        self.reply_early = reply_early
        self.counts = {
            "timesync_requests": 0,
            "timesync_replies": 0,
            "timesync_refused": 0,
            "timesync_refused_behind": 0,  # contradicted by a sample measured after it
            "timesync_refused_ahead": 0,  # contradicted by the replies taken
            "clock_resets": 0,
            "clock_steps": 0,
            "clock_rate_refused": 0,
        }
        #: Our seconds per vehicle second (1 until :data:`MIN_RATE_SLOPES` slopes are known).
        self.rate = 1.0
        self.rate_known = False
        self._latest = -math.inf  # the newest time of ours we were told
        self._last_request = -math.inf
        self._last_burst = -math.inf
        self._last_restart = -math.inf
        self._lost_sync_at = -math.inf
        self.reset()

    def reset(self) -> None:
        """Forget the offset (the vehicle's clock restarted). The rate is kept: the same
        vehicle's clock runs at the same rate after a reboot."""
        self._replies: deque[_Reply] = deque(maxlen=REPLY_WINDOW)
        self._pending: deque[_Reply] = deque(maxlen=_PENDING)
        self._outstanding: dict[int, float] = {}
        self._arrivals: deque[tuple[float, float]] = deque()  # (arrived, vehicle s)
        self._arrival_all = math.inf  # the segment's smallest arrival - rate * vehicle
        self._reply_offset = math.nan
        self._anchor = math.nan  # the vehicle time of the reply that gives the offset,
        self._anchor_received = math.nan  # and when it arrived
        self._offset = math.nan
        self._last_reply_at = -math.inf
        self._contradictions = 0
        self._segment = -math.inf  # replies received since then give the rate
        self._burst = MIN_REPLIES
        self._epoch = 0
        self._last_ms: int | None = None

    def restart(self, now: float) -> bool:
        """A stream saw the vehicle's clock restart (a reboot): reset once per reboot, however
        many streams report it (they do within a few samples of each other). True if reset."""
        if now - self._last_restart < RESTART_MERGE:
            return False
        self._last_restart = now
        self.counts["clock_resets"] += 1
        self.reset()
        return True

    def vehicle_seconds(self, ms: int) -> float:
        """``time_boot_ms`` on a continuous scale (the 32-bit wrap unrolled)."""
        ms = int(ms) % _WRAP
        if self._last_ms is not None and ms < self._last_ms - _WRAP // 2:
            self._epoch += 1
        self._last_ms = ms
        return (ms + self._epoch * _WRAP) * 1e-3

    # -- evidence -------------------------------------------------------------------------------
    def due(self, now: float) -> bool:
        """True when a TIMESYNC request should go out now: periodically (faster while the rate
        is unknown), and at once while a burst is wanted (a start, a reset, a suspected step)."""
        period = REQUEST_PERIOD if self.rate_known else FIRST_REQUEST_PERIOD
        return self._burst > 0 or now - self._last_request >= period

    def request(self, now: float) -> int:
        """A TIMESYNC request's ``ts1`` [ns of our clock], remembered until answered."""
        self._note(now)
        ts1 = int(now * 1e9)
        while ts1 in self._outstanding:  # two requests within a nanosecond: keep them apart
            ts1 += 1
        self._outstanding[ts1] = now
        while len(self._outstanding) > _OUTSTANDING:
            del self._outstanding[next(iter(self._outstanding))]
        self._last_request = now
        self._burst = max(self._burst - 1, 0)
        self.counts["timesync_requests"] += 1
        return ts1

    def reply(self, ts1: int, tc1: int, now: float) -> bool:
        """A TIMESYNC answer to an outstanding request of ours: True when taken. It bounds the
        offset once checked against the next sample measured after it (one that arrives after
        it: on a first-in first-out downlink, earlier arrivals were measured earlier), and is
        refused (counted) if it contradicts that sample or the other replies."""
        self._note(now)
        sent = self._outstanding.pop(int(ts1), None)
        if sent is None:
            return False  # not an answer to an outstanding request of ours (or a replay)
        self._pending.append(_Reply(int(tc1) * 1e-9, sent - self.reply_early, now))
        return True

    def arrival(self, vehicle_s: float, now: float) -> None:
        """A sample measured at ``vehicle_s`` arrived ``now``."""
        self._note(now)
        d = now - self.rate * vehicle_s
        self._look_for_step(vehicle_s, d, now)
        if self._arrivals and d > self._arrival_min() + SUSPECT:
            self._want_burst(now)  # much older than the window's youngest: a queue or a stall
        self._push(now, vehicle_s, d)
        for rep in [r for r in self._pending if r.vehicle <= vehicle_s]:
            self._pending.remove(rep)
            self._check(rep, vehicle_s, now)
        for rep in [r for r in self._pending if now - r.received > PENDING_WAIT]:
            self._pending.remove(rep)  # no sample measured after it came (the clock went
            self._check(rep, math.inf, math.inf)  # back): taken, as one reply cannot decide
        self._update()

    # -- the estimate ---------------------------------------------------------------------------
    def _note(self, now: float) -> None:
        if now > self._latest:
            self._latest = now

    def _slack(self, span: float) -> float:
        """How far evidence ``span`` vehicle seconds apart may disagree: the clock's resolution
        and what an uncertain rate makes of the span."""
        return _TOLERANCE + (RATE_SLACK_KNOWN if self.rate_known else RATE_SLACK_UNKNOWN) * span

    def _check(self, rep: _Reply, vehicle_s: float, arrived: float) -> bool:
        """Take ``rep`` unless it contradicts the sample measured at ``vehicle_s`` (after it)
        or the replies already taken."""
        lo, hi = rep.sent - self.rate * rep.vehicle, rep.received - self.rate * rep.vehicle
        behind = False
        if math.isfinite(vehicle_s):  # the sample proves otherwise
            behind = lo > arrived - self.rate * vehicle_s + self._slack(vehicle_s - rep.vehicle)
        ahead = False
        if len(self._replies) >= MIN_REPLIES:
            ahead = hi < self._reply_offset - self._slack(abs(rep.vehicle - self._anchor))
        if behind or ahead:
            self.counts["timesync_refused"] += 1
            why = "timesync_refused_behind" if behind else "timesync_refused_ahead"
            self.counts[why] += 1
            return False
        before = self._reply_offset
        self._replies.append(rep)
        self._last_reply_at = rep.received
        self.counts["timesync_replies"] += 1
        self._estimate_rate()
        self._update()
        if math.isfinite(before) and lo > before + STEP:  # the clock fell behind (a stall)
            self._segment = rep.received  # slopes across the jump are not the rate
            self._want_burst(rep.received)
        return True

    def _look_for_step(self, vehicle_s: float, d: float, now: float) -> None:
        """Samples that arrived before the replies say they were measured: after
        :data:`CONFIRM_STEP` in a row the vehicle's clock stepped ahead; the replies go."""
        ro = self._reply_offset
        if not math.isfinite(ro):
            return
        if d >= ro - STEP - self._slack(abs(vehicle_s - self._anchor)):
            self._contradictions = 0
            return
        self._contradictions += 1
        if self._contradictions >= CONFIRM_STEP:
            self.counts["clock_steps"] += 1
            self._lost_sync_at = now
            self.rate_known = False  # a wrong rate looks like a step too: estimate it anew
            self._replies.clear()
            self._pending.clear()
            self._reply_offset = math.nan
            self._contradictions = 0
            self._want_burst(now, force=True)

    def _want_burst(self, now: float, force: bool = False) -> None:
        if force or now - self._last_burst >= BURST_PERIOD:
            self._last_burst = now
            self._burst = MIN_REPLIES

    def _push(self, now: float, vehicle_s: float, d: float) -> None:
        """Keep the window's arrivals that may become its smallest ``arrived - rate * vehicle``
        (a monotone queue: the front is the window's minimum)."""
        a, rate = self._arrivals, self.rate
        while a and a[-1][0] - rate * a[-1][1] >= d:
            a.pop()
        a.append((now, vehicle_s))
        while a[0][0] < now - ARRIVAL_WINDOW:
            a.popleft()
        self._arrival_all = min(self._arrival_all, d)

    def _arrival_min(self) -> float:
        """The window's smallest ``arrived - rate * vehicle`` among samples measured since the
        reply that gives the offset (earlier ones bound the map before a stall, not after)."""
        anchor, since = self._anchor, self._anchor_received
        for t, v in self._arrivals:
            if not (v < anchor or t < since):  # NaN (no anchor): the whole window
                return t - self.rate * v
        t, v = self._arrivals[-1]
        return t - self.rate * v

    def _estimate_rate(self) -> None:
        """The median of the slopes between replies at least :data:`RATE_SPAN` apart (each
        paired with the nearest such earlier one), on their send times, which a downlink queue
        does not move: one step or one bad reply spoils a few slopes, not the median. Until
        :data:`MIN_RATE_SLOPES` such slopes exist, a provisional rate from replies at least
        :data:`PROVISIONAL_SPAN` apart (``rate_known`` stays False)."""
        tries = [(RATE_SPAN, MIN_RATE_SLOPES)]
        if not self.rate_known:  # one slope decides only until a rate is known
            tries.append((PROVISIONAL_SPAN, 1))
        for span, needed in tries:
            slopes = self._slopes(span)
            if len(slopes) >= needed:
                break
        else:
            return
        rate = float(np.median(slopes))
        if not RATE_LIMITS[0] <= rate <= RATE_LIMITS[1]:
            self.counts["clock_rate_refused"] += 1
            return
        self.rate_known = self.rate_known or span == RATE_SPAN
        if rate != self.rate:
            self.rate = rate
            self._rebuild_arrivals()

    def _slopes(self, span: float) -> list[float]:
        reps = [r for r in self._replies if r.received >= self._segment]
        slopes = []
        j = 0
        for k in range(1, len(reps)):
            while j + 1 < k and reps[k].vehicle - reps[j + 1].vehicle >= span:
                j += 1
            dv = reps[k].vehicle - reps[j].vehicle
            if dv >= span:
                slopes.append((reps[k].sent - reps[j].sent) / dv)
        return slopes

    def _rebuild_arrivals(self) -> None:
        """The monotone queue again at the new rate (the samples it had dropped as dominated
        at the old rate differ by a rate change times the window: negligible)."""
        kept = list(self._arrivals)
        self._arrivals.clear()
        self._arrival_all = math.inf
        for t, v in kept:
            self._push(t, v, t - self.rate * v)

    def _update(self) -> None:
        if len(self._replies) >= MIN_REPLIES:
            recent = sorted(
                (r.sent - self.rate * r.vehicle, r.vehicle, r.received)
                for r in list(self._replies)[-USE:]
            )
            self._reply_offset, self._anchor, self._anchor_received = recent[-2]  # one forged
            # reply cannot decide
            cap = self._arrival_min() if self._arrivals else math.inf
            self._offset = min(self._reply_offset, cap)
        else:
            self._reply_offset = self._anchor = self._anchor_received = math.nan
            self._offset = self._arrival_all if math.isfinite(self._arrival_all) else math.nan

    # -- what they say --------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        """Ages are upper bounds: enough consistent replies, the newest one recent."""
        return len(self._replies) >= MIN_REPLIES and (
            self._latest - self._last_reply_at <= REPLY_STALE
        )

    @property
    def bounded(self) -> bool:
        """Synced, or a step dropped the replies less than :data:`SYNC_GRACE` ago (a burst of
        requests is then out; the ages meanwhile are the arrivals' lower bounds)."""
        return self.synced or self._latest - self._lost_sync_at <= SYNC_GRACE

    @property
    def source(self) -> str:
        if self.synced:
            return "timesync"
        if len(self._replies) >= MIN_REPLIES:
            return f"timesync, unanswered for {self._latest - self._last_reply_at:.0f} s"
        return "arrival history (lower bound)"

    def offset_low(self) -> float:
        """The offset used for ages, ``our time - rate * vehicle time`` (NaN before any
        evidence): the second largest of the recent replies' lower bounds, capped by the
        window's arrivals; the segment's arrivals alone while fewer replies are known."""
        return self._offset

    def round_trip(self) -> float:
        """The shortest TIMESYNC round trip in the window [s] (NaN without replies)."""
        rtt = min((r.received - r.sent for r in self._replies), default=math.nan)
        return rtt - self.reply_early

    def age(self, vehicle_s: float, now: float) -> float:
        """Age now of a sample measured at ``vehicle_s`` (inf without any evidence)."""
        self._note(now)
        o = self._offset
        return now - (self.rate * vehicle_s + o) if math.isfinite(o) else math.inf

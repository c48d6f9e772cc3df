"""How old the vehicle's state is, and how often it comes.

A sample's *age* is the time since the vehicle measured it: its ``time_boot_ms`` on the
vehicle's clock against our clock now. The two clocks differ by an unknown offset ``o``
(our time = vehicle time + ``o``, drift neglected over the window kept). Two kinds of evidence
bound it:

* **TIMESYNC** (the daemon sends ``tc1 = 0, ts1 = our time``; the vehicle answers with
  ``tc1`` = its time at the reply): the reply was made after we sent and before we received it,
  so ``s - v <= o <= r - v``. The lower bound makes every age an **upper bound**: a queue on
  the downlink (a saturated radio) shows in full, whatever it was since the start.
* **Arrival history**: a sample arrives after it was measured, so ``o <= a - v`` for every
  sample. With the smallest ``a - v`` seen, ages are **lower bounds**: a queue that grows shows,
  a delay that was there from the first sample does not. Used (and flagged) only while fewer
  than :data:`MIN_REPLIES` TIMESYNC replies are known.

One forged or corrupted reply cannot make state look younger than it is: the bound used is the
second largest of the window's replies, and a reply that contradicts the arrivals (claims the
vehicle's clock behind what samples proved) is refused and counted.

Memory is bounded whatever the flight's length: the windows are fixed, and distributions are
kept as histograms of 1 ms bins (:class:`Histogram`).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["Histogram", "RateMeter", "VehicleClock"]
_WRAP = 1 << 32
#: TIMESYNC replies kept (about one a second: half a minute, short against clock drift).
REPLY_WINDOW = 30
#: Replies needed before ages are upper bounds (one forged reply must not decide).
MIN_REPLIES = 2
#: Outstanding requests remembered (answers to older ones are ignored).
_OUTSTANDING = 8
#: A reply may contradict the arrival bound by this much (the vehicle's clock resolution) [s].
_TOLERANCE = 0.002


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
    """The vehicle's boot clock on ours (see the module docstring). Times in seconds."""

    def __init__(self) -> None:
        self.counts = {"timesync_replies": 0, "timesync_refused": 0, "clock_resets": 0}
        self.reset()

    def reset(self) -> None:
        """Forget the offset (the vehicle rebooted: its clock restarted)."""
        self._replies: deque[tuple[float, float]] = deque(maxlen=REPLY_WINDOW)  # (lo, hi)
        self._outstanding: dict[int, float] = {}
        self._arrival_hi = math.inf
        self._offset = math.nan
        self._epoch = 0
        self._last_ms: int | None = None

    def vehicle_seconds(self, ms: int) -> float:
        """``time_boot_ms`` on a continuous scale (the 32-bit wrap unrolled)."""
        ms = int(ms) % _WRAP
        if self._last_ms is not None and ms < self._last_ms - _WRAP // 2:
            self._epoch += 1
        self._last_ms = ms
        return (ms + self._epoch * _WRAP) * 1e-3

    # -- evidence -------------------------------------------------------------------------------
    def request(self, now: float) -> int:
        """A TIMESYNC request's ``ts1`` [ns of our clock], remembered until answered."""
        ts1 = int(now * 1e9)
        self._outstanding[ts1] = now
        while len(self._outstanding) > _OUTSTANDING:
            del self._outstanding[next(iter(self._outstanding))]
        return ts1

    def reply(self, ts1: int, tc1: int, now: float) -> bool:
        """A TIMESYNC answer: True when it was ours and consistent (then it bounds the offset)."""
        sent = self._outstanding.pop(int(ts1), None)
        if sent is None:
            return False  # not an answer to an outstanding request of ours (or a replay)
        v = int(tc1) * 1e-9
        lo, hi = sent - v, now - v
        behind = lo > self._arrival_hi + _TOLERANCE  # the samples proved the clock is not
        ahead = bool(self._replies) and hi < self._offset - _TOLERANCE  # the replies proved it
        if behind or ahead:
            self.counts["timesync_refused"] += 1
            return False
        self._replies.append((lo, hi))
        self.counts["timesync_replies"] += 1
        self._update()
        return True

    def arrival(self, vehicle_s: float, now: float) -> None:
        """A sample measured at ``vehicle_s`` arrived ``now``."""
        d = now - vehicle_s
        if d < self._arrival_hi:
            self._arrival_hi = d
            self._update()

    def _update(self) -> None:
        if len(self._replies) >= MIN_REPLIES:
            lows = sorted(lo for lo, _ in self._replies)
            self._offset = min(lows[-2], self._arrival_hi)
        else:
            self._offset = self._arrival_hi if math.isfinite(self._arrival_hi) else math.nan

    # -- what they say --------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        return len(self._replies) >= MIN_REPLIES

    @property
    def source(self) -> str:
        return "timesync" if self.synced else "arrival history (lower bound)"

    def offset_low(self) -> float:
        """The offset used for ages: the second largest TIMESYNC lower bound, or the arrival
        bound while not synced (NaN before any evidence)."""
        return self._offset

    def round_trip(self) -> float:
        """The shortest TIMESYNC round trip in the window [s] (NaN without replies)."""
        return min((hi - lo for lo, hi in self._replies), default=math.nan)

    def age(self, vehicle_s: float, now: float) -> float:
        """Age now of a sample measured at ``vehicle_s`` (inf without any evidence)."""
        o = self._offset
        return now - (vehicle_s + o) if math.isfinite(o) else math.inf

"""The state's age against a vehicle clock at another rate, that steps, stalls or reboots
(:class:`firmware_bridge.state_age.VehicleClock`, Python; the clock from
:class:`firmware_bridge.sitl.clock.ClockModel`, which the SITL peer uses too).

A small discrete-event link: the vehicle sends a sample every 10 ms (stamped with its clock's
milliseconds at sending, so the true age is the time since it was sent), the downlink delays it
by ``down`` plus a queue, and TIMESYNC requests go up when :meth:`VehicleClock.due` says so,
are answered by the vehicle's clock ``up`` later (or after a stall) and come down the same
downlink. The daemon's tick (20 ms) reads the newest sample's age against the truth.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from firmware_bridge.flavors import ARDUPILOT
from firmware_bridge.sitl.clock import ClockModel
from firmware_bridge.state_age import VehicleClock

TICK, SAMPLE = 0.02, 0.01


@dataclass
class Flight:
    model: ClockModel
    duration: float = 20.0
    up: float = 0.004
    down: float = 0.006
    jitter: float = 0.002
    queue: Callable[[float], float] = lambda t: 0.0  # downlink queue [s] at host time t
    forged: list[tuple[float, float]] = field(default_factory=list)  # (t, claimed ahead [s])
    seed: int = 0
    #: The vehicle dates its answers this much before it makes them (ArduPilot: at the
    #: request's estimated arrival), and the estimator allows for this much [s].
    dated_early: float = 0.0
    reply_early: float = 0.0
    #: out: host time, estimated age, true age of the newest sample at each tick
    rows: list[tuple[float, float, float]] = field(default_factory=list)

    def fly(self) -> VehicleClock:
        rng = np.random.default_rng(self.seed)
        clock = VehicleClock(self.reply_early)
        events: list[tuple[float, int, str, tuple[float, ...]]] = []
        n = 0

        def push(t: float, kind: str, *data: float) -> None:
            nonlocal n
            n += 1
            heapq.heappush(events, (t, n, kind, data))

        def downlink(t: float) -> float:
            return t + self.down + self.jitter * rng.random() + self.queue(t)

        m = self.model
        t_s = 0.0
        while t_s < self.duration:  # the vehicle's samples (none while it stands still)
            if not m.stalled(t_s):
                push(downlink(t_s), "sample", t_s, int(m.vehicle(t_s) * 1000))
            t_s = round(t_s + SAMPLE, 9)
        forged = sorted(self.forged)
        newest: tuple[float, float] | None = None  # (sent, vehicle s)
        t = 0.0
        while t < self.duration:
            while events and events[0][0] <= t:
                at, _, kind, data = heapq.heappop(events)
                if kind == "sample":
                    v = clock.vehicle_seconds(int(data[1]))
                    clock.arrival(v, at)
                    if newest is None or data[0] > newest[0]:
                        newest = (data[0], v)
                elif kind == "reply":
                    clock.reply(int(data[0]), int(data[1]), at)
            while clock.due(t):
                ts1 = clock.request(t)
                if forged and forged[0][0] <= t:  # an attacker who saw ts1 answers first
                    _, ahead = forged.pop(0)
                    tc1 = int((m.vehicle(t + self.up) - ahead) * 1e9)
                    clock.reply(ts1, tc1, t + 0.001)
                    continue
                answered = t + self.up
                while m.stalled(answered):
                    answered += 0.001
                tc1 = m.vehicle(answered) - self.dated_early
                push(downlink(answered), "reply", ts1, int(tc1 * 1e9))
            if newest is not None:
                self.rows.append((t, clock.age(newest[1], t), t - newest[0]))
            t = round(t + TICK, 9)
        return clock

    def errors(self, after: float = 3.0) -> np.ndarray:
        """Estimated minus true age at each tick after ``after`` seconds (synced by then)."""
        r = np.array([row for row in self.rows if row[0] >= after])
        return r[:, 1] - r[:, 2]


#: An age may read below the truth by the millisecond resolution of time_boot_ms (scaled by
#: the rate), and above it by the uplink delay plus this [s].
BELOW, ABOVE = 0.0015, 0.005


def _assert_upper_bound_within(f: Flight, err: np.ndarray) -> None:
    assert err.min() >= -BELOW, f"an age below the truth by {-err.min() * 1e3:.2f} ms"
    assert err.max() <= f.up + f.jitter + ABOVE, f"an age above by {err.max() * 1e3:.2f} ms"


def test_answers_dated_before_the_request_left_are_allowed_for() -> None:
    """ArduPilot dates its answer at the request's estimated arrival, 2.6 ms before it (its
    nominal 30 bytes at 115,200 baud) on a link where bytes take no time (SITL's TCP port), so
    a fast answer claims a time before the request left. With the flavor's allowance
    (``reply_early``) the ages stay upper bounds and no answer is refused; without it they
    read younger than the truth."""
    early = ARDUPILOT.timesync_early
    assert early == pytest.approx(30 * 10 / 115_200)
    fast = {"up": 0.0005, "jitter": 0.0005, "dated_early": early, "duration": 30.0}
    f = Flight(ClockModel(1.0), reply_early=early, **fast)
    clock = f.fly()
    _assert_upper_bound_within(f, f.errors())
    assert clock.counts["timesync_refused"] == 0 and clock.synced
    assert clock.round_trip() == pytest.approx(0.0065, abs=0.001)  # up + down, not + early
    bare = Flight(ClockModel(1.0), **fast)
    bare.fly()
    assert bare.errors().min() < -BELOW


@pytest.mark.parametrize("early", [-0.001, math.nan, math.inf, 1.0])
def test_an_allowance_outside_0_to_1_s_is_refused(early: float) -> None:
    with pytest.raises(ValueError, match="reply_early"):
        VehicleClock(early)


@pytest.mark.parametrize("rate", [0.95, 0.988, 1.0, 1.012, 1.05])
def test_ages_hold_for_a_vehicle_clock_at_another_rate(rate: float) -> None:
    """PX4 SIH ran 0.988 here; the old estimator (rate taken as 1) drifted 12 ms a second."""
    f = Flight(ClockModel(rate), duration=60.0)
    clock = f.fly()
    _assert_upper_bound_within(f, f.errors())
    assert clock.synced and clock.rate_known
    assert clock.rate == pytest.approx(1.0 / rate, rel=2e-4)
    assert clock.counts["timesync_refused"] == 0 and clock.counts["clock_steps"] == 0
    perfect = Flight(ClockModel(1.0), duration=60.0)
    perfect.fly()
    # the same ages as against a perfect clock, to within a few milliseconds
    assert abs(np.median(f.errors()) - np.median(perfect.errors())) < 0.003


@pytest.mark.parametrize("ppm", [-100.0, 100.0])
def test_a_crystal_100_ppm_off_over_a_simulated_hour(ppm: float) -> None:
    """The old arrival bound never expired: +0.1 ms a second, +180 ms after half an hour."""
    f = Flight(ClockModel(1.0 + ppm * 1e-6), duration=3600.0)
    f.fly()
    err = f.errors()
    _assert_upper_bound_within(f, err)
    late = f.errors(after=3500.0)
    assert late.max() <= f.up + f.jitter + ABOVE  # no growth with the flight's length


@pytest.mark.parametrize("rate", [0.95, 1.0, 1.05])
@pytest.mark.parametrize("step", [0.5, -0.3])
def test_a_step_of_the_vehicle_clock(rate: float, step: float) -> None:
    """After a step, the ages are right again within 0.2 s; before and after, as always;
    ahead (a step forward), no age is negative meanwhile."""
    f = Flight(ClockModel(rate, steps=((10.0, step),)), duration=20.0)
    clock = f.fly()
    rows = np.array(f.rows)
    t, err = rows[:, 0], rows[:, 1] - rows[:, 2]
    settled = (t >= 3.0) & ~((t >= 10.0) & (t < 10.2))
    _assert_upper_bound_within(f, err[settled])
    assert rows[t >= 3.0, 1].min() >= 0.0
    assert clock.synced
    if step > 0:
        assert clock.counts["clock_steps"] == 1


@pytest.mark.parametrize("rate", [0.95, 0.988, 1.05])
def test_a_200_ms_stall_reads_as_the_gap_it_is_and_no_longer(rate: float) -> None:
    """A lockstep simulation stands still 200 ms: no sample comes (the true age grows), then
    the clock runs on 200 ms behind. The estimate is never above the worst true age of the
    stall, and right again within 0.1 s of the stall's end."""
    f = Flight(ClockModel(rate, stalls=((10.0, 0.2),)), duration=20.0)
    clock = f.fly()
    rows = np.array(f.rows)
    t, err = rows[:, 0], rows[:, 1] - rows[:, 2]
    settled = (t >= 3.0) & ~((t >= 10.0) & (t < 10.3))
    _assert_upper_bound_within(f, err[settled])
    assert err[t >= 3.0].min() >= -BELOW
    worst_true = rows[(t >= 10.0) & (t < 10.3), 2].max()
    assert rows[t >= 3.0, 1].max() <= worst_true + f.up + f.jitter + ABOVE
    assert clock.synced and clock.counts["timesync_refused"] <= 1


@pytest.mark.parametrize("rate", [0.95, 0.988, 1.0, 1.012, 1.05])
def test_a_queue_that_grows_is_caught_at_every_rate(rate: float) -> None:
    """A downlink queue growing 0.1 s per second from t = 10 s to 0.3 s (a saturated radio):
    the age crosses the 0.25 s bound within 0.25 s of the true age crossing it."""
    bound = 0.25
    f = Flight(ClockModel(rate), duration=16.0, queue=lambda t: min(max(t - 10.0, 0.0) * 0.1, 0.3))
    f.fly()
    rows = np.array(f.rows)
    true_cross = rows[rows[:, 2] > bound, 0].min()
    seen = rows[rows[:, 1] > bound, 0].min()
    assert seen - true_cross <= 0.25
    assert rows[-1, 1] >= 0.3  # and the whole queue shows


@pytest.mark.parametrize("ahead", [-5.0, -0.05, -0.004, 0.004, 0.5])
def test_one_forged_timesync_reply_changes_no_age(ahead: float) -> None:
    """A forged answer to our request (the attacker saw its ts1) claiming the vehicle's clock
    behind (negative: state would look younger) or ahead, once in a flight: the ages are those
    of the same flight without it, to within the link's jitter."""
    base = Flight(ClockModel(0.988), duration=15.0)
    base.fly()
    f = Flight(ClockModel(0.988), duration=15.0, forged=[(8.0, ahead)])
    f.fly()
    diff = np.array(f.rows)[:, 1] - np.array(base.rows)[:, 1]
    assert np.abs(diff[np.array(f.rows)[:, 0] >= 3.0]).max() <= f.jitter + 0.0005


def test_without_any_reply_ages_are_lower_bounds_and_say_so() -> None:
    clock = VehicleClock()
    for k in range(100):
        clock.arrival(k * 0.01 + 5.0, k * 0.01 + 2.5 + 5.0)  # a queue of 2.5 s from the start
    assert not clock.synced and clock.source.startswith("arrival history")
    assert clock.age(5.99, 5.99 + 2.5) < 0.01  # blind to it: a lower bound
    assert clock.due(6.0)  # and it keeps asking


def test_replies_that_stop_make_the_clock_unsynced() -> None:
    f = Flight(ClockModel(1.0), duration=5.0)
    clock = f.fly()
    assert clock.synced
    clock.age(0.0, 5.0 + 11.0)  # eleven seconds later, no reply since
    assert not clock.synced and clock.source.startswith("timesync, unanswered")


def test_a_reboot_seen_by_two_streams_resets_once() -> None:
    clock = VehicleClock()
    assert clock.restart(10.0) and not clock.restart(10.05)
    assert clock.counts["clock_resets"] == 1
    assert clock.due(10.05)  # a burst of requests after the reset
    assert clock.restart(10.0 + 6.0)  # a second reboot later is one more


def test_clock_model() -> None:
    m = ClockModel(0.5 + 0.5, steps=((2.0, 1.0),), stalls=((1.0, 0.5),))
    assert m.vehicle(0.5) == pytest.approx(0.5)
    assert m.stalled(1.2) and not m.stalled(1.6)
    assert m.vehicle(1.4) == pytest.approx(1.0)
    assert m.vehicle(3.0) == pytest.approx(2.5 + 1.0)
    with pytest.raises(ValueError):
        ClockModel(3.0)
    assert not math.isnan(m.vehicle(1e6))


def test_a_reboot_through_the_state_filter_resets_once_and_resyncs() -> None:
    """The vehicle reboots: 2 s of silence, then both streams' time stamps start again from
    about 0 and TIMESYNC answers come from the new clock. The state filter re-anchors each
    stream after 3 consistent samples; the clock resets once (not once per stream); until two
    answers of the new clock are taken the ages are not called bounded (the daemon would not
    arm, or would fail safe after its grace); then they are right again (StateFilter, Python)."""
    from firmware_bridge.link import mavlink2 as M
    from firmware_bridge.vehicle import StateFilter

    now = [0.0]
    v = StateFilter(lambda: now[0])

    def heard(msg):
        msg._header = M.MAVLink_header(msg.id, srcSystem=1, srcComponent=1)  # the vehicle's
        v.digest(msg)

    heard(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, 12, 0, 0, 0, 3))
    boot = [1000.0]  # host time of the vehicle's boot, minus its first clock reading

    def vehicle_ms(t: float) -> int:
        return int((t - boot[0]) * 1000)

    def fly(until: float, answer: bool = True) -> None:
        while now[0] < until:
            now[0] = round(now[0] + 0.01, 6)
            t = now[0]
            ms = vehicle_ms(t - 0.005)  # measured 5 ms ago
            heard(M.MAVLink_local_position_ned_message(ms, 0, 0, -1, 0, 0, 0))
            heard(M.MAVLink_attitude_quaternion_message(ms, 1, 0, 0, 0, 0, 0, 0, [0] * 4))
            if v.clock.due(t):
                ts1 = v.clock.request(t)
                if answer:  # answered 2 ms later, received 2 ms after that
                    now[0] = t + 0.004
                    heard(M.MAVLink_timesync_message(int((t + 0.002 - boot[0]) * 1e9), ts1))
                    now[0] = t

    boot[0] = -1000.0  # up for 1000 s already
    fly(5.0)
    assert v.clock.synced and abs(v.state_age() - 0.005) < 0.005
    now[0] += 2.0  # the reboot: silence
    boot[0] = now[0] - 0.5  # its clock reads 0.5 s when it speaks again
    fly(now[0] + 0.05, answer=False)  # the streams re-anchor: one reset, not two
    assert v.clock.counts["clock_resets"] == 1
    assert not v.clock.synced  # nothing of the new clock answered yet
    fly(now[0] + 2.0)
    assert v.clock.counts["clock_resets"] == 1
    assert v.clock.synced and v.clock.bounded
    assert abs(v.state_age() - 0.005) < 0.005, v.state_age()

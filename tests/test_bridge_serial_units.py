"""firmware_bridge below the e2e level, for serial links: the link budget, the state's age
(TIMESYNC and arrival history), frames split at every byte over a pseudo-terminal, a device that
vanishes, and the serial options' bad input. Python only (no native code involved)."""

from __future__ import annotations

import math
import os
import pty
import random
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge import budget
from firmware_bridge.cli import main
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.state_age import Histogram, RateMeter, VehicleClock
from firmware_bridge.transports import serial as serial_transport
from firmware_bridge.vehicle import StateFilter

M = mavlink2
KEY = bytes(range(32))


# -- the budget --------------------------------------------------------------------------------
def _packed_length(msg) -> int:
    mav = M.MAVLink(None, 1, 1)
    return len(msg.pack(mav))


def test_wire_sizes_are_the_largest_packed_frames() -> None:
    """The budget's sizes match frames packed with every field non-zero (extensions included),
    and MAVLink 2's zero truncation only ever makes a frame shorter."""
    full = {
        M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: M.MAVLink_set_attitude_target_message(
            1, 1, 1, 7, [1.0, 0.1, 0.1, 0.1], 0.1, 0.1, 0.1, 0.5
        ),
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: M.MAVLink_local_position_ned_message(
            1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0
        ),
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: M.MAVLink_attitude_quaternion_message(
            1, 1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, [1.0, 1.0, 1.0, 1.0]
        ),
        M.MAVLINK_MSG_ID_TIMESYNC: M.MAVLink_timesync_message(2**62 + 1, 2**62 + 1),
    }
    for msg_id, msg in full.items():
        assert budget.wire_size(msg_id) == _packed_length(msg), msg.get_type()
    zero = M.MAVLink_attitude_quaternion_message(1, 1.0, 0, 0, 0, 0, 0, 0, [0.0] * 4)
    assert _packed_length(zero) < budget.wire_size(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
    # The figures of ../shared/mavlink-notes.md: 51 bytes per setpoint, 2.55 kB/s at 50 Hz.
    assert budget.wire_size(M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET) == 51
    assert budget.wire_size(M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, signed=True) == 64


def test_budget_at_57600_slows_the_state_streams_and_says_what_the_loop_sees() -> None:
    b = budget.plan(5760.0, 0.8, 50.0, 10.0, vehicle_sends=2450.0)
    assert b.refusal is None
    assert b.state_rate_hz == pytest.approx(50.0 / 3)  # 25 Hz does not fit beside 2.45 kB/s
    assert b.ticks_per_sample == 3
    assert b.downlink_need <= 0.8 * 5760.0 < 2450.0 + budget.state_need(25.0, False)
    assert "each sample used for 3 loop tick(s), 60 ms apart" in b.describe()
    fast = budget.plan(92160.0, 0.8, 50.0, 10.0, vehicle_sends=2450.0)
    assert fast.state_rate_hz == 50.0 and fast.refusal is None


def test_budget_refusals_carry_their_numbers() -> None:
    up = budget.plan(960.0, 0.8, 50.0, 10.0)  # 9,600 baud
    assert up.refusal == (
        "50 Hz setpoints need 2.68 kB/s, the link carries 0.96 kB/s (0.77 kB/s usable at a "
        "80% margin): lower the rate or raise the baud"
    )
    down = budget.plan(5760.0, 0.8, 50.0, 10.0, vehicle_sends=4100.0)
    assert down.refusal is not None and down.state_rate_hz == 0.0
    assert "position and attitude at 10 Hz" in down.refusal
    assert "the link carries 5.76 kB/s" in down.refusal
    assert "the vehicle already sends 4.10 kB/s" in down.refusal
    slow_loop = budget.plan(None, 0.8, 5.0, 10.0)
    assert slow_loop.refusal is not None and "below min_state_rate" in slow_loop.refusal


def test_budget_weighs_frame_loss_against_the_age_bound() -> None:
    """At 30 % frame loss the state would often be older than 0.25 s: refused with the
    expectation; a few percent leave the fast rate; no capacity: the loop rate, loss still
    weighed."""
    lossy = budget.plan(5760.0, 0.8, 50.0, 10.0, 1700.0, frame_loss=0.3, max_state_age=0.25)
    assert lossy.refusal is not None and "loses 30.0% of the vehicle's frames" in lossy.refusal
    risk = budget.old_state_risk(25.0, 0.3, 0.25)
    assert risk == pytest.approx((1 - 0.7**2) ** 5)
    assert f"about every {1.0 / (25.0 * risk):.3g} s" in lossy.refusal
    ok = budget.plan(11520.0, 0.8, 50.0, 10.0, 2450.0, frame_loss=0.05, max_state_age=0.25)
    assert ok.refusal is None and ok.state_rate_hz == 50.0
    udp = budget.plan(None, 0.8, 50.0, 10.0, frame_loss=0.0, max_state_age=0.25)
    assert udp.state_rate_hz == 50.0 and udp.capacity is None
    assert budget.plan(None, 0.8, 50.0, 10.0, frame_loss=0.6, max_state_age=0.25).refusal


class _Bytes:
    """A byte stream already received (the transport interface, in memory)."""

    is_stream, capacity = True, None

    def __init__(self, data: bytes) -> None:
        self.data, self.at = data, 0

    def receive(self) -> tuple[bytes, None] | None:
        if self.at >= len(self.data):
            return None
        self.at += 4096
        return self.data[self.at - 4096 : self.at], None

    def write(self, data: bytes) -> bool:
        return True

    def close(self) -> None:
        pass


def _through_a_bursty_line(periods: int, burst_bytes: float | None, share: float):
    """A vehicle's frames over ``periods`` state periods (position, attitude and two more per
    period, the period's number in each state sample) through a line that flips ``share`` of
    its bytes (tests/serial_rig.py, in bursts of ``burst_bytes`` on average), read by a
    :class:`MavLink`: the link, the periods whose sample arrived whole, the frames per period."""
    from serial_rig import ByteErrors

    mav = M.MAVLink(None, 1, 1)
    frames = []

    def pack(msg) -> bytes:
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256  # as send() does
        return frame

    for k in range(periods):
        frames += [
            pack(M.MAVLink_local_position_ned_message(k, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)),
            pack(M.MAVLink_attitude_quaternion_message(k, 1.0, 0.0, 0.0, 0.0, 0.1, 0.1, 0.1)),
            pack(M.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 0, 80, 0, 0, 0, 0, 0, 0)),
            pack(M.MAVLink_vfr_hud_message(1.0, 1.0, 90, 50, 3.0, 0.1)),
        ]
    line, _, _ = ByteErrors(0.0, share, random.Random(5), burst_bytes).garble(b"".join(frames))
    link = MavLink("udpin:127.0.0.1:0", 255, 190)
    link.transport.close()
    link.transport = _Bytes(line)
    seen: dict[str, set[int]] = {"LOCAL_POSITION_NED": set(), "ATTITUDE_QUATERNION": set()}
    while link.transport.at < len(line):
        for msg in link.poll(1.0):
            if msg.get_type() in seen:
                seen[msg.get_type()].add(msg.time_boot_ms)
    whole = seen["LOCAL_POSITION_NED"] & seen["ATTITUDE_QUATERNION"]
    return link, np.array([k in whole for k in range(periods)]), 4


def _runs_of_missing(arrived: np.ndarray, n: int) -> float:
    """Share of periods that start ``n`` periods in a row without a sample."""
    missing = (~arrived).astype(int)
    in_a_row = np.convolve(missing, np.ones(n, dtype=int), mode="valid")
    return float(np.mean(in_a_row == n))


def test_periodic_spells_fall_at_their_spacing_whatever_the_chunking() -> None:
    """The rig's periodic spells (tests/serial_rig.py): 2 % of the bytes in spells of exactly
    500, one every 25,000 bytes, the same bytes hit however the line's bytes are cut into
    reads; so any 25,000 bytes in a row hold exactly 500 bad ones. A share of 0 and a
    missing burst length are refused."""
    from serial_rig import ByteErrors

    data = bytes(100_000)
    whole, _, flipped = ByteErrors(0.0, 0.02, random.Random(1), 500.0, True).garble(data)
    chunked = ByteErrors(0.0, 0.02, random.Random(1), 500.0, True)
    parts = [chunked.garble(data[i : i + 37])[0] for i in range(0, len(data), 37)]
    assert b"".join(parts) == whole and flipped == 2000
    bad = np.flatnonzero(np.frombuffer(whole, dtype=np.uint8))
    assert bad[0] == 24_500 and bad[-1] == 99_999
    assert np.array_equal(np.unique(bad // 25_000), np.arange(4))  # one spell per spacing
    in_window = np.convolve(np.frombuffer(whole, dtype=np.uint8) != 0, np.ones(25_000), "valid")
    assert in_window.min() == in_window.max() == 500
    lost, _, _ = ByteErrors(0.01, 0.01, random.Random(1), 500.0, True).garble(data)
    assert 98_000 < len(lost) < 99_000  # about half of each spell lost, the rest flipped
    for bad_args in ((0.0, 0.0, 500.0), (0.0, 0.02, None)):
        with pytest.raises(ValueError, match="periodic"):
            ByteErrors(*bad_args[:2], random.Random(1), bad_args[2], True)


def test_the_budget_weighs_losses_that_come_in_bursts() -> None:
    """The same share of bad bytes, in bursts of about 250 bytes (a fade; a frame is about 50),
    loses fewer frames but in runs: five state periods in a row without a sample (the state
    past 0.25 s at 25 Hz) then happen about every hundred periods, which independent loss of
    the same share of frames would make a once-in-millions event. The link measures the runs
    from the sequence gaps, and the budget's chance is then at least half what the line did
    (the budget must not promise what does not get through) and at most ten times it
    (measured: 1.1e-2 against 3.5e-3; the chain's runs are memoryless in frames, a burst's
    are not, so it errs on the safe side); with independent byte errors the runs are single
    frames and the chance is the independent one."""
    rate, age, n = 25.0, 0.25, 5  # n = floor(0.25 * 25) - 1 periods in a row
    link, arrived, per_period = _through_a_bursty_line(20000, 250.0, 0.02)
    key = (1, 1)
    got, lost, runs = link.frames_from[key], link.lost_from[key], link.loss_runs_from[key]
    p, run = lost / (got + lost), lost / runs
    assert 0.01 < p < 0.05 and run > 3.0, (p, run)  # bursts: several frames per gap
    line = _runs_of_missing(arrived, n)
    predicted = budget.old_state_risk(rate, p, age, run, per_period * rate)
    independent = budget.old_state_risk(rate, p, age)
    assert line > 1e-3, line  # about once in a thousand periods or more: a real risk
    assert line / 2 <= predicted <= 10 * line, (predicted, line)
    assert independent < line / 100, (independent, line)  # the old formula's blind spot
    # The budget refuses what independent loss would have let fly (at 25 Hz on this line).
    lossy = budget.plan(5760.0, 0.8, 25.0, 10.0, 1700.0, frame_loss=p, max_state_age=age)
    assert lossy.refusal is None
    bursty = budget.plan(5760.0, 0.8, 25.0, 10.0, 1700.0, frame_loss=p, max_state_age=age,
                         loss_run=run, frame_rate=per_period * rate)  # fmt: skip
    assert bursty.refusal is not None and f"in runs of {run:.2g}" in bursty.refusal

    link, arrived, per_period = _through_a_bursty_line(20000, None, 0.002)
    got, lost, runs = link.frames_from[key], link.lost_from[key], link.loss_runs_from[key]
    p, run = lost / (got + lost), lost / runs
    assert run < 1.2, run  # independent errors: single frames
    assert budget.old_state_risk(rate, p, age, run, per_period * rate) == pytest.approx(
        budget.old_state_risk(rate, p, age), rel=0.05
    )


def test_loss_correlation_is_the_share_for_independent_loss_and_grows_with_the_run() -> None:
    p = 0.1
    assert budget.loss_correlation(p, 1.0 / (1.0 - p), 5.0) == pytest.approx(p)
    assert budget.loss_correlation(p, 1.0, 5.0) == pytest.approx(p)  # shorter: independent
    assert budget.loss_correlation(0.0, 10.0, 1.0) == 0.0
    runs = [budget.loss_correlation(p, r, 4.0) for r in (2.0, 5.0, 10.0, 50.0)]
    assert runs == sorted(runs) and runs[-1] < 1.0
    apart = [budget.loss_correlation(p, 10.0, m) for m in (1.0, 4.0, 16.0, 64.0)]
    assert apart == sorted(apart, reverse=True) and apart[-1] == pytest.approx(p, abs=0.01)


def test_command_attempts_grow_with_loss_within_bounds() -> None:
    assert budget.command_attempts(0.0, 3) == 3
    assert budget.command_attempts(0.1, 3) == 5  # 19 % of round trips fail: 0.19^5 < 1e-3
    assert 0.19**5 < budget.COMMAND_RISK < 0.19**4
    assert budget.command_attempts(0.3, 3) == budget.MAX_COMMAND_ATTEMPTS
    assert budget.command_attempts(0.99, 3) == budget.MAX_COMMAND_ATTEMPTS


# -- the state's age ---------------------------------------------------------------------------
class _Vehicle:
    """A vehicle clock at ``offset`` from ours, a downlink ``delay`` and an uplink ``up``."""

    def __init__(self, offset: float, up: float, delay: float) -> None:
        self.offset, self.up, self.delay = offset, up, delay

    def ms(self, t: float) -> int:  # its time_boot_ms at our time t
        return int((t - self.offset) * 1000)

    def timesync(self, clock: VehicleClock, t: float) -> tuple[int, int, float]:
        ts1 = clock.request(t)
        tc1 = int((t + self.up - self.offset) * 1e9)
        return ts1, tc1, t + self.up + self.delay


def test_timesync_makes_ages_upper_bounds_even_for_a_queue_from_the_start() -> None:
    """A downlink that was 2.5 s late from the first sample (a saturated radio): arrivals alone
    cannot see it, TIMESYNC does; the age is never below the truth and above it by at most the
    uplink delay."""
    veh = _Vehicle(offset=-1234.5, up=0.01, delay=2.5)
    clock = VehicleClock()
    for k in range(40):
        t = 100.0 + 0.02 * k
        clock.arrival(clock.vehicle_seconds(veh.ms(t)), t + veh.delay)
    arrival_age = clock.age(clock.vehicle_seconds(veh.ms(100.78)), 100.78 + veh.delay)
    assert clock.source.startswith("arrival history") and arrival_age < 0.01  # blind to it
    for k in range(3):
        ts1, tc1, r = veh.timesync(clock, 101.0 + k)
        assert clock.reply(ts1, tc1, r)
        clock.arrival(clock.vehicle_seconds(veh.ms(r)), r + veh.delay)  # checks the reply
    assert clock.synced and clock.source == "timesync"
    measured = 105.0
    age = clock.age(clock.vehicle_seconds(veh.ms(measured)), measured + veh.delay)
    assert veh.delay - 0.001 <= age <= veh.delay + veh.up + 0.002
    assert clock.round_trip() == pytest.approx(veh.up + veh.delay)


def test_timesync_refuses_what_one_bad_packet_could_do() -> None:
    veh = _Vehicle(offset=-50.0, up=0.005, delay=0.005)
    clock = VehicleClock()

    def answered(ts1: int, tc1: int, r: float) -> int:
        """The reply, then the next sample (measured after it), which checks it."""
        taken = clock.counts["timesync_replies"]
        assert clock.reply(ts1, tc1, r)
        clock.arrival(clock.vehicle_seconds(veh.ms(r)), r + veh.delay)
        return clock.counts["timesync_replies"] - taken

    clock.arrival(clock.vehicle_seconds(veh.ms(10.0)), 10.0 + veh.delay)
    assert not clock.reply(123456789, 1, 10.1)  # not an outstanding request of ours
    ts1, tc1, r = veh.timesync(clock, 10.2)
    assert answered(ts1, tc1, r) == 1
    assert not clock.reply(ts1, tc1, r)  # replayed
    ts1, tc1, r = veh.timesync(clock, 10.3)
    assert answered(ts1, tc1, r) == 1
    genuine = clock.offset_low()
    # A reply with our ts1 but claiming the vehicle's clock 5 s behind (state would look 5 s
    # younger) contradicts the next sample: refused.
    ts1, tc1, r = veh.timesync(clock, 10.4)
    assert answered(ts1, tc1 - int(5e9), r) == 0
    assert clock.counts["timesync_refused"] == 1
    # One that stays within the sample's bound still cannot decide: the second largest counts.
    ts1, tc1, r = veh.timesync(clock, 10.5)
    assert answered(ts1, tc1 - int(4e6), r) == 1
    assert clock.offset_low() == pytest.approx(genuine, abs=2e-3)


def test_vehicle_clock_unrolls_the_32_bit_wrap_and_resets() -> None:
    clock = VehicleClock()
    assert clock.vehicle_seconds((1 << 32) - 10) == pytest.approx(((1 << 32) - 10) / 1e3)
    assert clock.vehicle_seconds(5) == pytest.approx(((1 << 32) + 5) / 1e3)
    clock.reset()
    assert clock.vehicle_seconds(5) == pytest.approx(0.005)
    assert math.isinf(clock.age(1.0, 2.0))  # no evidence yet


def _local_position(ms: int) -> object:
    return M.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)


def test_state_filter_age_and_rate_from_the_vehicle_stamps() -> None:
    """The filter ages position and attitude from their own stamps; the rarer stream sets the
    rate; a reboot of the vehicle (stamps jump back and persist) resets the clock."""
    t = [0.0]
    f = StateFilter(lambda: t[0])
    f.vehicle = (1, 1)
    mav = M.MAVLink(None, 1, 1)

    def deliver(msg: object) -> None:
        msg.pack(mav)  # sets the header (source ids)
        f.digest(msg)

    for k in range(30):
        t[0] = 1.0 + 0.02 * k
        ms = 5000 + 20 * k - 300  # measured 0.3 s before it arrives
        deliver(_local_position(ms))
        if k % 2 == 0:
            q = M.MAVLink_attitude_quaternion_message(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            deliver(q)
    assert f.state_rate() == pytest.approx(15.0, abs=1.0)  # attitude came every other sample
    assert f.state_age() == pytest.approx(0.02, abs=0.002)  # arrival history: lower bound
    for k in range(3):
        t[0] = 2.0 + 0.02 * k
        deliver(_local_position(20 + 20 * k))
    assert f.clock.counts["clock_resets"] == 1


def test_histogram_and_rate_meter() -> None:
    h = Histogram(limit=1.0)
    for v in [0.0105] * 98 + [0.2, math.nan]:
        h.add(v)
    s = h.summary_ms()
    assert s["n"] == 100 and s["p50_ms"] == 11.0 and s["p99_ms"] == 201.0
    assert s["max_ms"] is None or math.isinf(h.max)  # NaN counts as infinitely old
    r = RateMeter(window=1.0)
    for k in range(25):
        r.arrived(0.04 * k)
    assert r.rate(0.96) == 25.0 and r.rate(5.0) == 0.0


# -- frames over a pseudo-terminal ---------------------------------------------------------------
@pytest.fixture
def pty_link(tmp_path: Path):
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = tmp_path / "ttyTEST"
    path.symlink_to(os.ttyname(slave))
    os.close(slave)
    links: list[MavLink] = []

    def open_link(key: bytes | None = None) -> MavLink:
        link = MavLink(str(path), 1, 191, baud=57600, signing_key=key)
        links.append(link)
        return link

    yield master, open_link, path
    for link in links:
        link.close()
    os.close(master)


def _signer() -> object:
    mav = M.MAVLink(None, 1, 1)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    return mav


def _signed_frame(mav: object, msg_id: str) -> bytes:
    if msg_id == "setpoint":
        msg = M.MAVLink_set_attitude_target_message(1, 1, 191, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    else:
        msg = M.MAVLink_local_position_ned_message(7, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
    return bytes(msg.pack(mav))


def _poll_until(link: MavLink, timeout: float = 1.0) -> list:
    end = time.monotonic() + timeout
    got: list = []
    while time.monotonic() < end and not got:
        got = link.poll()
        time.sleep(0.001)
    return got


@pytest.mark.parametrize("kind", ["setpoint", "position"])
def test_a_signed_frame_split_at_every_byte_arrives_once(pty_link, kind: str) -> None:
    """Header, payload, CRC and the 13-byte signature: wherever the line splits the frame (and
    however long the pause), it is decoded exactly once with its signature accepted."""
    master, open_link, _ = pty_link
    link = open_link(KEY)
    mav = _signer()
    n = len(_signed_frame(mav, kind))
    assert n > 13 + 12
    for cut in range(1, n):
        frame = _signed_frame(mav, kind)  # a new sequence number and signature each time
        os.write(master, frame[:cut])
        assert link.poll() == []  # nothing yet, nothing lost
        time.sleep(0.001)
        os.write(master, frame[cut:])
        got = _poll_until(link)
        assert len(got) == 1, cut
        if kind == "position":
            assert got[0].get_type() == "LOCAL_POSITION_NED" and got[0].z == -3.0
    assert link.counters["bad_signature"] == 0 and link.counters["bad_frame"] == 0
    assert link.counters["received"] == n - 1


def test_garbage_between_frames_on_a_byte_stream_costs_no_valid_frame(pty_link) -> None:
    master, open_link, _ = pty_link
    link = open_link()
    rng = random.Random(3)
    mav = M.MAVLink(None, 1, 1)
    sent = 0
    for k in range(40):
        os.write(master, bytes(rng.randrange(256) for _ in range(rng.randrange(30))))
        os.write(master, _local_position(k + 1).pack(mav))
        sent += 1
    got: list = []
    end = time.monotonic() + 2.0
    while time.monotonic() < end and len(got) < sent:
        got.extend(m for m in link.poll() if m.get_type() == "LOCAL_POSITION_NED")
        time.sleep(0.002)
    assert len(got) == sent  # a garbage run may start with 0xFD: resynchronised, nothing lost
    assert link.counters["bad_frame"] > 0


def test_a_vanished_device_is_a_lost_link_that_comes_back(pty_link) -> None:
    """The node disappears (USB unplugged): writes fail quietly and are counted, nothing
    raises, and the port reopens on its own once a device is at the path again."""
    _master, open_link, path = pty_link
    link = open_link()
    assert link.serial is not None and link.capacity == 5760.0
    path.unlink()
    end = time.monotonic() + 2.0
    while time.monotonic() < end and link.counters["serial_disconnect"] == 0:
        link.poll()
        time.sleep(0.01)
    assert link.counters["serial_disconnect"] == 1
    link.mav.heartbeat_send(6, 8, 0, 0, 4)
    assert link.counters["send_error"] >= 1
    master2, slave2 = pty.openpty()
    tty.setraw(slave2)
    path.symlink_to(os.ttyname(slave2))
    os.close(slave2)
    try:
        end = time.monotonic() + 3.0
        while time.monotonic() < end and link.counters["serial_connect"] == 0:
            link.poll()
            time.sleep(0.01)
        assert link.counters["serial_connect"] == 1
        os.write(master2, _local_position(9).pack(M.MAVLink(None, 1, 1)))
        assert [m.time_boot_ms for m in _poll_until(link)] == [9]
    finally:
        os.close(master2)


# -- bad input: one line, exit 2, nothing sent -------------------------------------------------
@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--baud", "fast"], "--baud"),
        (["--baud", "10"], "--baud"),
        (["--baud", "57600.5"], "--baud"),
        (["--link-capacity", "0"], "--link-capacity"),
    ],
)
def test_bad_serial_options_are_one_line_and_exit_2(capsys, tmp_path, args, expect) -> None:
    assert main(["run", "--connect", str(tmp_path / "tty"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert expect in err[-1] and "Traceback" not in "\n".join(err)


def test_a_missing_device_is_one_line_and_exit_2(capsys, tmp_path) -> None:
    code = main(["run", "--connect", str(tmp_path / "ttyUSB9"), "--log-dir", str(tmp_path / "l")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ttyUSB9" in err[0] and "no such device" in err[0], err


def test_a_device_without_permission_names_the_dialout_group(capsys, monkeypatch, tmp_path):
    """Tests run as root here, so the EACCES of a real device is injected where pyserial
    would raise it."""
    import serial

    def refuse(*_a, **_k):
        raise serial.SerialException(13, "could not open port: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "Serial", refuse)
    dev = tmp_path / "ttyACM0"
    dev.touch()
    code = main(["run", "--connect", str(dev), "--log-dir", str(tmp_path / "l")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dialout" in err[0] and "ttyACM0" in err[0], err
    with pytest.raises(serial_transport.SerialOpenError, match="dialout"):
        serial_transport.SerialTransport(str(dev), 57600, __import__("collections").Counter())

"""The daemon's view of the vehicle: one bad frame may not poison it (spoofed time stamps,
absurd positions), reboots and the 49-day wrap are handled, commands are judged on fresh state."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from firmware_bridge.link import mavlink2
from firmware_bridge.vehicle import CONFIRM_SAMPLES, Commander, StampFilter, StateFilter

M = mavlink2


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def msg(kind: str, src=(1, 1), **fields):
    m = SimpleNamespace(**fields)
    m.get_type = lambda: kind
    m.get_srcSystem = lambda: src[0]
    m.get_srcComponent = lambda: src[1]
    return m


def heartbeat(armed: bool = False, mode: int = 0):
    base = M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    return msg("HEARTBEAT", type=M.MAV_TYPE_QUADROTOR, base_mode=base, custom_mode=mode)


def position(ms: int, x: float = 0.0, z: float = -1.0):
    return msg("LOCAL_POSITION_NED", time_boot_ms=ms, x=x, y=0.0, z=z, vx=0.0, vy=0.0, vz=0.0)


@pytest.fixture
def vehicle():
    clock = Clock()
    v = StateFilter(clock)
    v.digest(heartbeat())
    return v, clock


def fly(v, clock, ms0: int, n: int, dt: float = 0.02, x0: float = 0.0):
    """n genuine samples at 50 Hz from time stamp ms0, moving 0.1 m/s in x."""
    for k in range(n):
        clock.t += dt
        v.digest(position((ms0 + round(1000 * dt * (k + 1))) % 2**32, x=x0 + 0.1 * dt * k))


def test_one_spoofed_time_stamp_cannot_make_genuine_samples_stale(vehicle) -> None:
    v, clock = vehicle
    fly(v, clock, 10_000, 20)
    v.digest(position(0xFFFFFFFF, x=0.0))  # the spoof: newest possible time stamp
    before = v.state.position_time
    fly(v, clock, 10_400, 20)
    assert v.state.position_time > before
    # The spoof alone was refused (modulo 2^32 it is "behind"); no genuine sample was.
    assert v.counts["stale_state"] + v.counts["implausible_time"] == 1


def test_reboot_re_anchors_after_consistent_samples(vehicle) -> None:
    v, clock = vehicle
    fly(v, clock, 500_000, 20)
    fly(v, clock, 100, CONFIRM_SAMPLES + 5)  # the autopilot rebooted: time stamps from ~0
    assert v.counts["stale_state"] == CONFIRM_SAMPLES - 1  # refused until confirmed
    assert v.state.position_time == pytest.approx(clock.t)


def test_49_day_wrap_is_seamless(vehicle) -> None:
    v, clock = vehicle
    fly(v, clock, 2**32 - 200, 30)  # crosses 0xFFFFFFFF -> 0
    assert v.counts["stale_state"] == 0 and v.counts["implausible_time"] == 0
    assert v.state.position_time == pytest.approx(clock.t)


def test_absurd_and_jumping_positions_are_refused(vehicle) -> None:
    v, clock = vehicle
    fly(v, clock, 1000, 10)
    good = v.state.position
    clock.t += 0.02
    v.digest(position(1220, x=1e30))  # the 1e30 m position once flown at full tilt
    clock.t += 0.02
    v.digest(position(1240, x=80.0))  # a single 80 m jump in 20 ms
    assert v.state.position == good
    assert v.counts["implausible_state"] == 2
    fly(v, clock, 1260, 5, x0=good[0])
    assert v.state.position[0] == pytest.approx(good[0], abs=0.05)


def test_a_persistent_jump_is_accepted_as_an_estimator_reset(vehicle) -> None:
    events: list[str] = []
    clock = Clock()
    v = StateFilter(clock, on_event=events.append)
    v.digest(heartbeat())
    fly(v, clock, 1000, 10)
    fly(v, clock, 1200, 10, x0=5.0)
    assert v.state.position[0] == pytest.approx(5.0, abs=0.05)
    assert v.counts["position_reset"] == 1 and any("jumped" in e for e in events)


def test_other_senders_and_ground_stations_are_not_the_vehicle(vehicle) -> None:
    v = vehicle[0]
    gcs = msg("HEARTBEAT", src=(255, 190), type=M.MAV_TYPE_GCS, base_mode=128, custom_mode=5)
    v.digest(gcs)
    other = msg("LOCAL_POSITION_NED", src=(2, 1), time_boot_ms=5, x=9.0, y=0.0, z=0.0,
                vx=0.0, vy=0.0, vz=0.0)  # fmt: skip
    v.digest(other)
    assert v.vehicle == (1, 1) and v.state.position is None


def test_stamp_filter_orders_without_trusting_one_sample() -> None:
    f = StampFilter()
    assert f.accept(1000, 0.0) is None
    assert f.accept(1020, 0.02) is None
    assert f.accept(1010, 0.03) == "stale"
    assert f.accept(10**9, 0.04) == "implausible_time"
    assert f.accept(1060, 0.06) is None


class ScriptedVehicle:
    """A link whose vehicle answers every COMMAND_LONG with ``result`` after 10 ms and sends a
    heartbeat (armed) 0.8 s later; ``waits`` records every wait's timeout."""

    def __init__(self, v: StateFilter, clock: Clock, result: int | None) -> None:
        self.v, self.clock, self.result = v, clock, result
        self.sent: list[int] = []
        self.waits: list[float] = []
        self.mav = SimpleNamespace(command_long_send=self._command)
        self.pending: list[tuple[float, object]] = []

    def _command(self, ts, tc, cmd, conf, *p) -> None:
        self.sent.append(cmd)
        if self.result is not None:
            ack = msg("COMMAND_ACK", command=cmd, result=self.result)
            self.pending.append((self.clock.t + 0.01, ack))
        self.pending.append((self.clock.t + 0.8, heartbeat(armed=True)))

    def wait(self, predicate, timeout: float) -> bool:
        self.waits.append(timeout)
        end = self.clock.t + timeout
        while True:
            due = [m for t, m in self.pending if t <= self.clock.t]
            self.pending = [(t, m) for t, m in self.pending if t > self.clock.t]
            for m in due:
                self.v.digest(m)
            if predicate():
                return True
            if self.clock.t >= end:
                return False
            self.clock.t += 0.005


@pytest.mark.parametrize("result", [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, None])
def test_a_command_with_no_visible_effect_is_confirmed_by_its_ack_alone(vehicle, result) -> None:
    v, clock = vehicle
    link = ScriptedVehicle(v, clock, result)
    cmd = Commander(link, v, link.wait, ack_timeout=1.0, confirm_timeout=2.5)  # type: ignore[arg-type]
    out = cmd.command("interval", M.MAV_CMD_SET_MESSAGE_INTERVAL, (32, 2e4), effect=None)
    if result == M.MAV_RESULT_ACCEPTED:
        # Done on the ACK, 10 ms after sending: no wait for the next heartbeat (up to 1 s).
        assert out.confirmed and out.attempts == 1 and link.waits == [1.0]
        assert clock.t < 0.05
    elif result == M.MAV_RESULT_DENIED:
        assert not out.confirmed and out.attempts == 1 and "DENIED" in out.describe()
    else:  # never acknowledged: every attempt sent, none confirmed (a heartbeat is no ACK)
        assert not out.confirmed and link.sent == [M.MAV_CMD_SET_MESSAGE_INTERVAL] * 3
        assert "no COMMAND_ACK" in out.describe()


def test_a_command_with_an_effect_waits_for_a_heartbeat_after_its_ack(vehicle) -> None:
    v, clock = vehicle
    link = ScriptedVehicle(v, clock, M.MAV_RESULT_ACCEPTED)
    cmd = Commander(link, v, link.wait)  # type: ignore[arg-type]
    out = cmd.command("arm", M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), effect=lambda: v.state.armed)
    assert out.confirmed and out.attempts == 1
    assert clock.t >= 0.8  # judged on the heartbeat sent after the ACK, not on the ACK

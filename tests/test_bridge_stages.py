"""The daemon's stages tested alone, without a vehicle or a network: the setpoint guard
(:class:`~firmware_bridge.setpoints.SetpointSender`) and the state check
(:class:`~firmware_bridge.state_check.StateCheck`), each against fakes of what it is given.
Python only."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from firmware_bridge.config import BridgeConfig
from firmware_bridge.setpoints import SetpointSender
from firmware_bridge.state_check import STATE_STEADY_TIME, StateCheck
from rtalloc import AllocationBounds, QuadParams


class _Mav:
    def __init__(self) -> None:
        self.sent: list[tuple] = []
        self.positions: list[tuple] = []

    def set_attitude_target_send(self, *args) -> None:
        self.sent.append(args)

    def send_attitude_target(self, t_ms, ts, tc, mask, q, rates, thrust) -> None:
        """``MavLink.send_attitude_target``, recorded in pymavlink's argument order."""
        self.sent.append((t_ms, ts, tc, mask, list(q), *rates, thrust))

    def set_position_target_local_ned_send(self, *args) -> None:
        self.positions.append(args)


def _sender(clock: list[float]) -> tuple[SetpointSender, _Mav]:
    mav = _Mav()
    state = SimpleNamespace(attitude=(0.0, 0.0, 0.3), position=(1.0, 2.0, 3.0))
    vehicle = SimpleNamespace(state=state)
    commander = SimpleNamespace(target=lambda: (1, 1))
    counts = {"setpoints_sent": 0, "unsafe_setpoints": 0}
    link = SimpleNamespace(mav=mav, send_attitude_target=mav.send_attitude_target)
    s = SetpointSender(link, vehicle, commander, QuadParams(), counts,
                       lambda: clock[0])  # fmt: skip
    s.use_hover(0.5)
    s.bounds = AllocationBounds.paper()
    return s, mav


@pytest.mark.parametrize(
    "bad",
    [
        (math.nan, 0.0, 0.0, 15.0),
        (0.0, math.inf, 0.0, 15.0),
        (0.5, 0.0, 0.0, 15.0),
        (0.0, 0.0, 0.0, 1e6),
        (0.0, 0.0, 0.0, -1.0),
    ],
    ids=["nan roll", "inf pitch", "roll beyond Table II", "U1 beyond bounds", "negative U1"],
)
def test_the_setpoint_guard_sends_level_hover_for_what_is_unsafe(bad) -> None:
    s, mav = _sender([1.0])
    assert not s.send_attitude(*bad)
    (args,) = mav.sent
    q, thrust = args[4], args[8]
    assert thrust == 0.5 and s.counts["unsafe_setpoints"] == 1  # the hover throttle
    assert math.isclose(sum(v * v for v in q), 1.0) and abs(q[1]) < 1e-12 and abs(q[2]) < 1e-12


def test_the_setpoint_guard_sends_a_good_setpoint_as_asked() -> None:
    s, mav = _sender([1.0])
    hover = QuadParams().hover_thrust
    assert s.send_attitude(0.1, -0.1, 0.3, hover)
    (args,) = mav.sent
    assert args[8] == pytest.approx(0.5) and s.counts["unsafe_setpoints"] == 0
    assert s.counts["setpoints_sent"] == 1


def test_setpoint_gaps_count_from_the_arm_command_and_in_flight_only() -> None:
    clock = [0.0]
    s, _ = _sender(clock)
    hover = QuadParams().hover_thrust
    for t, stage, armed in [(0.0, "pre-stream", False), (0.5, "pre-stream", False),
                            (0.52, "arming", True), (0.9, "arming", True),
                            (0.92, "flying", True), (0.95, "flying", True)]:  # fmt: skip
        clock[0], s.stage, s.arm_sent = t, stage, armed
        s.send_attitude(0.0, 0.0, 0.3, hover)
    assert s.max_gap[0] == pytest.approx(0.38) and s.max_gap[1] == "arming"
    assert s.gaps_in_flight.summary_ms()["n"] == 2  # 20 ms and 30 ms, in flight
    s.securing = True
    clock[0] = 0.97
    s.send_attitude(0.0, 0.0, 0.3, hover)
    clock[0] = 5.0  # LAND has taken over: no gap counts
    s.send_attitude(0.0, 0.0, 0.3, hover)
    assert s.max_gap[0] == pytest.approx(0.38)


class _Clock:
    def __init__(self) -> None:
        self.source, self.bounded = "timesync", True
        self.counts = {"timesync_replies": 5, "timesync_refused": 0}


def _check(age: list[float], rate: list[float], now: list[float]) -> StateCheck:
    vehicle = SimpleNamespace(state_age=lambda: age[0], state_rate=lambda: rate[0], clock=_Clock())
    session = SimpleNamespace(vehicle=vehicle, config=BridgeConfig(), now=lambda: now[0])
    return StateCheck(session)  # type: ignore[arg-type]


def test_the_state_check_names_each_problem_with_its_values() -> None:
    age, rate, now = [0.3], [1.0], [0.0]
    c = _check(age, rate, now)
    problem = c.problem()
    assert problem is not None
    assert "state 0.300 s old (bound 0.25 s; age by timesync)" in problem
    assert "state at 1.0 Hz" in problem
    age[0], rate[0] = 0.02, 50.0
    assert c.problem() is None
    c.session.vehicle.clock.bounded = False
    assert "state age not bounded" in (c.problem() or "")


def test_the_state_must_be_usable_without_a_break_before_it_counts_as_steady() -> None:
    age, rate, now = [0.02], [50.0], [0.0]
    c = _check(age, rate, now)
    assert not c.steady(STATE_STEADY_TIME)
    now[0] = 1.5
    assert not c.steady(STATE_STEADY_TIME)
    age[0] = 0.4  # one old sample: the count starts again
    assert not c.steady(STATE_STEADY_TIME) and "0.400 s old" in c.trouble
    age[0] = 0.02
    now[0] = 2.5
    assert not c.steady(STATE_STEADY_TIME)
    now[0] = 4.5
    assert c.steady(STATE_STEADY_TIME)


def test_a_position_target_goes_out_in_ned_with_the_yaw_held() -> None:
    """The reference (paper frame, z up) as SET_POSITION_TARGET_LOCAL_NED: NED axes, the
    position, velocity and acceleration used, the yaw rate ignored, the heading as NED yaw."""
    from firmware_bridge.link import mavlink2 as M

    s, mav = _sender([2.5])
    assert s.send_position((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.5, -0.5, 1.0), 0.3)
    (args,) = mav.positions
    ms, _ts, _tc, frame, mask = args[:5]
    assert ms == 2500 and frame == M.MAV_FRAME_LOCAL_NED
    assert mask == M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert args[5:14] == (1.0, -2.0, -3.0, 0.1, -0.2, -0.3, 0.5, 0.5, -1.0)
    assert args[14] == pytest.approx(-0.3) and args[15] == 0.0
    assert s.counts == {"setpoints_sent": 1, "unsafe_setpoints": 0}


@pytest.mark.parametrize(
    "bad",
    [
        ((math.nan, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0),
        ((0.0, 0.0, 1.0), (0.0, math.inf, 0.0), (0.0, 0.0, 0.0), 0.0),
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.nan),
        ((2.0e4, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0),
        ((0.0, 0.0, 1.0), (60.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0),
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 25.0), 0.0),
    ],
    ids=["nan position", "inf velocity", "nan yaw", "far", "fast", "hard acceleration"],
)
def test_an_unsafe_position_target_is_a_hold_where_the_vehicle_is(bad) -> None:
    s, mav = _sender([1.0])
    assert not s.send_position(*bad)
    (args,) = mav.positions
    assert args[5:14] == (1.0, -2.0, -3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # where it is, still
    assert args[14] == pytest.approx(-0.3)  # its own heading
    assert s.counts["unsafe_setpoints"] == 1


def test_an_unsafe_position_target_without_a_position_to_hold_at_sends_nothing() -> None:
    s, mav = _sender([1.0])
    s.vehicle.state.position = None
    assert not s.send_position((math.nan, 0.0, 1.0), (0.0,) * 3, (0.0,) * 3, 0.0)
    assert mav.positions == [] and s.counts["unsafe_setpoints"] == 1


def test_the_first_climb_ends_where_the_reference_stops_rising() -> None:
    """ArduCopter's take-off (position targets) goes to the path's height at that time."""
    from firmware_bridge.arming import climb_end
    from rtalloc.sim.trajectory import ScaledTrajectory, paper_trajectory

    assert climb_end(paper_trajectory()) == pytest.approx(12.0, abs=0.05)  # 2 s down, 10 up
    scaled = ScaledTrajectory(paper_trajectory(), 2.0, 0.25)
    assert climb_end(scaled) == pytest.approx(6.0, abs=0.05)
    assert scaled.sample(climb_end(scaled))[2] == pytest.approx(1.25, abs=1e-3)


def test_position_control_refuses_service_mode() -> None:
    from firmware_bridge.daemon import BridgeDaemon
    from firmware_bridge.flavors import PX4

    with pytest.raises(ValueError, match="control 'position'"):
        BridgeDaemon("udpin:127.0.0.1:0", PX4, None, BridgeConfig(control="position"),
                     setpoints_url="udpin:127.0.0.1:0")  # fmt: skip


@pytest.mark.parametrize("tilt", [14.0, 21.0])
def test_the_flight_bounds_hold_roll_and_pitch_to_the_configured_tilt(tilt: float) -> None:
    """Table II's 14 deg by default, or the configured ``tilt_max``; the yaw box stays Table
    II's around the heading, the rate limits Table II's at the loop period, U1 at most what
    normalises to full thrust."""
    from firmware_bridge.flight import Flight

    params = QuadParams()
    session = SimpleNamespace(
        setpoints=SimpleNamespace(hover_fraction=0.5), period=0.02, params=params,
        config=BridgeConfig(tilt_max=tilt),
    )  # fmt: skip
    b = Flight.flight_bounds(SimpleNamespace(session=session), 0.3)  # type: ignore[arg-type]
    paper = AllocationBounds.paper().rescaled(0.02)
    assert b.upper[:2] == pytest.approx([math.radians(tilt)] * 2)
    assert b.lower[:2] == pytest.approx([-math.radians(tilt)] * 2)
    assert b.lower[2] == pytest.approx(0.3 + paper.lower[2])
    assert b.upper[2] == pytest.approx(0.3 + paper.upper[2])
    assert b.upper[3] == pytest.approx(
        min(BridgeConfig().thrust_max_ratio, 2.0) * params.hover_thrust
    )
    assert list(b.rate) == list(paper.rate)
    with pytest.raises(ValueError, match="tilt_max"):
        BridgeConfig(tilt_max=75.0)

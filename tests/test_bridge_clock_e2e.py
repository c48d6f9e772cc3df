"""The daemon against the SITL peer whose clock is not ours (processes, loopback UDP): a rate
of 0.95 and 1.05 (PX4 SIH ran 0.988 here), a stall of the vehicle (a lockstep simulation under
load) in flight, a vehicle that leaves TIMESYNC unanswered. The real SITLs fly the same end to
end (``tests/test_autopilot_sitl.py``); here each clock behaviour is forced."""

from __future__ import annotations

import json

import premise
import pytest
from bridge_rig import HOP, finish

pytestmark = pytest.mark.e2e


def _fly_hop(rig, *peer_args: str, config: str | None = None) -> tuple[int, str, dict]:
    peer, daemon, _, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    _, port, _ = peer("px4", *peer_args)
    extra = ["--trajectory", str(tmp / "hop.csv")]
    if config is not None:
        (tmp / "bridge.toml").write_text(config)
        extra += ["--config", str(tmp / "bridge.toml")]
    d = daemon("px4", f"udpout:127.0.0.1:{port}", *extra)
    code, out = finish(d)
    return code, out, json.loads((tmp / "logs" / "bridge.json").read_text())


@pytest.mark.parametrize("rate", ["0.95", "1.05"])
def test_a_vehicle_clock_at_another_rate_flies_on_true_ages(rig, rate: str) -> None:
    """Before the rate was estimated, 0.988 alone grounded PX4 SITL 15 s into the path."""
    code, out, s = _fly_hop(rig, "--clock-rate", rate)
    assert code == 0, out
    assert s["outcome"] == "trajectory done" and s["failsafe_reason"] is None
    st = s["state"]
    assert st["age_source"] == "timesync" and st["timesync_refused"] == 0
    est, true = st["clock_rate"], 1.0 / float(rate)
    if premise.bounded(
        "clock rate within 0.2 %", abs(est / true - 1) < 2e-3, f"{est} vs {true:.5f}"
    ):
        assert est == pytest.approx(true, rel=2e-3)
    else:
        assert est == pytest.approx(true, rel=1e-2)
    p99 = st["ages_in_flight"]["p99_ms"]
    if premise.bounded("state age p99 < 60 ms at another clock rate", p99 < 60.0, f"{p99} ms"):
        assert p99 < 60.0, st


def test_a_stall_of_the_vehicle_in_flight_is_no_failsafe(rig) -> None:
    """The vehicle stands still 150 ms, twice in flight, and its clock falls 150 ms behind each
    time: a burst of TIMESYNC requests finds the new offset; no step is taken for a queue."""
    code, out, s = _fly_hop(
        rig, "--clock-rate", "0.97", "--clock-stall", "14", "0.15", "--clock-stall", "17", "0.15"
    )
    assert code == 0, out
    assert s["outcome"] == "trajectory done" and s["failsafe_reason"] is None, s["events"][-6:]
    st = s["state"]
    assert st["age_source"] == "timesync" and st["clock_steps"] == 0, st
    worst = st["ages_in_flight"]["max_ms"]
    if premise.bounded("state age max < 250 ms over stalls", worst < 250.0, f"{worst} ms"):
        assert worst < 250.0, st


def test_unanswered_timesync_refuses_to_arm_unless_allowed(rig) -> None:
    code, out, s = _fly_hop(rig, "--no-timesync")
    assert code == 1, out
    assert "state age not bounded" in s["outcome"] and s["vehicle_state"] == "never armed", s
    code, out, s = _fly_hop(rig, "--no-timesync", config="allow_unsynced_clock = true\n")
    assert code == 0, out
    assert s["outcome"] == "trajectory done"
    assert s["state"]["age_source"].startswith("arrival history")


def test_an_estimator_latency_shows_in_the_ages_and_is_flown(rig) -> None:
    """A state 40 ms old when sent, stamped with its own time (as an estimator's output is):
    the ages the daemon measures include the 40 ms (never less: they are upper bounds), and
    the flight is flown."""
    code, out, s = _fly_hop(rig, "--state-latency", "0.04")
    assert code == 0, out
    assert s["outcome"] == "trajectory done" and s["failsafe_reason"] is None
    ages = s["state"]["ages_in_flight"]
    assert ages["p50_ms"] >= 40.0, ages  # upper bounds: never below the latency
    within = ages["p50_ms"] < 80.0 and ages["p99_ms"] < 120.0  # 40 ms, the link, a tick
    if premise.bounded("ages with a 40 ms latency", within, f"{ages}"):
        assert within, ages

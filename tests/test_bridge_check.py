"""``firmware-bridge check`` against the SITL peer in this process (a thread, loopback UDP):
both flavors, a missing hover parameter, nothing at all, ``--apply``, ``--json``. The check must
never arm, never change a mode, and set a parameter only with ``--apply``."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from firmware_bridge.cli import main
from firmware_bridge.flavors import ARDUPILOT, PX4, Flavor
from firmware_bridge.sitl import SitlConfig, SitlPeer

pytestmark = pytest.mark.e2e


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def peer(flavor: Flavor, cfg: SitlConfig | None = None) -> Iterator[tuple[SitlPeer, str]]:
    port = free_port()
    p = SitlPeer([f"udpin:127.0.0.1:{port}"], flavor, cfg)
    thread = threading.Thread(target=p.run, daemon=True)
    thread.start()
    try:
        yield p, f"udpout:127.0.0.1:{port}"
    finally:
        p.stop()
        thread.join(5)


def _check(capsys, *args: str) -> tuple[int, dict]:
    code = main(["check", *args, "--json"])
    return code, json.loads(capsys.readouterr().out)


def _untouched(p: SitlPeer, flavor: Flavor) -> None:
    assert not p.armed and p.custom_mode == flavor.initial_mode
    assert p.notifications_sent == 0  # no arming, no failsafe, no mode change notified


def test_check_of_a_px4_peer_says_what_run_would_do(capsys) -> None:
    with peer(PX4) as (p, url):
        code, r = _check(capsys, "--connect", url)
        _untouched(p, PX4)
    assert code == 0, r["reasons"]
    assert r["would_fly"] and r["reasons"] == []
    assert r["vehicle"]["autopilot"] == "MAV_AUTOPILOT_PX4" and r["vehicle"]["firmware"]
    assert r["flavor"] == {"name": "px4", "mode": "OFFBOARD", "thrust": "normalised thrust",
                           "target_timeout_param": "COM_OF_LOSS_T"}  # fmt: skip
    assert r["parameters"]["MPC_THR_HOVER"] == pytest.approx(p.param("MPC_THR_HOVER"))
    assert r["parameters"]["COM_OF_LOSS_T"] == 1.0
    assert r["budget"]["state_rate_hz"] == 50.0 and r["budget"]["capacity"] is None
    assert r["link"]["timesync_round_trip_ms"] is not None and r["link"]["frame_loss"] == 0.0
    assert r["link"]["vehicle_sends_bytes_per_s"] > 1000  # the peer's default streams
    assert r["state"]["rate_hz"] > 40 and r["state"]["age_source"] == "timesync"


def test_check_of_an_ardupilot_peer_sets_guid_options_only_with_apply(capsys) -> None:
    with peer(ARDUPILOT) as (p, url):
        code, r = _check(capsys, "--connect", url)
        assert code == 0, r["reasons"]
        assert r["flavor"]["name"] == "ardupilot" and r["flavor"]["mode"] == "GUIDED_NOGPS"
        assert p.param("GUID_OPTIONS") == 0.0 and r["applied"] == []
        assert "run sets GUID_OPTIONS 0 -> 8 and restores it" in r["notes"]
        assert p.parameters.refused == 0
        code, r = _check(capsys, "--connect", url, "--apply")
        assert code == 0 and r["applied"] == ["GUID_OPTIONS 0 -> 8"]
        assert p.param("GUID_OPTIONS") == 8.0
        _untouched(p, ARDUPILOT)


def test_check_of_a_peer_without_its_hover_parameter_is_exit_1_with_that_reason(capsys):
    cfg = SitlConfig(missing_params=("MPC_THR_HOVER",))
    with peer(PX4, cfg) as (p, url):
        code, r = _check(capsys, "--connect", url)
        assert code == 1
        assert r["parameters"]["MPC_THR_HOVER"] is None
        assert len(r["reasons"]) == 1 and r["reasons"][0].startswith("no usable MPC_THR_HOVER")
        code, r = _check(capsys, "--connect", url, "--hover-fraction", "0.3")
        assert code == 0 and "MPC_THR_HOVER unusable: run would ASSUME 0.3" in r["notes"]
        _untouched(p, PX4)


def test_check_against_nothing_is_exit_1_within_its_timeout(capsys) -> None:
    start = time.monotonic()
    code = main(["check", "--connect", f"udpout:127.0.0.1:{free_port()}", "--timeout", "1"])
    took = time.monotonic() - start
    out = capsys.readouterr().out
    assert code == 1 and took < 5.0
    assert "no vehicle heartbeat within 1 s" in out and "run would NOT fly" in out


def test_check_with_the_wrong_flavor_is_refused(capsys) -> None:
    with peer(ARDUPILOT) as (_, url):
        code, r = _check(capsys, "--connect", url, "--flavor", "px4", "--timeout", "3")
    assert code == 1
    assert "--flavor px4 but the vehicle says MAV_AUTOPILOT_ARDUPILOTMEGA" in r["reasons"]


def test_check_text_report_names_every_section(capsys) -> None:
    with peer(PX4) as (_, url):
        code = main(["check", "--connect", url])
    out = capsys.readouterr().out
    assert code == 0
    for section in ("vehicle:", "run would:", "parameters:", "link:", "budget:", "state:"):
        assert section in out, out
    assert out.strip().endswith("verdict: run would fly")


def test_check_and_run_agree_when_timesync_is_unanswered(capsys, tmp_path) -> None:
    """A vehicle (or a router) that leaves TIMESYNC unanswered: the state's age is only a lower
    bound. ``check`` says exit 1 for the reason ``run`` would refuse to arm; with
    ``allow_unsynced_clock`` both fly, and ``check`` notes that the ages are lower bounds."""
    quiet = SitlConfig(answer_timesync=False)
    with peer(PX4, quiet) as (p, url):
        code, r = _check(capsys, "--connect", url, "--timeout", "4")
        _untouched(p, PX4)
    assert code == 1, r
    assert any("state age not bounded" in reason for reason in r["reasons"]), r["reasons"]
    allowed = tmp_path / "bridge.toml"
    allowed.write_text("[bridge]\nallow_unsynced_clock = true\n")
    with peer(PX4, quiet) as (p, url):
        code, r = _check(capsys, "--connect", url, "--timeout", "4", "--config", str(allowed))
    assert code == 0, r["reasons"]
    assert any("lower bounds" in n for n in r["notes"]), r["notes"]


@pytest.mark.parametrize("rate", [0.95, 1.05])
def test_check_of_a_vehicle_clock_at_another_rate_is_ready(capsys, rate: float) -> None:
    from firmware_bridge.sitl.clock import ClockModel

    with peer(PX4, SitlConfig(vehicle_clock=ClockModel(rate))) as (_p, url):
        code, r = _check(capsys, "--connect", url)
    assert code == 0, r["reasons"]
    assert r["state"]["age_source"] == "timesync" and r["state"]["age_ms"] < 50.0, r["state"]


def test_check_refuses_a_link_too_slow_for_the_flight(capsys) -> None:
    """1,500 B/s cannot carry 50 Hz setpoints (about 2.6 kB/s): exit 1, the budget's reason."""
    with peer(PX4) as (p, url):
        code, r = _check(capsys, "--connect", url, "--link-capacity", "1500")
        _untouched(p, PX4)
    assert code == 1 and not r["would_fly"]
    assert any(x.startswith("link budget: ") for x in r["reasons"]), r["reasons"]
    assert r["budget"]["refusal"] is not None and r["budget"]["capacity"] == 1500


def test_check_refuses_state_older_than_its_bound(capsys) -> None:
    """An estimator 0.4 s behind: the state is older than max_state_age (0.25 s) however fast
    it comes; exit 1 with the age measured."""
    with peer(PX4, SitlConfig(state_latency=0.4)) as (p, url):
        code, r = _check(capsys, "--connect", url)
        _untouched(p, PX4)
    assert code == 1 and not r["would_fly"]
    assert any("s old (bound 0.25 s; age by timesync)" in x for x in r["reasons"]), r["reasons"]
    assert 395.0 <= r["state"]["age_ms"] < 460.0, r["state"]

"""Closed loop on the paper's scenarios: bounds, tracking, smoothness and the output files.

One module-scoped run of ``rtalloc simulate`` (all four methods, about 20 s here) feeds every
test. The thresholds are set from measured values with margin; measured on the development
machine (see the README): RMS position error 0.017 m (closed form) to 0.034 m (bounded methods),
landing within 1 mm of the target.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rtalloc import AllocationBounds, QuadParams
from rtalloc.cli import main
from rtalloc.sim.scenarios import METHODS, PAPER_FIXED_YAW, run_scenarios
from rtalloc.sim.simulation import LOG_FIELDS

TARGET = np.array([48.0, 0.0, 0.0])  # landing spot of the paper trajectory


@pytest.fixture(scope="module")
def outputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def logs(outputs: Path) -> dict[str, dict[str, np.ndarray]]:
    return {m: dict(np.load(outputs / f"{m}.npz")) for m in METHODS}


@pytest.fixture(scope="module")
def metrics(outputs: Path) -> dict:
    return json.loads((outputs / "metrics.json").read_text())["methods"]


def test_bounded_yaw_respects_table_ii_every_sample(logs, bounds: AllocationBounds) -> None:
    z = logs["sqp-bounded-yaw"]["zeta"]
    assert np.all(np.isfinite(z))
    assert np.all(z >= bounds.lower) and np.all(z <= bounds.upper)
    steps = np.abs(np.diff(z, axis=0))
    assert np.all(steps <= bounds.rate + 1e-12)
    # The first sample's change is from the allocator's start (level hover).
    start = np.array([0.0, 0.0, 0.0, QuadParams().hover_thrust])
    assert np.all(np.abs(z[0] - start) <= bounds.rate + 1e-12)
    # The bounds are active, so this is not vacuous.
    assert np.isclose(np.abs(z[:, 1]).max(), bounds.upper[1])


def test_fixed_yaw_methods_hold_the_yaw(logs) -> None:
    for m in ("analytic", "analytic-saturated", "sqp-fixed-yaw"):
        np.testing.assert_allclose(logs[m]["zeta"][:, 2], PAPER_FIXED_YAW)
    # The vehicle's yaw follows the 3.5 deg reference.
    psi = logs["sqp-fixed-yaw"]["attitude"][:, 2]
    assert abs(psi[-1] - PAPER_FIXED_YAW) < math.radians(0.1)


def test_tracking_and_landing(logs, metrics) -> None:
    for m in METHODS:
        assert metrics[m]["rms_position_error_norm_m"] < 0.06, m
        assert max(metrics[m]["max_abs_position_error_m"]) < 0.3, m
        final = logs[m]["position"][-1]
        assert np.linalg.norm(final - TARGET) < 0.01, m
        assert final[2] == 0.0  # landed on the ground, not below it
        assert np.all(logs[m]["position"][:, 2] >= 0.0)


def test_closed_form_exceeds_bounds_that_the_numerical_method_keeps(metrics) -> None:
    assert metrics["analytic"]["max_abs_reference_angle_deg"][1] > 18.0
    assert metrics["analytic"]["samples_outside_bounds"] > 100
    bounded = [m for m in METHODS if m != "analytic"]
    assert {"tilt-limited", "sqp-yaw-return"} <= set(bounded)  # every bounded method, checked
    for m in bounded:
        assert metrics[m]["samples_outside_bounds"] == 0, m
        assert metrics[m]["samples_over_rate_limit"] == 0, m


def test_numerical_references_are_smoother_in_transitions(metrics) -> None:
    # Measured: total variation of theta_r in the hover/straight transitions 190 deg for the
    # closed form against 126 deg for SQP (fixed yaw): the closed form overshoots to 19 deg and
    # swings back, the bounded optimum stays at 14 deg. The largest single step is not smaller
    # (0.85 against 0.66 deg/sample: reaching the bound leaves a corner), so only the total
    # variation is asserted.
    ana = metrics["analytic"]["transitions"]["total_variation_deg"]
    sqp = metrics["sqp-fixed-yaw"]["transitions"]["total_variation_deg"]
    assert sqp[1] < 0.85 * ana[1]
    assert sum(sqp[:2]) < 0.85 * sum(ana[:2])


def test_allocator_statistics_are_recorded(metrics, logs) -> None:
    sqp = metrics["sqp-bounded-yaw"]
    assert sqp["sqp_iterations"]["max"] >= 1
    assert 0 < sqp["allocation_time_us"]["p50"] <= sqp["allocation_time_us"]["p99"]
    assert sqp["fallback_samples"] == 0
    assert metrics["analytic"]["sqp_iterations"]["max"] == 0
    assert set(np.unique(logs["sqp-bounded-yaw"]["status"])) <= {"converged", "qp_failed"}


def test_output_files_have_documented_arrays(outputs: Path, logs) -> None:
    n = 10001  # 100 s at 100 Hz, both ends included
    for m in METHODS:
        a = logs[m]
        for name, shape in LOG_FIELDS.items():
            assert a[name].shape == (n, *shape), (m, name)
            assert np.all(np.isfinite(a[name])), (m, name)
        assert a["status"].shape == (n,) and a["status"].dtype.kind == "U"
    for name in (
        "fig3_trajectory",
        "fig4_positions",
        "fig5_position_errors",
        "fig6_euler_angles",
        "fig7_bounded_positions",
        "fig8_euler_fixed_vs_bounded",
        "fig9_control_efforts",
    ):
        data = (outputs / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


def test_single_scenario_and_waypoints(tmp_path: Path, capsys) -> None:
    wp = tmp_path / "hop.csv"
    wp.write_text("t,x,y,z\n0,0,0,0\n4,0,0,2\n8,2,0,2\n12,2,0,0\n")
    out = tmp_path / "hop"
    code = main(
        ["simulate", "--scenario", "bounded-yaw", "--waypoints", str(wp), "--out", str(out),
         "--quiet", "--no-figures"]
    )  # fmt: skip
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "metrics.json",
        "sqp-bounded-yaw.npz",
        "sqp-yaw-return.npz",
    ]
    log = np.load(out / "sqp-bounded-yaw.npz")
    assert log["t"][-1] == pytest.approx(12.0)
    assert np.linalg.norm(log["position"][-1] - [2.0, 0.0, 0.0]) < 0.05
    assert "sqp-bounded-yaw" in capsys.readouterr().out


def test_simulate_reports_bad_options(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "--waypoints", str(tmp_path / "none.csv"), "--quiet"]) == 2
    assert main(["simulate", "--attitude-rate", "333", "--quiet"]) == 2
    assert "error" in capsys.readouterr().err


def test_run_scenarios_without_output_folder() -> None:
    runs = run_scenarios("fixed-yaw", duration=3.0, methods=["analytic"])
    assert list(runs) == ["analytic"] and runs["analytic"].log.n == 301

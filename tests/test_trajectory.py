"""Reference trajectories: the paper's path and user waypoints."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rtalloc.sim.trajectory import (
    SmoothProfile,
    WaypointTrajectory,
    load_waypoints,
    paper_trajectory,
    sample_many,
)


def assert_derivatives_consistent(traj, times: np.ndarray, h: float = 1e-5) -> None:
    """Central differences of position and velocity match velocity and acceleration."""
    s = sample_many(traj, times)
    sp = sample_many(traj, times + h)
    sm = sample_many(traj, times - h)
    np.testing.assert_allclose((sp[:, 0:3] - sm[:, 0:3]) / (2 * h), s[:, 3:6], atol=1e-6)
    np.testing.assert_allclose((sp[:, 3:6] - sm[:, 3:6]) / (2 * h), s[:, 6:9], atol=1e-5)


def test_paper_trajectory_shape() -> None:
    traj = paper_trajectory()
    assert traj.duration == pytest.approx(100.0)
    t = np.linspace(0.0, 100.0, 20001)
    s = sample_many(traj, t)
    np.testing.assert_allclose(s[0], 0.0)
    np.testing.assert_allclose(s[-1, :3], [48.0, 0.0, 0.0])
    assert s[:, 2].max() == pytest.approx(5.0)  # take-off altitude
    assert s[:, 1].max() == pytest.approx(12.0, abs=1e-6)  # loop diameter
    loop = (t > 27.0) & (t < 63.0)
    assert s[loop, 0].min() == pytest.approx(24.0 - 6.0, abs=1e-6)  # loop spans its circle
    # The straight legs are brisker than Table II's 14 deg can follow exactly.
    tilt = np.degrees(np.arctan2(np.abs(s[:, 6]), s[:, 8] + 9.81))
    assert 15.0 < tilt.max() < 17.0


def test_paper_trajectory_is_c2_everywhere() -> None:
    traj = paper_trajectory()
    # Away from junctions: derivatives consistent on a dense grid.
    assert_derivatives_consistent(traj, np.linspace(0.01, 99.99, 4001))
    # At every junction: position, velocity and acceleration continuous.
    for t0 in traj._t0[1:]:
        a = np.array(traj.sample(t0 - 1e-9))
        b = np.array(traj.sample(t0 + 1e-9))
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_smooth_profile_endpoints_and_peak() -> None:
    prof = SmoothProfile(24.0, 12.0, 1.2)
    assert prof.evaluate(0.0) == (0.0, 0.0, 0.0)
    assert prof.evaluate(12.0) == (24.0, 0.0, 0.0)
    t = np.linspace(0, 12, 24001)
    acc = np.array([prof.evaluate(x)[2] for x in t])
    assert acc.max() == pytest.approx(prof.peak_acceleration, rel=1e-6)
    with pytest.raises(ValueError, match="blend_time"):
        SmoothProfile(1.0, 1.0, 0.6)


def test_waypoints_interpolate_and_rest_at_ends() -> None:
    times = [0.0, 4.0, 9.0, 15.0]
    pts = [[0, 0, 0], [2, 1, 3], [5, -1, 3], [6, 0, 0]]
    traj = WaypointTrajectory(times, pts)
    for t, p in zip(times, pts, strict=True):
        np.testing.assert_allclose(traj.sample(t)[:3], p, atol=1e-12)
    np.testing.assert_allclose(traj.sample(0.0)[3:6], 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.sample(15.0)[3:6], 0.0, atol=1e-12)
    assert_derivatives_consistent(traj, np.linspace(0.01, 14.99, 500))
    for t in times[1:-1]:  # acceleration continuous at the knots (C2)
        np.testing.assert_allclose(traj.sample(t - 1e-9)[6:], traj.sample(t + 1e-9)[6:], atol=1e-6)
    # Held after the end.
    np.testing.assert_allclose(traj.sample(20.0), [6, 0, 0, 0, 0, 0, 0, 0, 0])


def test_load_waypoints_toml_and_csv(tmp_path: Path) -> None:
    toml = tmp_path / "path.toml"
    toml.write_text(
        "[[waypoint]]\nt = 0\nposition = [0, 0, 0]\n"
        "[[waypoint]]\nt = 5\nposition = [1, 2, 3]\n"
        "[[waypoint]]\nt = 10\nposition = [1, 2, 0]\n"
    )
    csv = tmp_path / "path.csv"
    csv.write_text("t, x, y, z\n0, 0, 0, 0\n5, 1, 2, 3\n10, 1, 2, 0\n")
    a, b = load_waypoints(toml), load_waypoints(csv)
    assert a.duration == b.duration == 10.0
    for t in (0.0, 2.5, 5.0, 7.7):
        np.testing.assert_allclose(a.sample(t), b.sample(t))


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("bad.csv", "t,x,y\n0,0,0\n", "missing CSV columns"),
        ("bad.toml", "[[waypoint]]\nt = 0\n", "cannot read"),
        (
            "bad.toml",
            "[[waypoint]]\nt = 0\nposition = [0, 0, 0]\n"
            "[[waypoint]]\nt = 0\nposition = [1, 0, 0]\n",
            "strictly increasing",
        ),
        ("bad.csv", "t,x,y,z\n0,0,0,0\n1,nan,0,0\n", "finite"),
        ("bad.txt", "", "toml or .csv"),
    ],
)
def test_bad_waypoint_files_raise(tmp_path: Path, name: str, text: str, match: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_waypoints(path)


def test_circle_velocity_is_tangent() -> None:
    traj = paper_trajectory()
    for t in np.linspace(28.0, 62.0, 50):
        x, y, _, vx, vy, *_ = traj.sample(float(t))
        radial = np.array([x - 24.0, y - 6.0])
        assert np.linalg.norm(radial) == pytest.approx(6.0, abs=1e-9)
        assert abs(radial @ [vx, vy]) < 1e-9
    assert math.isfinite(traj.sample(-1.0)[0])


def _every_kind_of_trajectory():
    from rtalloc.sim.envelope import SHAPES, envelope_trajectory
    from rtalloc.sim.trajectory import ScaledTrajectory

    waypoints = WaypointTrajectory(
        [0.0, 2.0, 5.0, 7.5], [[0, 0, 0], [1, 2, 3], [4, -1, 2], [4, 0, 0]]
    )
    yield "paper", paper_trajectory()
    yield "waypoints", waypoints
    yield "scaled paper", ScaledTrajectory(paper_trajectory(), 5.0, 1 / 25)
    yield "scaled waypoints", ScaledTrajectory(waypoints, 0.5, 2.0)
    for shape in SHAPES:
        yield f"envelope {shape}", envelope_trajectory(shape, 30.0, direction=0.7)


@pytest.mark.parametrize("name, traj", list(_every_kind_of_trajectory()))
def test_vectorised_sampling_is_bit_identical_to_sample(name, traj) -> None:
    """The compiled loop reads the reference from ``sample_many`` (one vectorised call); the
    Python loop calls ``sample(t)`` at every step. Both must see the same bits: on the control
    grid, at every segment junction, before the start and after the end, in any order."""
    dt = 0.01
    grid = np.arange(int(traj.duration / dt) + 50) * dt
    junctions = np.asarray(getattr(traj, "_t0", []), dtype=float)
    rng = np.random.default_rng(7)
    edges = np.concatenate([junctions, np.nextafter(junctions, -1), np.nextafter(junctions, 1)])
    odd = np.array([-1.0, -1e-300, 0.0, 5e-324, traj.duration, traj.duration + 3.0])
    times = np.concatenate([grid, edges, odd, rng.uniform(-1.0, traj.duration + 1.0, 2000)])
    for order in ("unsorted", "sorted"):  # a flight's times are sorted: sliced, not masked
        if order == "sorted":
            times = np.sort(times)
        fast = sample_many(traj, times)
        slow = np.array([traj.sample(float(t)) for t in times])
        assert fast.shape == (times.size, 9)
        assert np.array_equal(fast, slow), (name, order)  # every bit, not approximately


def test_a_trajectory_without_sample_array_is_sampled_one_time_at_a_time() -> None:
    class Ramp:
        duration = 1.0

        def sample(self, t: float):
            return (t, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    s = sample_many(Ramp(), [0.0, 0.5, 2.0])
    assert s.shape == (3, 9) and s[:, 0].tolist() == [0.0, 0.5, 2.0]

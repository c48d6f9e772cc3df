"""The SQP's problem options in the closed loop: metrics, the paper-problem comparison and the
figure, and the real-time step's minimum allocation budget."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from rtalloc.rt.realtime_sim import MIN_BUDGET_FRACTION, RealTimeStep, loop_config
from rtalloc.sim.methods import SQPOptions
from rtalloc.sim.metrics import yaw_reversals
from rtalloc.sim.scenarios import BASELINE_SUFFIX, run_scenarios


def test_yaw_reversals_counts_direction_changes_above_rounding() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    assert yaw_reversals(0.1 * np.sin(2 * np.pi * 0.1 * t)) == 2  # a smooth swing: 2 turns
    chatter = 0.12 * (-1.0) ** np.arange(50)  # +-7 deg from one sample to the next
    assert yaw_reversals(chatter) == 48
    assert yaw_reversals(1e-9 * (-1.0) ** np.arange(50)) == 0  # rounding is not chatter
    assert yaw_reversals(np.zeros(3)) == 0


def test_options_fly_next_to_the_paper_problem_and_show_their_effect(tmp_path: Path) -> None:
    """The first 30 s of the paper trajectory with free yaw: the yaw preference takes psi_r
    off its bound, and the comparison run, metrics and figure are written."""
    opts = SQPOptions(engine="native", yaw_preference=1e-3, rate_smoothing=5.0)
    runs = run_scenarios(
        "bounded-yaw", tmp_path, duration=30.0, options=opts, methods=["sqp-bounded-yaw"]
    )
    base = runs["sqp-bounded-yaw" + BASELINE_SUFFIX].metrics
    opt = runs["sqp-bounded-yaw"].metrics
    assert base.time_at_yaw_bound_s > 2.0  # the paper's problem parks yaw at its bound
    assert opt.time_at_yaw_bound_s < 0.5 * base.time_at_yaw_bound_s
    th = 1  # theta
    assert (
        opt.max_abs_reference_rate_deg_per_sample[th]
        < base.max_abs_reference_rate_deg_per_sample[th]
    )
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert set(doc["methods"]) == {"sqp-bounded-yaw", "sqp-bounded-yaw" + BASELINE_SUFFIX}
    assert doc["methods"]["sqp-bounded-yaw"]["engine"] == "native"
    assert (tmp_path / "fig_options.png").stat().st_size > 10_000


class _FakeClosed:
    """Just enough of a ClosedLoop for RealTimeStep: records the allocation deadline."""

    def __init__(self, period: float) -> None:
        self.config = loop_config(1.0 / period)
        self.k = 0
        self.time = 0.0
        self.deadlines: list[float] = []

        class _Plant:
            @staticmethod
            def state_values() -> list[float]:
                return [0.0] * 12

        self.plant = _Plant()

    def hold(self, n: int) -> None:
        self.k += n

    def step(self, deadline: float | None = None) -> None:
        assert deadline is not None
        self.deadlines.append(deadline)
        self.k += 1


class _Recorder:
    def __init__(self) -> None:
        self.n = 0
        self.capacity = 10
        self.arrays = {"t": np.zeros(10)}

    def record(self, closed, x, t) -> None:
        self.n += 1


def test_a_late_tick_still_gives_the_allocator_a_budget() -> None:
    """An injected clock: the verdict does not depend on how busy the machine is."""
    now = [100.0]
    closed = _FakeClosed(0.001)
    step = RealTimeStep(closed, _Recorder(), allocation_fraction=0.5, clock=lambda: now[0])  # type: ignore[arg-type]
    step(0, now[0] - 0.01)  # this tick's deadline passed 10 ms ago
    assert math.isclose(closed.deadlines[0], now[0] + MIN_BUDGET_FRACTION * 0.001)
    now[0] = 200.0
    step(1, now[0] + 0.001)  # on time: the tick started now, half the period to allocate
    assert math.isclose(closed.deadlines[1], now[0] + 0.0005)

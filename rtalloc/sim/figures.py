"""Figures 3-9 of the paper from simulation logs, as PNG files.

Uses matplotlib's object API with the Agg canvas (no pyplot, no display needed). Each figure is
drawn when the methods it compares are present; angles are shown in degrees, with Table II's
bounds as dotted lines where they apply.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rtalloc.core.bounds import AllocationBounds
from rtalloc.core.params import QuadParams
from rtalloc.sim.methods import METHODS
from rtalloc.sim.simulation import SimulationLog

AXES = ("x", "y", "z")
ANGLES = (r"$\phi$", r"$\theta$", r"$\psi$")
#: Line styles per method (from the method registry, after the paper's legends).
STYLE = {name: spec.style for name, spec in METHODS.items()}


def _figure(rows: int, cols: int = 1, height: float = 2.2) -> Figure:
    fig = Figure(figsize=(8.0, 1.0 + height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _bound_lines(ax: Axes, lo: float, hi: float) -> None:
    for v in (lo, hi):
        ax.axhline(v, color="k", linestyle=":", linewidth=0.8)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path


def _present(logs: Mapping[str, SimulationLog], names: tuple[str, ...]) -> list[str]:
    return [n for n in names if n in logs]


def fig3_trajectory(logs: Mapping[str, SimulationLog], path: Path) -> Path:
    """Fig. 3: the 3-D path, desired (red) and flown (dashed) by each method."""
    fig = Figure(figsize=(7.0, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    first = next(iter(logs.values()))
    ref = first["position_ref"]
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], color="red", label="desired")
    for name, log in logs.items():
        p = log["position"]
        st = STYLE.get(name, {})
        ax.plot(
            p[:, 0],
            p[:, 1],
            p[:, 2],
            color=st.get("color"),
            linestyle="--",
            label=st.get("label", name),
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Fig. 3: trajectory tracking")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _positions(logs: Mapping[str, SimulationLog], names: list[str], title: str, path: Path) -> Path:
    fig = _figure(3)
    axs = fig.subplots(3, 1, sharex=True)
    ref_log = logs[names[0]]
    for i, ax in enumerate(axs):
        ax.plot(ref_log["t"], ref_log["position_ref"][:, i], color="green", label="desired")
        for n in names:
            ax.plot(logs[n]["t"], logs[n]["position"][:, i], **STYLE.get(n, {"label": n}))
        ax.set_ylabel(f"{AXES[i]} [m]")
    axs[0].legend(fontsize=8, ncol=2)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _angles(
    logs: Mapping[str, SimulationLog],
    names: list[str],
    bounds: AllocationBounds,
    title: str,
    path: Path,
) -> Path:
    fig = _figure(3)
    axs = fig.subplots(3, 1, sharex=True)
    lo, hi = np.rad2deg(bounds.lower), np.rad2deg(bounds.upper)
    for i, ax in enumerate(axs):
        for n in names:
            ax.plot(logs[n]["t"], np.rad2deg(logs[n]["zeta"][:, i]), **STYLE.get(n, {"label": n}))
        _bound_lines(ax, lo[i], hi[i])
        ax.set_ylabel(f"{ANGLES[i]}$_r$ [deg]")
    axs[0].legend(fontsize=8, ncol=2)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(title + " (dotted: Table II bounds)")
    return _save(fig, path)


def write_figures(
    logs: Mapping[str, SimulationLog],
    bounds: AllocationBounds,
    params: QuadParams,
    out_dir: Path,
) -> list[Path]:
    """Write the figures that the methods in ``logs`` allow; returns the files written."""
    out_dir = Path(out_dir)
    written: list[Path] = []
    if not logs:
        return written
    written.append(fig3_trajectory(logs, out_dir / "fig3_trajectory.png"))
    s1 = _present(logs, ("analytic", "analytic-saturated", "sqp-fixed-yaw"))
    if s1:
        written.append(
            _positions(
                logs, s1, "Fig. 4: positions, yaw fixed at 3.5 deg", out_dir / "fig4_positions.png"
            )
        )
        fig = _figure(3)
        axs = fig.subplots(3, 1, sharex=True)
        for i, ax in enumerate(axs):
            for n in s1:
                err = logs[n]["position_ref"][:, i] - logs[n]["position"][:, i]
                ax.plot(logs[n]["t"], err, **STYLE.get(n, {"label": n}))
            ax.set_ylabel(f"e_{AXES[i]} [m]")
        axs[0].legend(fontsize=8, ncol=2)
        axs[-1].set_xlabel("t [s]")
        fig.suptitle("Fig. 5: position errors")
        written.append(_save(fig, out_dir / "fig5_position_errors.png"))
        written.append(
            _angles(
                logs,
                s1,
                bounds,
                "Fig. 6: reference Euler angles, analytical vs numerical",
                out_dir / "fig6_euler_angles.png",
            )
        )
    if "sqp-bounded-yaw" in logs:
        written.append(
            _positions(
                logs,
                ["sqp-bounded-yaw"],
                "Fig. 7: positions, bounded-angle optimisation",
                out_dir / "fig7_bounded_positions.png",
            )
        )
        s2 = _present(logs, ("sqp-fixed-yaw", "sqp-bounded-yaw"))
        written.append(
            _angles(
                logs,
                s2,
                bounds,
                "Fig. 8: reference Euler angles, fixed vs bounded yaw",
                out_dir / "fig8_euler_fixed_vs_bounded.png",
            )
        )
        log = logs["sqp-bounded-yaw"]
        u = log["controls"]
        wmax2 = params.rotor_speed_max**2
        lb = params.arm_length * params.thrust_factor
        limits = (
            (float(bounds.lower[3]), float(bounds.upper[3])),
            (-lb * wmax2, lb * wmax2),
            (-lb * wmax2, lb * wmax2),
            (-2.0 * params.drag_factor * wmax2, 2.0 * params.drag_factor * wmax2),
        )
        fig = _figure(4, height=1.8)
        axs = fig.subplots(4, 1, sharex=True)
        units = ("U1 [N]", "U2 [N m]", "U3 [N m]", "U4 [N m]")
        for i, ax in enumerate(axs):
            ax.plot(log["t"], u[:, i], color="tab:purple")
            _bound_lines(ax, *limits[i])
            ax.set_ylabel(units[i])
        axs[-1].set_xlabel("t [s]")
        fig.suptitle("Fig. 9: control efforts, bounded yaw (dotted: physical limits)")
        written.append(_save(fig, out_dir / "fig9_control_efforts.png"))
    return written


def options_figure(
    pairs: Mapping[str, tuple[SimulationLog, SimulationLog]],
    bounds: AllocationBounds,
    options: Any,
    path: Path,
) -> Path:
    """The problem options against the paper's problem, per SQP method: the yaw reference (a
    free yaw parked at its bound, or pulled back) and the per-sample steps of the roll and pitch
    references (``pairs``: method -> (paper-problem log, log with options))."""
    fig = _figure(2, height=2.6)
    ax_yaw, ax_step = fig.subplots(2, 1, sharex=True)
    for k, (name, (paper, opt)) in enumerate(pairs.items()):
        color = f"C{2 * k}"
        for log, style, label in ((paper, ":", "paper problem"), (opt, "-", "with options")):
            ax_yaw.plot(
                log["t"], np.rad2deg(log["zeta"][:, 2]), style, color=color,
                label=f"{name}, {label}",
            )  # fmt: skip
            step = np.rad2deg(np.abs(np.diff(log["zeta"][:, :2], axis=0)).max(axis=1))
            ax_step.plot(log["t"][1:], step, style, color=color, linewidth=0.8)
    _bound_lines(ax_yaw, float(np.rad2deg(bounds.lower[2])), float(np.rad2deg(bounds.upper[2])))
    ax_yaw.set_ylabel(r"$\psi_r$ [deg]")
    ax_step.set_ylabel(r"max($|\Delta\phi_r|, |\Delta\theta_r|$) [deg/sample]")
    ax_step.set_xlabel("t [s]")
    ax_yaw.legend(fontsize=7, ncol=2)
    fig.suptitle(
        f"Problem options: yaw preference {options.yaw_preference:g}, "
        f"rate smoothing {options.rate_smoothing:g} (dotted: the paper's problem)"
    )
    return _save(fig, path)

"""Campaign outputs: ``flights.parquet``, ``summary.json`` and the figures.

The paired comparison of two methods A and B uses the cases both flew: for the RMS and the
largest position error, the fraction of cases where A's is lower, with its 95 % Wilson score
interval, and the median of the paired differences with its distribution-free 95 % interval
(order statistics from the sign test).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.campaign.flight import fly
from rtalloc.campaign.spec import CampaignSpec


def read_parts(parts: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for f in sorted(parts.glob("*.parquet")):
        rows.extend(pq.read_table(f).to_pylist())
    return rows


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows to Parquet, atomically (a temporary file renamed into place)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    table = pa.Table.from_pylist(clean)
    tmp = path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


#: Columns summarised per method.
METRICS = (
    "rms_error_m",
    "max_error_m",
    "samples_outside_bounds",
    "samples_over_rate_limit",
    "saturation_time_s",
    "alloc_p50_us",
    "alloc_p99_us",
    "fallbacks",
)


def _ok(rows: list[dict[str, Any]], method: str) -> list[dict[str, Any]]:
    return [r for r in rows if r["method"] == method and not r.get("error")]


def _stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {}
    return {
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def median_interval(d: np.ndarray, level: float = 0.95) -> list[float]:
    """Distribution-free interval of the median of ``d``: the order statistics
    ``d_(l), d_(n+1-l)`` with ``l`` from the binomial(n, 1/2) law (the sign test's inversion),
    covering the median with probability at least ``level``."""
    from scipy.stats import binom

    n = len(d)
    if n == 0:
        return [math.nan, math.nan]
    s = np.sort(d)
    lo = int(binom.ppf((1.0 - level) / 2.0, n, 0.5))  # P(X < lo) <= (1 - level) / 2
    lo = max(lo, 1)
    return [float(s[lo - 1]), float(s[n - lo])]


def win_fraction(wins: int, n: int) -> dict[str, Any]:
    """The fraction ``wins / n`` with its 95 % Wilson score interval (scipy's binomtest), which
    stays informative at 0 or n wins (a bootstrap of the fraction collapses there)."""
    from scipy.stats import binomtest

    ci = binomtest(wins, n).proportion_ci(confidence_level=0.95, method="wilson")
    return {"fraction": wins / n, "wins": wins, "ci95": [float(ci.low), float(ci.high)]}


#: Paired errors closer than this [m] are a tie: two flights that differ by rounding, or by a
#: tenth of a millimetre where the position sensor's noise is centimetres, are the same flight.
TIE_TOLERANCE_M = 1e-4


def paired(rows: list[dict[str, Any]], a: str, b: str, seed: int = 0) -> dict[str, Any]:
    """A vs B on the cases both flew: for the RMS and the largest position error, the fraction
    of cases where A's is lower (Wilson interval) and the median of the paired differences
    A - B (distribution-free interval, over the cases where both flights have one), and the
    number of ties (within :data:`TIE_TOLERANCE_M`: neither counts as better). A flight that failed
    counts as infinitely bad (a crash is the worst outcome, not a missing one).
    ``seed`` is kept for the signature (the intervals are exact, not resampled)."""

    def value(r: dict[str, Any], key: str) -> float:
        return math.inf if r.get("error") else float(r[key])

    out: dict[str, Any] = {}
    for key, label in (("rms_error_m", "rms"), ("max_error_m", "max")):
        ra = {r["case"]: value(r, key) for r in rows if r["method"] == a}
        rb = {r["case"]: value(r, key) for r in rows if r["method"] == b}
        cases = sorted(set(ra) & set(rb))
        if not cases:
            return {"cases": 0}
        da = np.array([ra[c] for c in cases])
        db = np.array([rb[c] for c in cases])
        finite = np.isfinite(da) & np.isfinite(db)
        diff = da[finite] - db[finite]
        # Within TIE_TOLERANCE_M (or both crashed): neither is better.
        gap = np.abs(np.subtract(da, db, out=np.zeros_like(da), where=finite))
        tie = (da == db) | (finite & (gap <= TIE_TOLERANCE_M))
        win = win_fraction(int(np.count_nonzero((da < db) & ~tie)), len(cases))
        out["cases"] = len(cases)
        out[f"{label}_a_better"] = win
        out[f"{label}_ties"] = int(np.count_nonzero(tie))
        out[f"median_{label}_difference_m"] = float(np.median(diff)) if diff.size else math.nan
        out[f"median_{label}_difference_ci95_m"] = median_interval(diff)
    # The names of schema 1, kept: the RMS comparison.
    out["fraction_a_better"] = out["rms_a_better"]["fraction"]
    out["ci95"] = out["rms_a_better"]["ci95"]
    return out


#: Bins of the demand (envelope campaigns) in the summary and the figure.
DEMAND_BINS = 5


def demand_edges(rows: list[dict[str, Any]]) -> list[float]:
    """Edges of :data:`DEMAND_BINS` equal-width bins over the rows' demands."""
    d = [float(r["demand"]) for r in rows]
    return np.linspace(min(d), max(d), DEMAND_BINS + 1).tolist()


def by_demand(rows: list[dict[str, Any]], a: str, b: str) -> list[dict[str, Any]]:
    """:func:`paired` of A vs B per demand bin (an envelope campaign's rows)."""
    edges = demand_edges(rows)
    out = []
    for i in range(DEMAND_BINS):
        lo, hi = edges[i], edges[i + 1]
        last = i == DEMAND_BINS - 1
        inside = [r for r in rows if lo <= r["demand"] < hi or (last and r["demand"] == hi)]
        p = paired(inside, a, b)
        if p.get("cases", 0) == 0:
            continue
        crashed = {
            m: int(sum(bool(r.get("crashed")) for r in inside if r["method"] == m)) for m in (a, b)
        }
        out.append({"demand": [lo, hi], "crashed": crashed, **p})
    return out


def summarise(
    spec: CampaignSpec, rows: list[dict[str, Any]], wall_time: float, workers: int
) -> dict[str, Any]:
    methods: dict[str, Any] = {}
    for m in spec.methods:
        ok = _ok(rows, m)
        all_m = [r for r in rows if r["method"] == m]
        methods[m] = {
            "flights": len(all_m),
            "failed": len(all_m) - len(ok),
            "crashed": int(sum(bool(r.get("crashed")) for r in all_m)),
            "engine": sorted({r.get("engine", "") for r in ok}),
            "loop": sorted({r.get("loop", "") for r in ok}),
            **{k: _stats([r[k] for r in ok]) for k in METRICS},
        }
    comparisons = {
        f"{a} vs {b}": paired(rows, a, b, spec.seed)
        for i, a in enumerate(spec.methods)
        for b in spec.methods[i + 1 :]
    }
    flight_time = float(sum(r.get("flight_time_s", 0.0) for r in rows))
    envelope = {}
    if rows and all("demand" in r for r in rows):
        envelope = {
            f"{a} vs {b}": by_demand(rows, a, b)
            for i, a in enumerate(spec.methods)
            for b in spec.methods[i + 1 :]
        }
    return {
        "schema": "rtalloc.campaign/1",
        "flights": len(rows),
        "planned": spec.cases * len(spec.methods),
        "methods": methods,
        "paired": comparisons,
        "by_demand": envelope,
        "timing": {
            "wall_time_s": wall_time,
            "workers": workers,
            "flight_cpu_time_s": flight_time,
            "flights_per_second": len(rows) / wall_time if wall_time > 0 else math.nan,
            # Each worker's resident memory after each of its flights: flat when the median and
            # the max do not grow with the number of flights.
            "worker_rss_mib": _stats(
                [
                    r["worker_rss_mib"]
                    for r in rows
                    if math.isfinite(r.get("worker_rss_mib", math.nan))
                ]
            ),
        },
        "failures": [
            {"case": r["case"], "method": r["method"], "error": r["error"]}
            for r in rows
            if r.get("error")
        ][:50],
    }


def write_results(
    spec: CampaignSpec,
    rows: list[dict[str, Any]],
    out: Path,
    wall_time: float,
    workers: int,
    figures: bool = True,
) -> dict[str, Any]:
    rows = sorted(rows, key=lambda r: (r["case"], spec.methods.index(r["method"])))
    if rows:
        write_rows(out / "flights.parquet", rows)
    summary = summarise(spec, rows, wall_time, workers)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if rows and figures:
        write_figures(spec, rows, out)
    return summary


def write_figures(spec: CampaignSpec, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Box plots per method, error against wind intensity and mass error, worst cases."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    written = []
    methods = list(spec.methods)
    fig = Figure(figsize=(10, 6), layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(2, 2)
    for ax, key, label, log in (
        (axs[0, 0], "rms_error_m", "RMS position error [m]", True),
        (axs[0, 1], "max_error_m", "max position error [m]", True),
        (axs[1, 0], "saturation_time_s", "time saturated [s]", False),
        (axs[1, 1], "violations", "samples outside Table II or its rate limits", False),
    ):
        data = [
            [
                r["samples_outside_bounds"] + r["samples_over_rate_limit"]
                if key == "violations"
                else r[key]
                for r in _ok(rows, m)
            ]
            or [math.nan]
            for m in methods
        ]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(methods) + 1), methods, fontsize=8)
        ax.set_ylabel(label)
        if log:
            ax.set_yscale("log")
    fig.suptitle(f"{spec.cases} paired cases per method")
    written.append(out / "fig_campaign_box.png")
    fig.savefig(written[-1], dpi=100)

    fig = Figure(figsize=(10, 4), layout="constrained")
    FigureCanvasAgg(fig)
    a1, a2 = fig.subplots(1, 2)
    for k, m in enumerate(methods):
        ok = _ok(rows, m)
        wind = [r["wind_speed"] + 0.1 * r["w20"] for r in ok]
        mass = [100 * (r["mass_scale"] - 1.0) for r in ok]
        rms = [r["rms_error_m"] for r in ok]
        a1.scatter(wind, rms, s=10, color=f"C{k}", label=m)
        a2.scatter(mass, rms, s=10, color=f"C{k}", label=m)
    a1.set_xlabel("mean wind + turbulence sigma_w [m/s]")
    a2.set_xlabel("mass error [%]")
    for a in (a1, a2):
        a.set_ylabel("RMS position error [m]")
    a1.legend(fontsize=8)
    written.append(out / "fig_campaign_sensitivity.png")
    fig.savefig(written[-1], dpi=100)
    if all("demand" in r for r in rows):
        written.append(_demand_figure(spec, rows, out / "fig_campaign_demand.png"))
    written.append(_worst_cases(spec, rows, out / "fig_campaign_worst.png"))
    return written


def _demand_figure(spec: CampaignSpec, rows: list[dict[str, Any]], path: Path) -> Path:
    """Against the demand: the last method's win rate over each other one (with its Wilson
    interval) and the paired median RMS improvement, per demand bin."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), layout="constrained")
    FigureCanvasAgg(fig)
    a1, a2 = fig.subplots(1, 2)
    last = spec.methods[-1]
    for k, other in enumerate(spec.methods[:-1]):
        bins = by_demand(rows, last, other)
        mid = [0.5 * (b["demand"][0] + b["demand"][1]) for b in bins]
        win = [b["rms_a_better"]["fraction"] for b in bins]
        lo = [b["rms_a_better"]["fraction"] - b["rms_a_better"]["ci95"][0] for b in bins]
        hi = [b["rms_a_better"]["ci95"][1] - b["rms_a_better"]["fraction"] for b in bins]
        shift = (k - 1) * 0.01 * (mid[-1] - mid[0] if len(mid) > 1 else 1.0)  # no overlap
        a1.errorbar([x + shift for x in mid], win, yerr=[lo, hi], marker="o", capsize=3,
                    color=f"C{k}", label=other)  # fmt: skip
        gain = [-1e3 * b["median_rms_difference_m"] for b in bins]
        a2.plot(mid, gain, marker="o", color=f"C{k}", label=other)
    shape = spec.trajectory.get("shape", "")
    unit = "demanded thrust / 20 N" if shape == "climb" else "demanded tilt [deg]"
    a1.axhline(0.5, color="k", lw=0.5)
    a1.set_ylim(0.0, 1.02)
    a1.set_ylabel("fraction with the lower RMS error")
    a1.set_title(f"{last} better than ... (95 % Wilson)", fontsize=9)
    a2.axhline(0.0, color="k", lw=0.5)
    a2.set_yscale("symlog", linthresh=1.0)
    a2.set_ylabel("median paired RMS improvement [mm]")
    a2.set_title(f"... minus {last}", fontsize=9)
    for a in (a1, a2):
        a.set_xlabel(unit)
        a.legend(fontsize=8, title=f"{last} vs")
    fig.suptitle(f"envelope '{shape}': {spec.cases} paired cases per method")
    fig.savefig(path, dpi=100)
    return path


def _worst_cases(spec: CampaignSpec, rows: list[dict[str, Any]], path: Path) -> Path:
    """Each method's worst case (largest RMS error), flown again here with logs for every
    method: the horizontal paths against the reference, and the position error over time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(spec.methods)
    logs: dict[tuple[int, str], Any] = {}  # methods often share their worst case: fly it once

    def log_of(case: dict[str, Any], method: str) -> Any:
        key = (case["case"], method)
        if key not in logs:
            logs[key] = fly(spec, case, method, log=True).get("_log")
        return logs[key]

    fig = Figure(figsize=(6 * n, 8), layout="constrained")
    FigureCanvasAgg(fig)
    axs = np.array(fig.subplots(2, n)).reshape(2, n)
    for col, m in enumerate(spec.methods):
        ok = _ok(rows, m)
        if not ok:
            continue
        worst = max(ok, key=lambda r: r["rms_error_m"])
        case = {k: worst[k] for k in spec.case(0)}
        top, bottom = axs[0, col], axs[1, col]
        drawn_ref = False
        for other in spec.methods:
            log = log_of(case, other)
            if log is None:
                continue
            if not drawn_ref:
                ref = log["position_ref"]
                top.plot(ref[:, 0], ref[:, 1], "k:", label="reference")
                drawn_ref = True
            top.plot(log["position"][:, 0], log["position"][:, 1], label=other)
            err = np.linalg.norm(log["position_ref"] - log["position"], axis=1)
            bottom.semilogy(log["t"], np.maximum(err, 1e-4), label=other)
        top.set_title(f"worst case of {m}: case {worst['case']}, rms {worst['rms_error_m']:.2f} m")
        top.set_xlabel("x [m]")
        top.set_ylabel("y [m]")
        top.axis("equal")
        top.legend(fontsize=8)
        bottom.set_xlabel("t [s]")
        bottom.set_ylabel("|position error| [m]")
        bottom.legend(fontsize=8)
    fig.savefig(path, dpi=100)
    return path

"""Markdown tables of envelope campaigns (README, "The paper's claims, measured").

    python scripts/envelope_tables.py OUT_DIR/straight OUT_DIR/diagonal ...
    python scripts/envelope_tables.py --controllers COND_DIR BACK_DIR   # the two anti-windups

Each folder is an ``rtalloc campaign --out`` folder (its ``summary.json`` and, for
``--controllers``, ``flights.parquet``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

SQP = ("sqp-fixed-yaw", "sqp-bounded-yaw")
BASELINES = ("analytic-saturated", "tilt-limited")
#: "all" cases, or only those where the baseline saturated for >= 0.1 s ("binding").
SUBSETS = ("binding",)


def _rows(folder: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(folder / "flights.parquet").to_pylist()


def _mm(v: float) -> str:
    """A length given in mm, in m from a metre on."""
    return f"{v / 1e3:.1f} m" if abs(v) >= 1e3 else f"{v:.1f}"


def _cell(p: dict, key: str) -> str:
    """The SQP's win fraction with its Wilson interval, ties, and the median gain."""
    a, n = p[f"{key}_a_better"], p["cases"]
    m = -1e3 * p[f"median_{key}_difference_m"]
    lo, hi = sorted(-1e3 * v for v in p[f"median_{key}_difference_ci95_m"])
    return (
        f"{100 * a['fraction']:.1f} % ({100 * a['ci95'][0]:.1f}-{100 * a['ci95'][1]:.1f}), "
        f"ties {100 * p[f'{key}_ties'] / n:.0f} % | {_mm(m)} ({_mm(lo)} to {_mm(hi)})"
    )


def envelope_table(folders: list[Path]) -> str:
    """Per envelope, SQP vs baseline over every case and over the cases where the baseline
    saturated for at least 0.1 s (the bound binds)."""
    from rtalloc.campaign.results import paired

    lines = [
        "| envelope | SQP vs baseline | cases | SQP lower RMS (95 % CI) | median RMS gain [mm] "
        "(95 % CI) | SQP lower max error | median max-error gain [mm] | crashed or lost "
        "(SQP / baseline) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in folders:
        rows = _rows(f)
        for sqp in SQP:
            for base in BASELINES:
                for subset in SUBSETS:
                    use = rows
                    if subset == "binding":
                        bound = {
                            r["case"]
                            for r in rows
                            if r["method"] == base and r["saturation_time_s"] >= 0.1
                        }
                        use = [r for r in rows if r["case"] in bound]
                    p = paired(use, sqp, base)
                    crashed = [
                        sum(bool(r["crashed"]) for r in use if r["method"] == m)
                        for m in (sqp, base)
                    ]
                    lines.append(
                        f"| {f.name} | {sqp} vs {base} | {subset}: {p['cases']} | "
                        f"{_cell(p, 'rms')} | {_cell(p, 'max')} | {crashed[0]} / {crashed[1]} |"
                    )
    return "\n".join(lines)


def controllers_table(cond: Path, back: Path) -> str:
    """Per method, back-calculation against the paper's conditional integration on the same
    cases: the fraction with a lower RMS and the median RMS difference."""
    import pyarrow.parquet as pq

    from rtalloc.campaign.results import median_interval, win_fraction

    rows_c = pq.read_table(cond / "flights.parquet").to_pylist()
    rows_b = pq.read_table(back / "flights.parquet").to_pylist()
    lines = [
        f"| {back.name}: method | back-calculation lower RMS (95 % CI) | median RMS change [mm] "
        "(95 % CI) | median max-error change [mm] | crashed or lost: conditional / back |",
        "|---|---|---|---|---|",
    ]
    for m in sorted({r["method"] for r in rows_c}, key=list(BASELINES + SQP).index):
        c = {r["case"]: r for r in rows_c if r["method"] == m}
        b = {r["case"]: r for r in rows_b if r["method"] == m}
        cases = sorted(set(c) & set(b))
        rc = np.array([c[k]["rms_error_m"] for k in cases])
        rb = np.array([b[k]["rms_error_m"] for k in cases])
        mc = np.array([c[k]["max_error_m"] for k in cases])
        mb = np.array([b[k]["max_error_m"] for k in cases])
        ok = np.isfinite(rc) & np.isfinite(rb)
        w = win_fraction(int(np.count_nonzero(rb < rc)), len(cases))
        d = (rb - rc)[ok] * 1e3
        lo, hi = median_interval(d)
        dm = float(np.median((mb - mc)[ok])) * 1e3
        crashed = (
            f"{sum(bool(c[k]['crashed']) for k in cases)} / "
            f"{sum(bool(b[k]['crashed']) for k in cases)}"
        )
        lines.append(
            f"| {m} | {100 * w['fraction']:.1f} % ({100 * w['ci95'][0]:.1f}-"
            f"{100 * w['ci95'][1]:.1f}) | {np.median(d):.1f} ({lo:.1f} to {hi:.1f}) | {dm:.1f} "
            f"| {crashed} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "--controllers":
        print(controllers_table(Path(args[1]), Path(args[2])))
    else:
        print(envelope_table([Path(a) for a in args]))

"""The console script."""

from __future__ import annotations

import subprocess
import sys

from rtalloc.cli import main


def test_help_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "rtalloc.cli", "--help"], capture_output=True, text=True, check=True
    )
    assert "allocate" in out.stdout


def test_allocate_prints_each_method(capsys) -> None:
    assert main(["allocate", "--tau", "6", "0", "0"]) == 0
    out = capsys.readouterr().out
    for name in ("analytic ", "analytic-saturated", "sqp "):
        assert name in out
    assert "converged" in out and "saturated" in out


def test_allocate_reports_bad_input(capsys) -> None:
    assert main(["allocate", "--tau", "nan", "0", "0", "--method", "sqp"]) == 2
    assert "finite" in capsys.readouterr().err

"""The console script."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys

import pytest

from rtalloc.cli import main
from rtalloc.cli_args import Terminated, TermSignal, run_command, sigterm_as_interrupt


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


@pytest.fixture
def sigterm_default():
    """SIGTERM at its default disposition for the test, whatever the run inherited."""
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGTERM, old)


def test_sigterm_raises_terminated_within_and_is_restored_after(sigterm_default) -> None:
    with pytest.raises(Terminated), sigterm_as_interrupt() as term:
        assert term.installed
        signal.raise_signal(signal.SIGTERM)  # the handler runs as the call returns
        pytest.fail("SIGTERM did not stop the block")
    assert term.arrived
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    assert issubclass(Terminated, KeyboardInterrupt)  # every Ctrl-C clean stop handles it


def test_a_sigterm_the_parent_ignores_stays_ignored(sigterm_default) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with sigterm_as_interrupt() as term:
        signal.raise_signal(signal.SIGTERM)
    assert not term.installed and not term.arrived
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN


def test_a_sigterm_after_the_command_returned_is_only_recorded() -> None:
    term = TermSignal()
    with pytest.raises(Terminated):
        term(signal.SIGTERM, None)
    term.done = True
    term(signal.SIGTERM, None)  # nothing raised: the command's own status stands
    assert term.arrived


def test_run_command_exit_status_for_ctrl_c_and_sigterm(capsys) -> None:
    def raising(exc: type[BaseException]):
        def func(args: argparse.Namespace) -> int:
            raise exc

        return func

    assert run_command(raising(KeyboardInterrupt), argparse.Namespace()) == 130
    assert capsys.readouterr().err == "interrupted\n"
    assert run_command(raising(Terminated), argparse.Namespace()) == 143
    assert capsys.readouterr().err == "terminated\n"


def test_main_gives_143_when_sigterm_stopped_a_command_that_returns_130(
    sigterm_default, monkeypatch, tmp_path
) -> None:
    """A campaign stopped by SIGTERM: its clean stop (KeyboardInterrupt, 130) becomes 143."""
    import rtalloc.cli as cli

    def campaign(args: argparse.Namespace) -> int:
        try:
            signal.raise_signal(signal.SIGTERM)
        except KeyboardInterrupt:
            return 130  # what the campaign command returns after keeping its flights
        return 0

    monkeypatch.setattr(cli, "_campaign", campaign)
    assert main(["campaign", str(tmp_path / "spec.toml"), "--out", str(tmp_path)]) == 143
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL

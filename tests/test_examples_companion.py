"""The companion-computer example (examples/companion) is what the code accepts: its TOML loads
as a BridgeConfig and the unit's ExecStart parses as a firmware-bridge command line."""

from __future__ import annotations

import shlex
from pathlib import Path

from firmware_bridge.cli import build_parser
from firmware_bridge.config import BridgeConfig

FOLDER = Path(__file__).resolve().parents[1] / "examples" / "companion"


def _exec_start() -> list[str]:
    text = (FOLDER / "firmware-bridge.service").read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    return shlex.split(line.removeprefix("ExecStart="))


def test_the_example_config_loads_with_real_time_and_an_endless_planner_wait() -> None:
    cfg = BridgeConfig.from_toml(FOLDER / "bridge.toml")
    assert cfg.rt_priority == 50 and cfg.lock_memory and cfg.setpoint_wait == 0.0
    assert cfg.max_state_age == 0.25 and cfg.min_state_rate == 10.0


def test_the_unit_runs_the_daemon_in_service_mode_on_a_serial_port() -> None:
    argv = _exec_start()
    assert argv[0].endswith("/firmware-bridge")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.verbose
    assert args.connect.startswith("/dev/serial/by-id/") and args.baud == 921600
    assert args.setpoints == "udpin:127.0.0.1:14600" and args.config == "/etc/rtalloc/bridge.toml"
    unit = (FOLDER / "firmware-bridge.service").read_text()
    assert "Restart=on-failure" in unit and "RestartPreventExitStatus=3 4" in unit

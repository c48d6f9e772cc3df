"""Interoperability: MAVSDK (the native binding, mavsdk >= 4) flies the SITL peer unchanged."""

from __future__ import annotations

import asyncio
import inspect
import socket
import subprocess
import sys

import premise
import pytest
from bridge_rig import sample
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action.action import ActionAsync
from mavsdk.asyncio.plugins.offboard.offboard import Attitude, OffboardAsync
from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

MAVSDK_OFFBOARD = 11  # mavsdk's FlightMode.OFFBOARD

pytestmark = pytest.mark.e2e


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def first(source):
    if inspect.isawaitable(source):
        source = await source
        if not hasattr(source, "__aiter__"):
            return source
    async for value in source:
        return value
    return None


async def fly(port: int) -> dict:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    out: dict = {}
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None
        action, offboard, tel = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        await action.arm()
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        out["mode"] = int(await first(tel.flight_mode()))
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.36))  # above the 0.32 hover
        await asyncio.sleep(2.5)
        out["down_m"] = (await first(tel.position_velocity_ned())).position.down_m
        await offboard.set_attitude(Attitude(5.0, 0.0, 0.0, 0.32))
        await asyncio.sleep(1.5)
        out["roll_deg"] = (await first(tel.attitude_euler())).roll_deg
        await offboard.stop()
        await asyncio.sleep(1.2)
        out["mode_after"] = int(await first(tel.flight_mode()))
    return out


def test_mavsdk_offboard_set_attitude_flies_the_peer() -> None:
    port = free_port()
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "firmware_bridge",
            "sitl",
            "--connect",
            f"udpout:127.0.0.1:{port}",
            "--flavor",
            "px4",
            "--duration",
            "40",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sample(peer.pid)  # the flight's premise (tests/premise.py)
    try:
        out = asyncio.run(asyncio.wait_for(fly(port), 35))
    finally:
        peer.terminate()
        peer.wait(10)
    assert out["mode"] == MAVSDK_OFFBOARD
    down = out["down_m"]
    if premise.bounded("MAVSDK climbed 1 m", down < -1.0, f"down {down:.2f} m"):
        assert down < -1.0  # climbed
    else:
        assert down < -0.5
    assert abs(out["roll_deg"] - 5.0) < 1.0  # the 5 deg roll target is followed
    assert out["mode_after"] != MAVSDK_OFFBOARD  # MAVSDK's stop switched to hold

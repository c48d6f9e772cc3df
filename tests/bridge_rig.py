"""Helpers of the process-level bridge tests: free ports, spawning the SITL peer and the
daemon as separate processes, a ground-station-like monitor link, and log readers."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import premise
import pytest
from pymavlink import mavutil

from firmware_bridge import frames
from firmware_bridge.link import MavLink, mavlink2

M = mavlink2
DEG = math.pi / 180
HOP = "t,x,y,z\n0,0,0,0\n2,0,0,1\n5,1,0,1\n8,1,0,0\n"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def started_peer_ports(proc: subprocess.Popen) -> tuple[int, int]:
    """The ports a ``sitl`` process says it bound (first line), for its two links; 0 for a
    link that does not listen. Fails with the process's stderr when it did not start."""
    line = proc.stdout.readline()
    if "SITL peer" not in line:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"the SITL peer did not start: {line!r}\nstderr: {err[-3000:]}")
    urls = line.split(" on ", 1)[1].split(";", 1)[0].split(", ")
    ports = [int(u.rpartition(":")[2]) if u.startswith("udpin:") else 0 for u in urls]
    return ports[0], ports[1]


def spawn(
    *args: str,
    preexec_fn: Callable[[], None] | None = None,
    env: dict[str, str] | None = None,
) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_bridge", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=preexec_fn,
        env=None if env is None else {**os.environ, **env},
    )
    sample(proc.pid)
    return proc


def sample(pid: int, ours: bool = True) -> None:
    """Count ``pid`` (and this test process, which runs relays and monitors) among the
    running test's flight processes (:mod:`premise`; ``ours``: not a real autopilot)."""
    sampler = premise.current["sampler"]
    if sampler is not None:
        sampler.add(os.getpid())
        sampler.add(pid, ours)


class Monitor:
    """A ground-station-like link to the peer's second port."""

    def __init__(self, port: int, key: bytes | None = None) -> None:
        self.link = MavLink(f"udpout:127.0.0.1:{port}", 1, 190, signing_key=key)
        self.last: dict[str, object] = {}
        self.modes: list[int] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.link.mav.heartbeat_send(M.MAV_TYPE_GCS, 8, 0, 0, 4)
            for m in self.link.poll():
                self.last[m.get_type()] = m
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.modes.append(int(m.custom_mode))
            time.sleep(0.05)

    def wait_until(self, predicate, timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.1)
            if predicate(self):
                return True
        return False

    def in_mode(self, mode: int) -> bool:
        return bool(self.modes) and self.modes[-1] == mode

    def altitude(self) -> float:
        lp = self.last.get("LOCAL_POSITION_NED")
        return -lp.z if lp is not None else 0.0

    def close(self) -> None:
        self.link.close()


def expect(
    mon: Monitor,
    d: subprocess.Popen,
    predicate: Callable[[Monitor], bool],
    tmp: Path | None = None,
    timeout: float = 60.0,
) -> None:
    """Wait until ``predicate(mon)`` holds while the daemon ``d`` gets the vehicle there.

    The timeout is generous because it bounds only how long a loaded CI machine may take to
    start two Python processes and walk the daemon's stages (about 12 s unloaded, 14 s beside
    three CPU burners on 2 cores); it is not the property under test. A daemon that exits
    first fails at once; either failure says how far the daemon got and what it printed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and d.poll() is None:
        mon.pump(0.1)
        if predicate(mon):
            return
    if predicate(mon):
        return
    exited = d.poll()
    if exited is None:
        d.send_signal(signal.SIGINT)
    try:
        out, err = d.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        d.kill()
        out, err = d.communicate()
    summary = {}
    if tmp is not None:
        try:
            summary = json.loads((tmp / "logs" / "bridge.json").read_text())
        except (OSError, ValueError):
            pass
    state = "still running" if exited is None else f"exited {exited}"
    raise AssertionError(
        f"not reached in {timeout} s (daemon {state}; "
        f"stage {summary.get('stage')}; outcome {summary.get('outcome')}; "
        f"monitor saw {sorted(mon.last)}, modes {mon.modes[-3:]}, altitude {mon.altitude():.2f})\n"
        f"events: {summary.get('events')}\nstdout: {out[-3000:]}\nstderr: {err[-3000:]}"
    )


def start_hop(rig, flavor: str, env: dict[str, str] | None = None):
    """Peer, monitor and daemon flying the short HOP path; returns (daemon, monitor, tmp)."""
    peer, daemon, monitor, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    _, port, mport = peer(flavor)
    mon = monitor(mport)
    d = daemon(flavor, f"udpout:127.0.0.1:{port}", "--trajectory", str(tmp / "hop.csv"), env=env)
    return d, mon, tmp


def start_udpin_hop(rig, flavor: str = "px4"):
    """The daemon listening on ``udpin`` (as for PX4 SITL's onboard link) and the peer sending
    to it, flying the HOP path; returns (daemon, peer process, peer monitor port, tmp, port)."""
    peer, daemon, _, tmp = rig
    (tmp / "hop.csv").write_text(HOP)
    dport = free_port()
    d = daemon(flavor, f"udpin:127.0.0.1:{dport}", "--trajectory", str(tmp / "hop.csv"))
    time.sleep(0.5)
    p, _, mport = peer(flavor, daemon_in=dport)
    return d, p, mport, tmp, dport


@pytest.fixture
def rig(tmp_path: Path):
    procs: list[subprocess.Popen] = []
    monitors: list[Monitor] = []

    def peer(flavor: str, *extra: str, key: Path | None = None, daemon_in: int | None = None):
        # Port 0: the peer binds free ports itself and names them (a port found free here
        # could be taken by another worker's socket before the peer binds it).
        first = f"udpout:127.0.0.1:{daemon_in}" if daemon_in else "udpin:127.0.0.1:0"
        args = ["sitl", "--connect", first, "--connect", "udpin:127.0.0.1:0",
                "--flavor", flavor, *extra]  # fmt: skip
        if key:
            args += ["--signing-key", str(key)]
        proc = spawn(*args)
        procs.append(proc)
        p1, p2 = started_peer_ports(proc)
        return proc, p1, p2

    def daemon(flavor: str, url: str, *extra: str, preexec_fn=None, env=None) -> subprocess.Popen:
        proc = spawn("run", "--connect", url, "--flavor", flavor, "--log-dir",
                     str(tmp_path / "logs"), *extra, preexec_fn=preexec_fn, env=env)  # fmt: skip
        procs.append(proc)
        return proc

    def monitor(port: int, key: bytes | None = None) -> Monitor:
        m = Monitor(port, key)
        monitors.append(m)
        return m

    yield peer, daemon, monitor, tmp_path
    for m in monitors:
        m.close()
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()


def finish(proc: subprocess.Popen, timeout: float = 90.0) -> tuple[int, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out + err


def stage_of(tmp: Path) -> str | None:
    try:
        return json.loads((tmp / "logs" / "bridge.json").read_text())["stage"]
    except (OSError, ValueError, KeyError):
        return None


def read_tlog(path: Path) -> list:
    log = mavutil.mavlink_connection(str(path))
    msgs = []
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            msgs.append(m)
    return msgs


def check_setpoints(msgs: list, bounds_deg=(14.0, 14.0, 7.0)) -> int:
    """Every SET_ATTITUDE_TARGET: unit quaternion, thrust in [0, 1], angles inside Table II."""
    n = 0
    for m in msgs:
        if m.get_type() != "SET_ATTITUDE_TARGET":
            continue
        n += 1
        q = list(m.q)
        assert abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-6
        assert 0.0 <= m.thrust <= 1.0 and math.isfinite(m.thrust)
        angles = frames.world_euler_from_ned_quaternion(q)
        for a, b in zip(angles, bounds_deg, strict=True):
            assert abs(a) <= b * DEG + 1e-6
    return n


def assert_tracking(err, bound: float) -> float:
    """RMS of the position error ``err`` (n, 3) below ``bound`` [m]; returns it.

    The bounds are this machine's figures when it gives the flights their CPU. A flight whose
    own processes were starved (:mod:`premise`: measured on them, not on the machine) may
    exceed it; then only that the path was flown (RMS < 0.5 m) is asserted, and the check is
    counted as excused (a run with more than 10 % excused fails)."""
    rms = float(np.sqrt(np.mean(np.sum(np.asarray(err) ** 2, axis=1))))
    if premise.bounded(f"tracking RMS < {bound} m", rms < bound, f"RMS {rms:.3f} m"):
        assert rms < bound, rms
    else:
        assert rms < 0.5, rms
    return rms

"""Real autopilots for the tests: ArduCopter and PX4 SITL from ``../shared/sitl`` (its README).

:func:`start_px4` and :func:`start_arducopter` start one in its own temporary working
directory, as instance N of this pytest worker (``gwN``; 0 without xdist), so flights on several
workers run side by side on their own ports; :meth:`Autopilot.stop` ends it by its PID (SIGTERM
to its process group, SIGKILL after a few seconds), and the :func:`autopilots` fixture does so
whatever the test's outcome. A missing or non-executable kit is a test failure naming the path,
never a skip: CI has the kit beside the clone.

:class:`Observer` is an independent MAVLink connection to another port of the same autopilot
(PX4: its ground-station link; ArduCopter: serial 1), read by pymavlink's own parser in a
thread: what the autopilot itself says about its mode, arming and landed state, not what the
daemon's log says.

PX4's kit holds ``bin/px4`` and, for each of its modules, a file ``px4-NAME`` that the startup
scripts run as a command: upstream they are symlinks to ``px4``; the copy in ``shared/`` has
them as plain 3-byte files without execute permission. The rig makes its own ``bin/`` of
symlinks in the working directory.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from bridge_rig import sample
from pymavlink import mavutil

from firmware_bridge.link import mavlink2 as M

ROOT = Path(__file__).resolve().parents[1]
#: The kit: ``RTALLOC_SITL_DIR`` or ``shared/sitl`` beside the project's folder.
SITL_DIR = Path(os.environ.get("RTALLOC_SITL_DIR", ROOT.parent / "shared" / "sitl"))
ARDUCOPTER = SITL_DIR / "ardupilot" / "arducopter"
COPTER_PARM = SITL_DIR / "ardupilot" / "copter.parm"
PX4_BIN = SITL_DIR / "px4" / "bin" / "px4"
PX4_ETC = SITL_DIR / "px4" / "etc"
#: ArduPilot's autotest home (Canberra model flying field), as its README starts it.
HOME = "-35.363261,149.165230,584,353"
MAV_LANDED_STATE_ON_GROUND = 1


def _executable(path: Path) -> Path:
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(f"real-autopilot kit missing or not executable: {path} (see shared/sitl)")
    return path


def worker_instance() -> int:
    """This pytest worker's instance number (``gw3`` -> 3; 0 without xdist)."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    return int(name[2:]) if name.startswith("gw") and name[2:].isdigit() else 0


def _listening(port: int) -> bool:
    """A TCP socket listens on ``port`` (read from /proc: connecting would be a client)."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if int(parts[1].rsplit(":", 1)[1], 16) == port and parts[3] == "0A":
                return True
    return False


@dataclass
class Autopilot:
    """A running SITL: what the daemon connects to, and where an observer listens."""

    kind: str  # "px4" or "ardupilot"
    instance: int
    proc: subprocess.Popen
    workdir: Path
    console: Path
    daemon_url: str
    observer_url: str
    flavor: str = field(init=False)

    def __post_init__(self) -> None:
        self.flavor = "px4" if self.kind == "px4" else "ardupilot"

    def output(self) -> str:
        try:
            return self.console.read_text(errors="replace")
        except OSError:
            return ""

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        """SIGTERM to its process group, then SIGKILL after 5 s: by PID, never by name."""
        if self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(5)


def _spawn(cmd: list[str], workdir: Path, env: dict[str, str] | None = None) -> tuple:
    console = workdir / "console.log"
    out = console.open("w")
    proc = subprocess.Popen(
        cmd, cwd=workdir, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        env=None if env is None else {**os.environ, **env}, start_new_session=True,
    )  # fmt: skip
    out.close()
    sample(proc.pid, ours=False)  # one of the flight's processes (premise.py), not ours
    return proc, console


def _px4_bin(workdir: Path) -> Path:
    """``bin/`` with ``px4`` and its module commands as symlinks (see the module docstring)."""
    src = _executable(PX4_BIN).parent
    dst = workdir / "bin"
    dst.mkdir()
    (dst / "px4").symlink_to(PX4_BIN)
    for f in src.iterdir():
        if f.name.startswith("px4-"):
            if f.suffix == ".sh":
                (dst / f.name).write_bytes(f.read_bytes())
            else:
                (dst / f.name).symlink_to("px4")
    return dst / "px4"


def start_px4(tmp: Path, instance: int | None = None, timeout: float = 60.0) -> Autopilot:
    """PX4 SITL with its SIH quadrotor, ready for take-off ("Ready for takeoff!")."""
    n = worker_instance() if instance is None else instance
    workdir = tmp / f"px4-{n}"
    workdir.mkdir()
    exe = _px4_bin(workdir)
    env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim", "HEADLESS": "1"}
    proc, console = _spawn([str(exe), "-i", str(n), "-d", str(PX4_ETC)], workdir, env)
    ap = Autopilot(
        "px4", n, proc, workdir, console,
        daemon_url=f"udpin:0.0.0.0:{14540 + n}", observer_url=f"udpout:127.0.0.1:{18570 + n}",
    )  # fmt: skip
    end = time.monotonic() + timeout
    while "Ready for takeoff" not in ap.output():
        if not ap.running() or time.monotonic() > end:
            ap.stop()
            pytest.fail(f"PX4 SITL not ready in {timeout:g} s:\n{ap.output()[-3000:]}")
        time.sleep(0.2)
    return ap


def start_arducopter(
    tmp: Path, instance: int | None = None, serial0: str | None = None, timeout: float = 30.0
) -> Autopilot:
    """ArduCopter SITL (built-in quad, stock copter.parm, parameters wiped). Serial 0 is TCP
    5760 + 10 N (it waits there for a client before it boots) or ``serial0`` (e.g.
    ``uart:/dev/pts/5:57600``); the observer uses serial 1 (TCP 5762 + 10 N)."""
    n = worker_instance() if instance is None else instance
    workdir = tmp / f"arducopter-{n}"
    workdir.mkdir()
    cmd = [
        str(_executable(ARDUCOPTER)), "--model", "quad", "--speedup", "1", "-I", str(n), "-w",
        "--defaults", str(COPTER_PARM), "--home", HOME,
    ]  # fmt: skip
    if serial0 is not None:
        cmd += ["--serial0", serial0]
    proc, console = _spawn(cmd, workdir)
    port = 5760 + 10 * n
    ap = Autopilot(
        "ardupilot", n, proc, workdir, console,
        daemon_url=f"tcp:127.0.0.1:{port}", observer_url=f"tcp:127.0.0.1:{port + 2}",
    )  # fmt: skip
    wait_for = port if serial0 is None else port + 2
    end = time.monotonic() + timeout
    while not _listening(wait_for):
        if not ap.running() or time.monotonic() > end:
            ap.stop()
            pytest.fail(f"ArduCopter SITL not listening on {wait_for}:\n{ap.output()[-3000:]}")
        time.sleep(0.1)
    return ap


class Observer:
    """pymavlink's own connection to another port of the autopilot, read in a thread."""

    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.conn = mavutil.mavlink_connection(
            ap.observer_url, source_system=255, source_component=190, autoreconnect=True
        )
        self.heartbeats: list[tuple[float, int, bool]] = []  # (time, custom_mode, armed)
        self.landed_state: int | None = None
        self.altitude: float | None = None  # up, from LOCAL_POSITION_NED [m]
        self.max_altitude = -float("inf")
        self.lost = False
        self._last_hb = self._requested = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except OSError:  # the autopilot went away (its end is judged by the test)
                self.lost = True
                time.sleep(0.2)

    def _step(self) -> None:
        now = time.monotonic()
        if now - self._last_hb >= 1.0:
            self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, 8, 0, 0, 0)
            self._last_hb = now
        if self.ap.kind == "ardupilot" and now - self._requested >= 5.0:
            for msg_id, hz in ((245, 2.0), (32, 5.0)):  # ESS, LOCAL_POSITION_NED
                self.conn.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
            self._requested = now
        m = self.conn.recv_match(blocking=True, timeout=0.2)
        if m is None or m.get_srcComponent() != 1:
            return
        t = m.get_type()
        if t == "HEARTBEAT" and m.type not in (6, 18):  # not a GCS or onboard computer
            armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.heartbeats.append((now, int(m.custom_mode), armed))
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = int(m.landed_state)
        elif t == "LOCAL_POSITION_NED":
            self.altitude = -float(m.z)
            self.max_altitude = max(self.max_altitude, self.altitude)

    @property
    def armed(self) -> bool | None:
        return self.heartbeats[-1][2] if self.heartbeats else None

    @property
    def ever_armed(self) -> bool:
        return any(a for _, _, a in self.heartbeats)

    def wait(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self):
                return True
            time.sleep(0.1)
        return bool(predicate(self))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        try:
            self.conn.close()
        except (OSError, AttributeError):  # pymavlink: a TCP link that never reconnected
            pass


def observe(ap: Autopilot, timeout: float = 60.0) -> Observer:
    """An :class:`Observer` of ``ap``, once its port is there (ArduCopter's serial 1 listens
    only after it booted, which waits for the daemon's connection on serial 0)."""
    if ap.kind == "ardupilot":
        port = int(ap.observer_url.rsplit(":", 1)[1])
        end = time.monotonic() + timeout
        while not _listening(port):
            if not ap.running() or time.monotonic() > end:
                pytest.fail(f"ArduCopter serial 1 ({port}) not listening:\n{ap.output()[-2000:]}")
            time.sleep(0.1)
    return Observer(ap)


@dataclass
class Rig:
    """What :func:`autopilots` yields: start autopilots and observers, all stopped after."""

    tmp: Path
    started: list[Autopilot] = field(default_factory=list)
    observers: list[Observer] = field(default_factory=list)

    def start(self, kind: str, **kw) -> Autopilot:
        ap = start_px4(self.tmp, **kw) if kind == "px4" else start_arducopter(self.tmp, **kw)
        self.started.append(ap)
        return ap

    def observe(self, ap: Autopilot, timeout: float = 60.0) -> Observer:
        obs = observe(ap, timeout)
        self.observers.append(obs)
        return obs


@pytest.fixture
def autopilots(tmp_path: Path):
    rig = Rig(tmp_path)
    yield rig
    for obs in rig.observers:
        obs.close()
    for ap in rig.started:
        ap.stop()


class LandRefusingRelay:
    """A UDP relay between a PX4 SITL's onboard link and the daemon that answers every LAND
    command itself with TEMPORARILY_REJECTED and keeps it from the autopilot: a PX4 that
    refuses LAND (as SIH did, with "No valid data from Baro/Compass"), every other message
    carried both ways untouched. It takes PX4's port (bind before the daemon would); the
    daemon connects with :attr:`daemon_url`."""

    def __init__(self, ap: Autopilot) -> None:
        self.vehicle_port = int(ap.daemon_url.rsplit(":", 1)[1])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.vehicle_port))
        self.sock.setblocking(False)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            self.daemon_port = probe.getsockname()[1]
        self.daemon_url = f"udpin:127.0.0.1:{self.daemon_port}"
        self.refused = 0
        self._vehicle: tuple[str, int] | None = None
        self._mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parser = M.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> LandRefusingRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()

    def _run(self) -> None:
        daemon = ("127.0.0.1", self.daemon_port)
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.01)[0]:
                continue
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                continue
            if addr[1] != self.daemon_port:
                self._vehicle = addr
                self.sock.sendto(data, daemon)
            elif not self._refuse_land(data, daemon) and self._vehicle is not None:
                self.sock.sendto(data, self._vehicle)

    def _refuse_land(self, data: bytes, daemon: tuple[str, int]) -> bool:
        """True (and the refusal sent) when the datagram holds a LAND command."""
        msgs = self._parser.parse_buffer(data) or []
        land = [
            m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_NAV_LAND
        ]
        for m in land:
            ack = M.MAVLink_command_ack_message(
                M.MAV_CMD_NAV_LAND, M.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0,
                m.get_srcSystem(), m.get_srcComponent(),
            )  # fmt: skip
            self.sock.sendto(ack.pack(self._mav), daemon)
            self.refused += 1
        return bool(land)

"""Our TIMESYNC requests go out last, after the setpoint they accompany (``Session``, Python).

ArduPilot answers a request with the time it estimates the request arrived: its last read less
the request and every byte still buffered after it, at the port's nominal baud. Bytes sent
just after a request therefore date the answer before the request left, and the daemon must
refuse it (``timesync_refused_behind``): on ArduCopter SITL over TCP, 150 bytes after the
request moved the answer 13 ms earlier, and a clean-clone run saw 4 of 170 replies refused
while the request went out 2 ms before each tick's setpoint. The peer's model of it is tested
in ``tests/test_sitl_timesync.py``.

Real sockets on loopback: the daemon's side is a ``Session`` sending to a socket read here, in
the order the datagrams left."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.config import BridgeConfig
from firmware_bridge.flavors import get_flavor
from firmware_bridge.session import STREAMING, Session

M = mavlink


def _listener() -> tuple[socket.socket, int]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.0)
    return sock, sock.getsockname()[1]


def _sent(sock: socket.socket) -> list[str]:
    """The message names of the datagrams that arrived, in their order."""
    parser = M.MAVLink(None)
    parser.robust_parsing = True  # as the daemon's own decoding: every frame, in order
    names: list[str] = []
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return names
        names += [m.get_type() for m in parser.parse_buffer(data) or []]


def _session(port: int) -> Session:
    s = Session(f"udpout:127.0.0.1:{port}", get_flavor("ardupilot"), BridgeConfig())
    s.setpoints.use_hover(0.4)
    return s


def test_while_setpoints_stream_each_request_follows_a_setpoint_and_nothing_follows_it() -> None:
    """Streaming level setpoints at 50 Hz (``Session.wait``, as before arming): the requests
    go on (faster while the rate is unknown: about 4 a second), each one right after a
    setpoint, the first one too (never sent just before the stream's first setpoint)."""
    sock, port = _listener()
    s = _session(port)
    s.stream = "level"
    s.wait(lambda: False, 1.5)
    names = [n for n in _sent(sock) if n in ("SET_ATTITUDE_TARGET", "TIMESYNC")]
    s.close()
    sock.close()
    at = [i for i, n in enumerate(names) if n == "TIMESYNC"]
    assert len(at) >= 3, names
    assert names.count("SET_ATTITUDE_TARGET") >= 40, names
    for i in at:
        assert i > 0 and names[i - 1] == "SET_ATTITUDE_TARGET", names[max(i - 3, 0) : i + 3]


def test_each_request_goes_after_the_setpoint_it_was_due_with() -> None:
    """One setpoint with a request due: the request is sent after it (the setpoint's own
    hook), not by the heartbeat before it; the heartbeat right after sends none (a stream
    runs: a setpoint went out within ``STREAMING``)."""
    sock, port = _listener()
    s = _session(port)
    s.setpoints.send_level()
    s.heartbeat()
    names = _sent(sock)
    s.close()
    sock.close()
    assert names[:2] == ["SET_ATTITUDE_TARGET", "TIMESYNC"], names
    assert names.count("TIMESYNC") == 1, names


def test_without_a_stream_the_heartbeat_sends_the_requests() -> None:
    """No setpoint (waiting for the vehicle, securing after the hand-over to LAND): the
    heartbeat sends the requests when due, once the last setpoint is ``STREAMING`` old."""
    sock, port = _listener()
    s = _session(port)
    s.setpoints.send_level()
    first = _sent(sock)
    time.sleep(STREAMING + 0.05)
    s.wait(lambda: False, 0.8)  # nothing streamed: the heartbeat's requests only
    later = _sent(sock)
    s.close()
    sock.close()
    assert first.count("TIMESYNC") == 1, first
    assert later.count("TIMESYNC") >= 2 and "SET_ATTITUDE_TARGET" not in later, later

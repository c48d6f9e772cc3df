"""The flight loop's wait on its links (``Session.receive_for``, the loop's ``idle``): what
arrives is digested as it arrives, the wait lasts its timeout, and nothing makes it spin.

Real sockets on loopback; the bounds on time are wide (a loaded machine delays threads), the
bounds on work are counts."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from firmware_bridge.config import BridgeConfig
from firmware_bridge.flavors import get_flavor
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.session import Session

M = mavlink2


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session(url: str, config: BridgeConfig | None = None) -> Session:
    return Session(url, get_flavor("px4"), config or BridgeConfig())


def counting_polls(monkeypatch: pytest.MonkeyPatch, s: Session) -> list[float]:
    calls: list[float] = []
    poll = s.poll

    def counted(budget: float = 0.004, count_budget: bool = True) -> None:
        calls.append(budget)
        poll(budget, count_budget)

    monkeypatch.setattr(s, "poll", counted)
    return calls


def heartbeat(link: MavLink) -> None:
    link.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0)


def test_what_arrives_in_the_wait_is_digested_when_it_arrives() -> None:
    """A vehicle's heartbeat sent 50 ms into a 1 s wait is digested long before the wait ends,
    and the wait lasts at least its timeout."""
    port = free_port()
    s = session(f"udpin:127.0.0.1:{port}")
    vehicle = MavLink(f"udpout:127.0.0.1:{port}", 1, 1)
    sent: list[float] = []

    def later() -> None:
        time.sleep(0.05)
        sent.append(s.now())
        heartbeat(vehicle)

    try:
        th = threading.Thread(target=later)
        t0 = time.perf_counter()
        th.start()
        s.receive_for(1.0)
        waited = time.perf_counter() - t0
        th.join()
        assert waited >= 1.0
        assert s.vehicle.vehicle == (1, 1)
        assert 0.0 <= s.vehicle.state.heartbeat_time - sent[0] < 0.8  # not at the wait's end
    finally:
        vehicle.close()
        s.close()


def test_a_flood_from_another_sender_does_not_make_the_wait_spin(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Locked onto the vehicle without the kernel's filter, the link drops other senders'
    datagrams: a wait woken by one that reads nothing sleeps out its time instead of polling
    each datagram of a flood."""
    port = free_port()
    s = session(f"udpin:127.0.0.1:{port}", BridgeConfig(udp_kernel_filter=False))
    s.link.lock_peer(("127.0.0.1", 9))  # the vehicle: not the flooder
    flooder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop = threading.Event()
    polls = counting_polls(monkeypatch, s)

    def flood() -> None:
        while not stop.is_set():
            flooder.sendto(b"\xfd" + bytes(30), ("127.0.0.1", port))
            time.sleep(0.0005)

    th = threading.Thread(target=flood)
    try:
        th.start()
        time.sleep(0.01)
        t0 = time.perf_counter()
        s.receive_for(0.2)
        waited = time.perf_counter() - t0
        assert waited >= 0.2
        assert 1 <= len(polls) <= 2, polls
        assert s.link.transport.counters["other_source"] > 0  # the flood was there and dropped
    finally:
        stop.set()
        th.join()
        flooder.close()
        s.close()


def test_the_wait_ending_amid_a_queue_leaves_the_rest_to_the_tick_uncounted() -> None:
    """5,000 datagrams queued, a 1 ms wait: the wait reads some and stops at its end without
    counting ``poll_budget`` (that counter says a poll could not keep up; the wait's end is
    its own deadline); the next poll reads the rest."""
    port = free_port()
    s = session(f"udpin:127.0.0.1:{port}")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(5000):
            raw.sendto(b"\x00junk", ("127.0.0.1", port))
        s.receive_for(0.001)
        first = s.link.counters["bad_frame"]
        assert 0 < first < 5000
        assert s.link.counters["poll_budget"] == 0
        s.poll(10.0)
        assert s.link.counters["bad_frame"] == 5000
    finally:
        raw.close()
        s.close()


def test_a_link_with_nothing_to_wait_on_sleeps(monkeypatch: pytest.MonkeyPatch) -> None:
    """A TCP client whose vehicle is not listening has no descriptor to wait on: the wait
    sleeps its time and polls nothing."""
    s = session(f"tcp:127.0.0.1:{free_port(socket.SOCK_STREAM)}")
    polls = counting_polls(monkeypatch, s)
    try:
        t0 = time.perf_counter()
        s.receive_for(0.1)
        assert time.perf_counter() - t0 >= 0.1
        assert polls == []
    finally:
        s.close()


def test_a_hang_up_in_the_wait_is_read_once_then_slept_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The vehicle's TCP server accepts, then closes: the wait is woken by the hang-up, the
    poll drops the connection, and the rest of the wait is slept, not spun."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        s = session(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
        try:
            conn, _ = srv.accept()
            s.poll()  # the connection is finished on the daemon's side
            assert s.link.fileno() is not None
            conn.close()
            polls = counting_polls(monkeypatch, s)
            t0 = time.perf_counter()
            s.receive_for(0.2)
            assert time.perf_counter() - t0 >= 0.2
            assert len(polls) == 1
            assert s.link.counters["tcp_disconnect"] == 1
            assert s.link.fileno() is None  # being reopened
        finally:
            s.close()

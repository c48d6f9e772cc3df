"""The link under attack: forged signatures, CPU amplification, floods, foreign senders."""

from __future__ import annotations

import resource
import socket
import struct
import time

import pytest

from firmware_bridge import framing
from firmware_bridge.link import MAX_DATAGRAM, MAX_UDP_CLIENTS, MavLink, mavlink2

KEY = bytes(range(32))


def _drain(link: MavLink, seconds: float = 0.3) -> list:
    got: list = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        got.extend(link.poll())
        time.sleep(0.002)
    return got


def _resign(frame: bytes, timestamp: int, key: bytes | None) -> bytes:
    """``frame`` (signed) with another timestamp; signature valid for ``key``, junk if None."""
    body = bytearray(frame[:-12]) + timestamp.to_bytes(6, "little")
    import hashlib

    sig = hashlib.sha256(key + bytes(body)).digest()[:6] if key else b"\x55" * 6
    return bytes(body) + sig


@pytest.mark.parametrize("forger_key", [None, b"w" * 32], ids=["junk-signature", "wrong-key"])
def test_forged_future_timestamp_cannot_lock_out_the_genuine_stream(forger_key) -> None:
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, signing_key=KEY)
    port = rx.local_address[1]
    tx = MavLink(f"udpout:127.0.0.1:{port}", 1, 1, signing_key=KEY)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = mavlink2.MAVLink(None, 1, 1)
    sender.signing.secret_key = KEY
    sender.signing.sign_outgoing = True
    sender.signing.timestamp = 1
    template = bytes(sender.heartbeat_encode(2, 12, 0, 0, 3).pack(sender))
    for _ in range(20):  # CRC-valid frames of the genuine stream with the largest timestamp
        raw.sendto(_resign(template, 2**48 - 1, forger_key), ("127.0.0.1", port))
    genuine = 0
    for i in range(30):
        tx.mav.named_value_float_send(i, b"g", float(i))
        genuine += 1
    got = _drain(rx)
    assert [int(m.value) for m in got if m.get_type() == "NAMED_VALUE_FLOAT"] == list(range(30))
    assert rx.counters["bad_signature"] == 20
    for link in (rx, tx):
        link.close()
    raw.close()


def test_replayed_signed_frames_are_refused_and_genuine_ones_pass() -> None:
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, signing_key=KEY)
    port = rx.local_address[1]
    tx = MavLink(f"udpout:127.0.0.1:{port}", 1, 1, signing_key=KEY)
    captured: list[bytes] = []
    orig = tx.write
    tx.write = lambda buf: (captured.append(bytes(buf)), orig(buf))  # type: ignore[method-assign]
    for i in range(10):
        tx.mav.named_value_float_send(i, b"g", float(i))
    assert len(_drain(rx)) == 10
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for f in captured:  # an attacker on the wire replays everything
        raw.sendto(f, ("127.0.0.1", port))
    for i in range(10, 15):
        tx.mav.named_value_float_send(i, b"g", float(i))
    got = _drain(rx)
    assert [int(m.value) for m in got] == list(range(10, 15))
    assert rx.counters["bad_signature_replay"] == 10
    for link in (rx, tx):
        link.close()
    raw.close()


class _Work:
    """The checksum work (bytes) and candidate headers of one scan implementation: the Python
    reference counted through its helpers, the compiled scan by its own counters."""

    def __init__(self, impl: str, monkeypatch: pytest.MonkeyPatch) -> None:
        self.impl = impl
        self.crc = self.candidates = 0
        if impl == "native":
            self.scan = framing.scan_native
            self._start = framing.native_work()
            return
        self.scan = framing.scan_python
        real_crc, real_candidate = framing.x25crc, framing._candidate

        def counting_crc(buf):
            self.crc += len(buf)
            return real_crc(buf)

        def counting_candidate(*a):
            self.candidates += 1
            return real_candidate(*a)

        monkeypatch.setattr(framing, "x25crc", counting_crc)
        monkeypatch.setattr(framing, "_candidate", counting_candidate)

    def done(self) -> tuple[int, int]:
        """``(bytes checksummed, candidate headers)`` since construction."""
        if self.impl == "native":
            crc, cand = framing.native_work()
            return crc - self._start[0], cand - self._start[1]
        return self.crc, self.candidates


#: Both scans: the Python reference and the compiled one (which fails here, never skips, when
#: it was not built).
SCANS = ("python", "native")


@pytest.mark.parametrize("impl", SCANS)
def test_start_marker_floods_cost_no_checksum_work(impl: str, monkeypatch) -> None:
    """Every byte a start marker (the 279 ms case): the header alone rejects each one."""
    work = _Work(impl, monkeypatch)
    for marker in (b"\xfe", b"\xfd"):
        res = work.scan(marker * MAX_DATAGRAM, final=True)
        assert res.frames == [] and res.bad >= 1
    crc, candidates = work.done()
    # The run is skipped whole to its last header's length: at most a dozen headers a flood,
    # not one per byte (MAX_DATAGRAM each).
    assert crc == 0 and candidates <= 24


@pytest.mark.parametrize("impl", SCANS)
def test_crafted_headers_cost_at_most_linear_checksum_work(impl: str, monkeypatch) -> None:
    """The worst a forger can do: a plausible header every few bytes. CRC work stays within
    the cap (4 bytes per byte scanned), and a valid frame before the cap is still found."""
    work = _Work(impl, monkeypatch)
    mav = mavlink2.MAVLink(None, 1, 1)
    good = bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))
    # A v2 header of PARAM_EXT_VALUE (id 322, up to 149 payload bytes) every 12 bytes.
    fake = bytes([0xFD, 149, 0, 0, 0, 1, 1]) + (322).to_bytes(3, "little")
    blob = good + (fake + b"\x00" * 2) * 350
    res = work.scan(blob, final=True)
    assert [f.data for f in res.frames] == [good]
    crc, _ = work.done()
    assert 0 < crc <= 4 * len(blob) + framing.MAX_FRAME


def test_oversize_datagrams_are_dropped_unread(monkeypatch) -> None:
    rx = MavLink("udpin:127.0.0.1:0", 1, 191)
    port = rx.local_address[1]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    scanned: list[int] = []
    real = framing.scan
    monkeypatch.setattr(
        framing, "scan", lambda buf, final: (scanned.append(len(buf)), real(buf, final))[1]
    )
    for _ in range(5):
        raw.sendto(b"\xfe" * 65000, ("127.0.0.1", port))
    mav = mavlink2.MAVLink(None, 1, 1)
    raw.sendto(bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav)), ("127.0.0.1", port))
    got = _drain(rx)
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert rx.counters["oversize"] == 5 and max(scanned) <= MAX_DATAGRAM
    rx.close()
    raw.close()


def test_unknown_incompat_flags_are_dropped() -> None:
    mav = mavlink2.MAVLink(None, 1, 1)
    msg = mav.heartbeat_encode(2, 12, 0, 0, 3)
    good = bytes(msg.pack(mav))
    # Same frame with incompat flag 0x02 set and a correct CRC over the changed header.
    body = bytearray(good[:-2])
    body[2] = 0x02
    crc = framing.x25crc(bytes(body[1:]) + bytes([msg.crc_extra])).crc
    flagged = bytes(body) + struct.pack("<H", crc)
    res = framing.scan(flagged + good, final=True)
    assert [f.data for f in res.frames] == [good] and res.incompat == 1


def test_several_frames_after_garbage_in_one_datagram_through_the_link() -> None:
    rx = MavLink("udpin:127.0.0.1:0", 1, 191)
    port = rx.local_address[1]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink2.MAVLink(None, 1, 1)
    frames = []
    for i in range(5):
        frames.append(bytes(mav.named_value_float_encode(i, b"v", float(i)).pack(mav)))
    raw.sendto(b"\xfe\xff\x00" + b"".join(frames) + b"\xfd\x05", ("127.0.0.1", port))
    got = _drain(rx)
    assert [int(m.value) for m in got] == [0, 1, 2, 3, 4]
    rx.close()
    raw.close()


def test_locked_link_drops_other_senders_and_replies_only_to_the_vehicle() -> None:
    # The user-space filter (the kernel's is the next test): a datagram from another sender is
    # read, counted and dropped.
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, kernel_filter=False)
    port = rx.local_address[1]
    vehicle = MavLink(f"udpout:127.0.0.1:{port}", 1, 1)
    intruder = MavLink(f"udpout:127.0.0.1:{port}", 1, 1)
    vehicle.mav.heartbeat_send(2, 12, 0, 0, 3)
    got = _drain(rx)
    assert len(got) == 1
    rx.lock_peer(rx.last_source)
    intruder.mav.heartbeat_send(2, 12, 0, 0, 3)
    vehicle.mav.named_value_float_send(0, b"v", 1.0)
    got = _drain(rx)
    assert [m.get_type() for m in got] == ["NAMED_VALUE_FLOAT"]
    assert rx.counters["other_source"] == 1
    rx.mav.heartbeat_send(6, 8, 0, 0, 4)
    assert [m.get_type() for m in _drain(vehicle)] == ["HEARTBEAT"]
    assert _drain(intruder) == []
    for link in (rx, vehicle, intruder):
        link.close()


def test_reply_list_is_bounded() -> None:
    rx = MavLink("udpin:127.0.0.1:0", 1, 191)
    port = rx.local_address[1]
    senders = [MavLink(f"udpout:127.0.0.1:{port}", 10 + i, 1) for i in range(3 * MAX_UDP_CLIENTS)]
    for s in senders:
        s.mav.heartbeat_send(2, 12, 0, 0, 3)
    _drain(rx)
    assert len(rx.transport.clients) == MAX_UDP_CLIENTS
    for s in senders:
        s.close()
    rx.close()


@pytest.mark.e2e  # wall clock: a 1 ms poll budget against 5,000 queued datagrams
def test_poll_returns_within_its_budget_under_a_flood() -> None:
    """The poll is bounded by time, not count: with far more queued than one budget can read,
    it returns (the budget is counted) and the next poll continues."""
    rx = MavLink("udpin:127.0.0.1:0", 1, 191)
    port = rx.local_address[1]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(5000):
        raw.sendto(b"\x00junk", ("127.0.0.1", port))
    rx.poll(budget=0.001)
    assert rx.counters["poll_budget"] == 1
    first = rx.counters["bad_frame"]
    assert 0 < first < 5000
    rx.poll(budget=10.0)
    assert rx.counters["bad_frame"] == 5000
    rx.close()
    raw.close()


@pytest.mark.e2e  # wall clock: the worst poll after the peer dropped the link
def test_tcp_client_never_blocks_and_reconnects_in_the_background() -> None:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(10.0)  # a broken reconnect fails here instead of hanging the suite
    port = srv.getsockname()[1]
    link = MavLink(f"tcp:127.0.0.1:{port}", 1, 191)
    conn, _ = srv.accept()
    link.poll()
    link.mav.heartbeat_send(6, 8, 0, 0, 4)
    assert conn.recv(100)
    conn.close()  # the autopilot drops the link
    # "Never blocks", measured so that a loaded machine cannot change the verdict: a call that
    # blocks (a sleep, a blocking connect or write) gives up the CPU voluntarily; being
    # preempted by other load is an involuntary switch and does not count.
    blocked = 0
    worst = 0.0
    for _ in range(200):
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw
        t = time.perf_counter()
        link.poll()
        link.mav.heartbeat_send(6, 8, 0, 0, 4)
        worst = max(worst, time.perf_counter() - t)
        blocked += resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw - before
        time.sleep(0.01)
    assert blocked == 0, (blocked, worst)  # pymavlink's autoreconnect slept about 5 s here
    conn2, _ = srv.accept()  # the link came back by itself
    link.poll()
    link.mav.heartbeat_send(6, 8, 0, 0, 4)
    time.sleep(0.05)
    link.poll()
    assert conn2.recv(100)
    assert link.counters["tcp_disconnect"] >= 1
    link.close()
    conn2.close()
    srv.close()


@pytest.mark.parametrize("impl", SCANS)
@pytest.mark.parametrize("pattern", [b"\xfe", b"\xfd", b"\xfe\xfd", b"\xfd\xfd\xfe"])
def test_runs_of_start_markers_are_skipped_whole_and_a_frame_after_them_is_found(
    pattern: bytes, impl: str, monkeypatch
) -> None:
    mav = mavlink2.MAVLink(None, 1, 1)
    good = bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))
    blob = pattern * (1400 // len(pattern)) + good + pattern * 20
    work = _Work(impl, monkeypatch)
    res = work.scan(blob, final=True)
    assert [f.data for f in res.frames] == [good]
    assert work.done()[1] < 60  # not one header decode per byte


@pytest.mark.parametrize("kernel_filter", [True, False])
def test_a_locked_udpin_link_drops_other_senders_in_the_kernel(kernel_filter: bool) -> None:
    """Once locked onto the vehicle, a udpin socket connected to it never even reads another
    sender's datagrams (the kernel drops them: nothing is counted); without the kernel filter
    they are read and dropped in user space (``other_source``). The vehicle's frames arrive
    either way, and replies go to the vehicle only."""
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, kernel_filter=kernel_filter)
    port = rx.local_address[1]
    vehicle = MavLink(f"udpout:127.0.0.1:{port}", 1, 1)
    stranger = MavLink(f"udpout:127.0.0.1:{port}", 7, 1)
    try:
        vehicle.mav.heartbeat_send(2, 12, 0, 0, 4)
        assert len(_drain(rx)) == 1
        rx.lock_peer(rx.last_source)
        for k in range(200):
            stranger.mav.heartbeat_send(2, 12, 0, 0, 4)
            if k % 20 == 0:
                vehicle.mav.heartbeat_send(2, 12, 0, 0, 4)
        got = _drain(rx)
        assert len(got) == 10 and all(m.get_srcSystem() == 1 for m in got)
        assert rx.counters["other_source"] == (0 if kernel_filter else 200)
        assert rx.transport.connected is kernel_filter
        rx.mav.heartbeat_send(6, 8, 0, 0, 4)  # a reply reaches the vehicle, not the stranger
        assert len(_drain(vehicle)) == 1 and _drain(stranger) == []
    finally:
        for link in (rx, vehicle, stranger):
            link.close()

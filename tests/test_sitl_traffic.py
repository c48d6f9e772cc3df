"""The peer's PX4 traffic mix (``SitlConfig(traffic="px4")``) against PX4 itself: bytes per
second, message by message, of the peer's stream and of the PX4 v1.15 SITL capture in
``tests/data`` (the vehicle's side of its onboard link). The peer in this process, loopback
UDP, a plain socket as the receiver. Python only."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections import Counter

import pytest
from captures import PX4_PCAP, read_pcap

from firmware_bridge import framing
from firmware_bridge.flavors import PX4
from firmware_bridge.sitl import SitlConfig, SitlPeer
from firmware_bridge.sitl.traffic import PX4_ONBOARD

pytestmark = pytest.mark.e2e


def _rates(chunks: list[bytes], seconds: float) -> tuple[Counter, Counter]:
    """Frames and bytes per second per message id of the MAVLink frames in ``chunks``."""
    hz: Counter = Counter()
    by: Counter = Counter()
    for buf in chunks:
        while buf:
            res = framing.scan(buf, True)
            for f in res.frames:
                hz[f.msg_id] += 1 / seconds
                by[f.msg_id] += len(f.data) / seconds
            if res.used == 0:
                break
            buf = buf[res.used :]
    return hz, by


def _capture_rates() -> tuple[Counter, Counter]:
    packets = [p for p in read_pcap(PX4_PCAP) if p.src[1] == 14580]  # PX4 -> the daemon
    return _rates([p.payload for p in packets], packets[-1].time - packets[0].time)


def _peer_rates(traffic: str, seconds: float = 4.0) -> tuple[Counter, Counter]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    peer = SitlPeer([f"udpout:127.0.0.1:{rx.getsockname()[1]}"], PX4, SitlConfig(traffic=traffic))
    thread = threading.Thread(target=peer.run, daemon=True)
    thread.start()
    got: list[bytes] = []
    try:
        time.sleep(1.0)  # every stream started
        rx.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            while True:
                rx.recv(65536)  # what queued meanwhile: not in the window
        rx.settimeout(0.2)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                got.append(rx.recv(65536))
            except TimeoutError:
                pass
    finally:
        peer.stop()
        thread.join(5)
        rx.close()
    return _rates(got, seconds)


def test_the_px4_mix_sends_what_px4_sends_message_by_message() -> None:
    (px4_hz, px4), (peer_hz, peer) = _capture_rates(), _peer_rates("px4")
    for msg_id in PX4_ONBOARD:
        if px4_hz[msg_id] >= 2.0:
            assert peer_hz[msg_id] == pytest.approx(px4_hz[msg_id], rel=0.2), msg_id
        else:  # a few frames in the window: there, and not faster than a few a second
            assert 0.0 < peer_hz[msg_id] <= 2 * px4_hz[msg_id] + 0.5, msg_id
    mix = sum(px4[i] for i in PX4_ONBOARD)
    assert mix > 0.95 * sum(px4.values())  # the mix is nearly all of PX4's traffic
    assert sum(peer.values()) == pytest.approx(mix, rel=0.1)
    assert sum(peer.values()) > 22_000


def test_the_peer_alone_sends_its_own_streams_only() -> None:
    _, peer = _peer_rates("peer", seconds=2.0)
    assert set(peer) <= {0, 1, 30, 31, 32, 83, 242, 245}
    assert 4_000 < sum(peer.values()) < 8_000  # 6.0 kB/s measured


def test_an_unknown_mix_or_latency_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="traffic"):
        SitlPeer(["udpin:127.0.0.1:0"], PX4, SitlConfig(traffic="px5"))
    with pytest.raises(ValueError, match="state_latency"):
        SitlPeer(["udpin:127.0.0.1:0"], PX4, SitlConfig(state_latency=float("nan")))

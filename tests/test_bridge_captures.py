"""Replays of whole sessions recorded with real autopilot SITLs (``tests/data``, from
``shared/captures``).

The PX4 session (UDP, one frame per datagram) goes through the link datagram by datagram; the
ArduCopter session (TCP) goes through the link's stream scanner in arbitrary chunk sizes and is
compared with pymavlink's own parser over the same bytes, an independent decoder.
"""

from __future__ import annotations

import collections
import socket
import time
from pathlib import Path

import pytest
from captures import ARDUPILOT_PCAP, PX4_PCAP, read_pcap, tcp_streams
from pymavlink import mavutil

from firmware_bridge import framing
from firmware_bridge.flavors import ARDUPILOT, PX4
from firmware_bridge.link import MavLink, mavlink2
from firmware_bridge.vehicle import StateFilter


def _px4_datagrams() -> list[bytes]:
    return [p.payload for p in read_pcap(PX4_PCAP) if p.proto == 17 and p.src[1] == 14580]


def test_px4_session_through_the_link_loses_and_doubles_nothing(tmp_path: Path) -> None:
    datagrams = _px4_datagrams()
    assert len(datagrams) == 33237  # what the capture's README says PX4 sent
    tlog = tmp_path / "replay.tlog"
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, tlog=tlog)
    port = rx.local_address[1]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got: list = []
    for i, d in enumerate(datagrams):
        tx.sendto(d, ("127.0.0.1", port))
        if i % 200 == 199:
            got.extend(rx.poll(budget=1.0))
    end = time.monotonic() + 5.0
    counted = ("received", "duplicate", "other_target", "unknown_id")
    while sum(rx.counters[k] for k in counted) < len(datagrams) and time.monotonic() < end:
        got.extend(rx.poll(budget=1.0))
    c = rx.counters
    types = collections.Counter(m.get_type() for m in got)
    # Every datagram is one frame: none is garbage, none is counted twice. Three ids of this
    # PX4 (8, 380, 436) are in no dialect here and cannot be CRC-checked: counted once each.
    assert c["bad_frame"] == 0 and c["unknown_id"] == 201
    assert c["received"] + c["duplicate"] + c["other_target"] + c["unknown_id"] == len(datagrams)
    assert types["ATTITUDE"] == 7547 and types["LOCAL_POSITION_NED"] == 3825
    assert types["HEARTBEAT"] > 40
    # PX4's notifications, which pymavlink cannot decode: kept, decoded, and in the tlog.
    assert types["EVENT"] == 41 and types["CURRENT_EVENT_SEQUENCE"] == 28
    events = [m for m in got if m.get_type() == "EVENT"]
    assert all(len(m.arguments) == 40 and 0 <= m.log_levels < 256 for m in events)
    assert len({m.sequence for m in events}) == 41
    rx.close()
    tx.close()
    raw = tlog.read_bytes()
    stored = framing.scan(raw, final=True).frames
    assert sum(1 for f in stored if f.msg_id == 410) == 41


def test_event_crc_extra_from_its_definition_matches_the_capture() -> None:
    """The CRC extras computed from the XML definitions validate every real EVENT frame; any
    other extra byte would not (so the check is not vacuous)."""
    frames = [d for d in _px4_datagrams() if d[0] == framing.V2 and d[7] | d[8] << 8 in (410, 411)]
    assert framing.EXTRA_MESSAGES[410].extra == 160
    assert framing.EXTRA_MESSAGES[411].extra == 106
    for d in frames:
        assert len(framing.scan(d, final=True).frames) == 1
        bad = bytearray(d)
        bad[-1] ^= 0x01
        assert framing.scan(bytes(bad), final=True).frames == []


def _ardupilot_streams():
    streams = [s for s in tcp_streams(read_pcap(ARDUPILOT_PCAP)) if s.segments]
    up = next(s for s in streams if s.dst[1] == 5760)
    down = next(s for s in streams if s.src[1] == 5760)
    return up, down


@pytest.mark.parametrize("chunk", [1, 7, 1000, 65536])
def test_ardupilot_tcp_stream_matches_pymavlinks_parser(chunk: int) -> None:
    _, down = _ardupilot_streams()
    data = down.data
    assert data.startswith(b"\n\nInit ArduCopter")  # boot console text before MAVLink
    ref = mavlink2.MAVLink(None)
    ref.robust_parsing = True
    expected = collections.Counter()
    for m in ref.parse_buffer(data) or []:
        if m.get_type() != "BAD_DATA":
            expected[m.get_type()] += 1
    buf = bytearray()
    got = collections.Counter()
    dec = mavlink2.MAVLink(None)
    for i in range(0, len(data), chunk):
        buf += data[i : i + chunk]
        res = framing.scan(buf, final=False)
        for f in res.frames:
            got[dec.decode(bytearray(f.data)).get_type()] += 1
        del buf[: res.used]
    assert got == expected and sum(got.values()) == 4252


def test_ardupilot_capture_shows_the_land_then_close_race() -> None:
    """The old daemon sent LAND and closed 3 ms later; ArduCopter never acknowledged it."""
    up, down = _ardupilot_streams()
    dec = mavlink2.MAVLink(None)
    t0 = up.segments[0][0]
    sent = []
    for t, seg in up.segments:
        for f in framing.scan(seg, final=True).frames:
            m = dec.decode(bytearray(f.data))
            if m.get_type() == "COMMAND_LONG":
                sent.append((t - t0, int(m.command)))
    assert [c for _, c in sent] == [511, 511, 400, 176, 21]
    land_time = sent[-1][0]
    assert up.fin_time is not None and 0 < up.fin_time - t0 - land_time < 0.01
    acks = [
        int(m.command)
        for f in framing.scan(down.data, final=True).frames
        if (m := dec.decode(bytearray(f.data))).get_type() == "COMMAND_ACK"
    ]
    assert 400 in acks and 176 in acks and 21 not in acks


def test_tlog_of_the_replay_reads_back_in_pymavlink(tmp_path: Path) -> None:
    datagrams = _px4_datagrams()[:3000]
    tlog = tmp_path / "x.tlog"
    rx = MavLink("udpin:127.0.0.1:0", 1, 191, tlog=tlog)
    for d in datagrams:
        rx._accept_all(framing.scan(d, final=True))
    rx.close()
    log = mavutil.mavlink_connection(str(tlog))
    n = 0
    while (m := log.recv_match()) is not None:
        n += m.get_type() != "BAD_DATA"
    assert n > 2900


def _replay_state(messages_with_time) -> tuple[StateFilter, list[tuple[float, int, bool]]]:
    clock = [0.0]
    v = StateFilter(lambda: clock[0])
    seen: list[tuple[float, int, bool]] = []
    for t, m in messages_with_time:
        clock[0] = t
        v.digest(m)
        if m.get_type() == "HEARTBEAT" and v.from_vehicle(m):
            st = v.state
            if not seen or seen[-1][1:] != (st.custom_mode, st.armed):
                seen.append((t, st.custom_mode, st.armed))
    return v, seen


def test_px4_session_through_the_daemons_state_filter() -> None:
    """Real PX4 telemetry: every position sample trusted, the mode sequence of the flight, the
    EVENT notifications shown."""
    link = MavLink("udpin:127.0.0.1:0", 1, 191)
    msgs = []
    packets = [p for p in read_pcap(PX4_PCAP) if p.proto == 17 and p.src[1] == 14580]
    t0 = packets[0].time
    for p in packets:
        for m in link._accept_all(framing.scan(p.payload, final=True)):
            msgs.append((p.time - t0, m))
    link.close()
    v, modes = _replay_state(msgs)
    assert v.vehicle == (1, 1)
    assert v.counts["stale_state"] == 0 and v.counts["implausible_state"] == 0
    assert v.counts["implausible_time"] == 0 and v.counts["bad_content"] == 0
    names = [PX4.mode_name(m) for _, m, _ in modes]
    assert "OFFBOARD" in names and "AUTO.LAND" in names
    assert names.index("OFFBOARD") < names.index("AUTO.LAND")
    assert modes[-1][2] is False  # "disarmed by landing" at the end
    events = [n for n in v.notifications if n.source == "EVENT"]
    assert len(events) == 41 and all(n.severity for n in events)


def test_ardupilot_session_ends_armed_in_guided_nogps_after_the_lost_land() -> None:
    down = _ardupilot_streams()[1]
    t0 = down.segments[0][0]
    dec_link = MavLink("udpin:127.0.0.1:0", 1, 191)
    msgs, buf = [], bytearray()
    for t, seg in down.segments:
        buf += seg
        res = framing.scan(buf, final=False)
        for m in dec_link._accept_all(res):
            msgs.append((t - t0, m))
        del buf[: res.used]
    dec_link.close()
    v, modes = _replay_state(msgs)
    assert v.counts["stale_state"] == 0 and v.counts["implausible_state"] == 0
    # Armed in GUIDED_NOGPS (20) and never left it: the LAND sent before the close was lost.
    assert modes[-1][1:] == (ARDUPILOT.offboard_mode, True)
    assert all(m != ARDUPILOT.land_mode for _, m, _ in modes)
    assert any(n.source == "STATUSTEXT" for n in v.notifications)

"""The compiled MAVLink scan (``firmware_bridge._framing_native``) against the Python reference
(``framing.scan_python``): equal results, frame for frame and count for count, on captured
sessions of real autopilots, on every truncation and chunking of a byte stream, and on fuzzed
buffers built to hit every rule of the scan (garbage, start-marker runs, unknown ids, flags,
signed and MAVLink 1 frames, oversize payloads, corrupted checksums, the work cap).

Every test here runs the compiled scan; it fails, never skips, when it was not built (CI builds
it with ``RTALLOC_REQUIRE_NATIVE=1``)."""

from __future__ import annotations

import os
import random
import subprocess
import sys

from captures import ARDUPILOT_PCAP, PX4_PCAP, read_pcap, tcp_streams
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge import framing
from firmware_bridge.link import MavLink, mavlink2


def _both(buf: bytes | bytearray, final: bool, work_factor: int = 4) -> framing.ScanResult:
    want = framing.scan_python(buf, final, work_factor)
    got = framing.scan_native(buf, final, work_factor)
    assert got == want, (bytes(buf).hex(), final, work_factor)
    return got


def _frames() -> list[bytes]:
    """Real frames of several kinds: v2, v2 with trailing zeros trimmed, v1, signed, an
    EXTRA_MESSAGES id (PX4's EVENT), one with unknown incompat flags, one of an unknown id."""
    mav = mavlink2.MAVLink(None, 1, 1)
    out = [
        bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav)),
        bytes(mav.attitude_encode(1, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)),
        bytes(mav.statustext_encode(6, b"hello").pack(mav)),
        bytes(mav.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(mav)),
    ]
    v1 = mavlink2.MAVLink(None, 7, 8)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    out.append(bytes(v1.heartbeat_encode(2, 12, 0, 0, 3).pack(v1, force_mavlink1=True)))
    signed = mavlink2.MAVLink(None, 3, 4)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 2
    signed.signing.timestamp = 1234567
    out.append(bytes(signed.heartbeat_encode(2, 12, 0, 0, 3).pack(signed)))
    event = framing.OutgoingExtra(410, id=7, event_time_boot_ms=9, sequence=1,
                                  destination_component=0, destination_system=0, log_levels=3,
                                  arguments=[0] * 40)  # fmt: skip
    out.append(bytes(event.pack(mav)))
    flagged = bytearray(out[0])
    flagged[2] = 0x02  # an incompat flag this side does not know
    out.append(bytes(flagged))
    unknown = bytearray(out[1])
    unknown[7:10] = (60000).to_bytes(3, "little")  # an id nobody here knows
    out.append(bytes(unknown))
    return out


FRAMES = _frames()


def test_the_compiled_scan_is_built_and_is_what_scan_runs() -> None:
    assert framing.NATIVE_SCAN, "firmware_bridge._framing_native is not built"
    frame = FRAMES[0]
    res = framing.scan(frame, final=True)
    assert isinstance(res.frames[0], framing.Frame)
    crc_before, _ = framing.native_work()
    framing.scan(frame, final=True)
    assert framing.native_work()[0] > crc_before  # the compiled scan did the checksum
    f = res.frames[0]
    assert (f.data, f.msg_id, f.seq, f.src_system, f.src_component, f.signed) == (
        frame, 0, frame[4], 1, 1, False
    )  # fmt: skip


def test_px4_and_arducopter_sessions_scan_alike() -> None:
    """Every datagram of the PX4 session, and the ArduCopter TCP session in both directions in
    chunks of random size (as a stream: the remainder kept for the next read)."""
    n = 0
    for p in read_pcap(PX4_PCAP):
        if p.proto == 17:
            _both(p.payload, final=True)
            n += 1
    assert n > 30000
    rng = random.Random(5)
    frames = 0
    for stream in tcp_streams(read_pcap(ARDUPILOT_PCAP)):
        buf, data, k = bytearray(), stream.data, 0
        while k < len(data):
            step = rng.randint(1, 700)
            buf += data[k : k + step]
            k += step
            res = _both(buf, final=False)
            frames += len(res.frames)
            del buf[: res.used]
    assert frames > 5000  # the session holds 5,393


def test_every_truncation_of_a_buffer_of_every_kind_of_frame_scans_alike() -> None:
    blob = b"\x00junk" + b"".join(FRAMES) + b"\xfd\x09" + b"".join(reversed(FRAMES))
    for end in range(len(blob) + 1):
        for final in (True, False):
            _both(blob[:end], final)
            _both(blob[end:], final)


def test_corrupted_bytes_scan_alike() -> None:
    """Every byte of a multi-frame buffer flipped, one at a time."""
    blob = b"".join(FRAMES)
    for k in range(len(blob)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(blob)
            bad[k] ^= flip
            _both(bad, final=True)
            _both(bad, final=False)


def test_the_work_cap_cuts_alike() -> None:
    mav = mavlink2.MAVLink(None, 1, 1)
    good = bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))
    fake = bytes([0xFD, 149, 0, 0, 0, 1, 1]) + (322).to_bytes(3, "little")
    blob = good + (fake + b"\x00" * 2) * 350
    for wf in (0, 1, 2, 4):
        res = _both(blob, final=True, work_factor=wf)
        assert res.frames and res.frames[0].data == good
    assert _both(blob, final=True, work_factor=0).capped


_PIECES = st.one_of(
    st.sampled_from(FRAMES),
    st.binary(max_size=40),
    st.sampled_from([b"\xfd", b"\xfe", b"\xfd" * 12, b"\xfe\xfd" * 8, b"\xfe" * 30]),
    st.sampled_from(FRAMES).flatmap(lambda f: st.integers(1, len(f) - 1).map(lambda k: f[:k])),
)


@settings(max_examples=3000, deadline=None)
@given(st.lists(_PIECES, max_size=12), st.booleans(), st.integers(0, 5))
def test_fuzzed_buffers_scan_alike(pieces: list[bytes], final: bool, work_factor: int) -> None:
    _both(b"".join(pieces), final, work_factor)


def _through_the_link(tmp_path, name: str, compiled: bool, monkeypatch) -> tuple:
    """The ArduCopter TCP session (both directions, in random chunks: the stream path) and the
    PX4 UDP session (datagram by datagram) through one MavLink with a tlog, with one scan; the
    link's counters and tables, the messages it returned and the tlog's frames."""
    monkeypatch.setattr(framing, "_scanner", framing._native_scanner() if compiled else None)
    tlog = tmp_path / f"{name}.tlog"
    link = MavLink("udpin:127.0.0.1:0", 1, 191, tlog=tlog)
    got = []
    for p in read_pcap(PX4_PCAP):
        if p.proto == 17:
            got += [m.get_msgbuf() for m in link._digest(p.payload, final=True)]
    rng = random.Random(3)
    for stream in tcp_streams(read_pcap(ARDUPILOT_PCAP)):
        data, k = stream.data, 0
        while k < len(data):
            step = rng.randint(1, 700)
            link._stream.extend(data[k : k + step])
            k += step
            out: list = []
            del link._stream[: link._digest_stream(out)]
            got += [m.get_msgbuf() for m in out]
    link.close()
    frames = [f.data for f in framing.scan_python(_tlog_frames(tlog), final=True).frames]
    tables = (link.frames_from, link.lost_from, link.loss_runs_from, link.rx_bytes_by_id)
    return dict(link.counters), [dict(t) for t in tables], got, frames


def _tlog_frames(path) -> bytes:
    """The frames of a tlog without their 8-byte timestamps (the time of reading differs)."""
    raw, out, k = path.read_bytes(), bytearray(), 0
    while k < len(raw):
        k += 8
        n = framing.scan_python(raw[k : k + framing.MAX_FRAME], final=False).frames[0].data
        out += n
        k += len(n)
    return bytes(out)


def test_the_link_counts_logs_and_returns_alike_with_either_scan(tmp_path, monkeypatch) -> None:
    """What the daemon sees of a whole session (counters, the per-sender and per-id tables, the
    messages, the tlog) is the same whichever scan the link runs."""
    python = _through_the_link(tmp_path, "python", False, monkeypatch)
    compiled = _through_the_link(tmp_path, "compiled", True, monkeypatch)
    assert compiled == python
    counters, _, messages, logged = compiled
    # Every frame received is returned (all decoded here) and logged, 37,404 of them.
    assert counters["received"] == len(messages) == len(logged) > 37000


def test_the_environment_switch_runs_the_python_scan() -> None:
    """``FIRMWARE_BRIDGE_SCAN=python``: ``scan`` is the reference; the compiled one stays at
    hand for ``scan_native``."""
    code = (
        "from firmware_bridge import framing as f; "
        "print(f.NATIVE_SCAN, f.scan_native(bytes(8), True).bad)"
    )
    for value, expect in (("python", "False 1"), ("", "True 1")):
        env = {**os.environ, framing.SCAN_ENV: value}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.stdout.split() == expect.split(), out.stderr

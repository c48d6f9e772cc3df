"""firmware_bridge: frame conventions, the robust link (fuzz), signing and the tlog."""

from __future__ import annotations

import math
import random
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from firmware_bridge import frames
from firmware_bridge.framing import scan
from firmware_bridge.link import MavLink, load_signing_key, mavlink2
from rtalloc import QuadParams, virtual_control


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pair(key_a: bytes | None = None, key_b: bytes | None = None, tlog: Path | None = None):
    port = free_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 1, 1, signing_key=key_a, tlog=tlog)
    tx = MavLink(f"udpout:127.0.0.1:{port}", 1, 191, signing_key=key_b)
    return rx, tx, port


def drain(link: MavLink, expect: int, timeout: float = 2.0) -> list:
    got: list = []
    end = time.monotonic() + timeout
    while time.monotonic() < end and len(got) < expect:
        got.extend(link.poll())
        time.sleep(0.001)
    got.extend(link.poll())
    return got


def test_frames_thrust_direction_matches_the_paper_model() -> None:
    rng = np.random.default_rng(3)
    p = QuadParams()
    for _ in range(20):
        phi, theta, psi = rng.uniform(-0.6, 0.6, 3)
        u1 = 9.0
        # rtalloc: world acceleration from eq 10 (NWU, z up).
        acc_world = virtual_control([phi, theta, psi, u1], p) + np.array([0.0, 0.0, p.g])
        # MAVLink: thrust along -z of FRD, rotated into NED by the quaternion we would send.
        w, x, y, z = frames.attitude_quaternion_ned(phi, theta, psi)
        R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        acc_ned = R @ [0.0, 0.0, -u1 / p.mass]
        np.testing.assert_allclose(frames.ned_to_world(*acc_ned), acc_world, atol=1e-12)
        back = frames.world_euler_from_ned_quaternion((w, x, y, z))
        np.testing.assert_allclose(back, (phi, theta, psi), atol=1e-12)
        assert math.isclose(w * w + x * x + y * y + z * z, 1.0, rel_tol=1e-12)


def test_thrust_model_is_safe() -> None:
    m = frames.ThrustModel(6.38, 0.32)
    assert m.to_normalised(6.38) == pytest.approx(0.32)
    assert m.to_newton(0.32) == pytest.approx(6.38)
    assert m.to_normalised(math.nan) == 0.0 and m.to_normalised(1e9) == 1.0
    assert m.to_normalised(-3.0) == 0.0
    with pytest.raises(ValueError):
        frames.ThrustModel(6.38, 1.2)


def valid_frames(mav, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        msg = mav.named_value_float_encode(i, b"seq", float(i))
        out.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_garbage_datagrams_cost_no_valid_message() -> None:
    rx, tx, port = pair()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = mavlink2.MAVLink(None, 7, 1)
    good = valid_frames(sender, 60)
    other = mavlink2.MAVLink(None, 9, 1)
    cmd_other = bytes(other.command_long_encode(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(other))
    unknown = bytearray(good[0])
    unknown[7:10] = (0x39, 0x30, 0x00)  # message id 12345: unknown
    bad_crc = bytearray(good[1])
    bad_crc[-1] ^= 0xFF
    junk = [b"\xfd", b"\xfe\x09", good[2][:7], bytes(bad_crc), bytes(unknown), cmd_other,
            bytes(random.Random(1).randbytes(300)), b"\xfd" * 40, b""]  # fmt: skip
    for i, frame in enumerate(good):
        raw.sendto(junk[i % len(junk)] or b"\x00", ("127.0.0.1", port))
        raw.sendto(frame, ("127.0.0.1", port))
        if i % 10 == 3:
            raw.sendto(frame, ("127.0.0.1", port))  # exact duplicate
    got = drain(rx, len(good))
    values = [int(m.value) for m in got if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert values == list(range(60))  # none lost, none doubled, in order
    c = rx.counters
    assert c["bad_frame"] >= 30 and c["unknown_id"] >= 1 and c["other_target"] >= 1
    assert c["duplicate"] >= 6  # the deliberate copies (and repeats of the same junk frame)
    rx.close(), tx.close(), raw.close()


def test_reordered_frames_are_counted_and_delivered() -> None:
    """Sequence numbers are not authenticated: reordering is a statistic, never a drop (stale
    state is the consumer's call, from the message's own timestamp)."""
    rx, tx, port = pair()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good = valid_frames(mavlink2.MAVLink(None, 7, 1), 10)
    for f in (good[0], good[1], good[5], good[3], good[6]):
        raw.sendto(f, ("127.0.0.1", port))
    got = drain(rx, 5)
    assert [int(m.value) for m in got] == [0, 1, 5, 3, 6]
    assert rx.counters["reordered"] == 1
    rx.close(), tx.close(), raw.close()


def test_spoofed_sequence_numbers_cannot_silence_a_sender() -> None:
    """A reordering attack: frames claiming the genuine sender's ids with sequence numbers just
    ahead of it. Before, every genuine frame then looked 'reordered' and was dropped."""
    rx, tx, port = pair()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    genuine = mavlink2.MAVLink(None, 7, 1)
    spoof = mavlink2.MAVLink(None, 7, 1)
    sent = 0
    for i in range(40):
        spoof.seq = (genuine.seq + 10) % 256
        forged = spoof.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        raw.sendto(bytes(forged.pack(spoof)), ("127.0.0.1", port))
        real = genuine.named_value_float_encode(i, b"g", float(i))
        raw.sendto(bytes(real.pack(genuine)), ("127.0.0.1", port))
        genuine.seq = (genuine.seq + 1) % 256
        sent += 1
    got = drain(rx, 2 * sent)
    assert [int(m.value) for m in got if m.get_type() == "NAMED_VALUE_FLOAT"] == list(range(40))
    rx.close(), tx.close(), raw.close()


def test_several_frames_in_one_datagram_and_stream_resync() -> None:
    good = valid_frames(mavlink2.MAVLink(None, 7, 1), 7)
    # Garbage, a start marker claiming a frame longer than the datagram, a truncated frame:
    # none of them may cost the valid frames after them in the same datagram.
    blob = (b"\x01\x02" + good[0] + b"\xfd\x00" + good[1] + good[2][:-3] + good[3]
            + b"\xfe\xff" + good[6])  # fmt: skip
    res = scan(blob, final=True)
    assert [f.data for f in res.frames] == [good[0], good[1], good[3], good[6]]
    assert res.bad >= 3
    # Stream mode keeps an incomplete tail for the next read.
    res = scan(good[4] + good[5][:10], final=False)
    assert [f.data for f in res.frames] == [good[4]] and res.used == len(good[4])


def test_fuzz_random_and_mutated_datagrams() -> None:
    """Random bytes and bit-flipped copies of valid frames between valid frames."""
    rx, tx, port = pair()
    rng = random.Random(7)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good = valid_frames(mavlink2.MAVLink(None, 7, 1), 200)
    for frame in good:
        for _ in range(3):
            kind = rng.random()
            if kind < 0.4:
                junk = rng.randbytes(rng.randint(1, 400))
            else:
                junk = bytearray(rng.choice(good))
                for _ in range(rng.randint(1, 4)):
                    junk[rng.randrange(len(junk))] = rng.randrange(256)
                if rng.random() < 0.3:
                    junk = junk[: rng.randrange(1, len(junk))]
                junk = bytes(junk)
            raw.sendto(junk, ("127.0.0.1", port))
        raw.sendto(frame, ("127.0.0.1", port))
        if rng.random() < 0.2:
            got_some = rx.poll()  # keep the socket buffer from overflowing
            rx._pending = getattr(rx, "_pending", []) + got_some
    got = getattr(rx, "_pending", []) + drain(rx, 200)
    values = [int(m.value) for m in got if m.get_type() == "NAMED_VALUE_FLOAT"]
    # A mutated copy can only pass the CRC with negligible probability; every valid frame counts.
    assert values[: len(good)] == list(range(200))
    assert rx.counters["bad_frame"] > 100
    rx.close(), tx.close(), raw.close()


def test_signing_accepts_keyed_and_drops_unsigned(tmp_path: Path) -> None:
    key_file = tmp_path / "key.txt"
    key_file.write_text("correct horse battery staple\n")
    key = load_signing_key(key_file)
    assert len(key) == 32
    rx, tx, port = pair(key, key)
    tx.mav.heartbeat_send(2, 12, 0, 0, 3)
    assert [m.get_type() for m in drain(rx, 1)] == ["HEARTBEAT"]
    unsigned = MavLink(f"udpout:127.0.0.1:{port}", 1, 190)
    unsigned.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    wrong = MavLink(f"udpout:127.0.0.1:{port}", 1, 192, signing_key=b"x" * 32)
    wrong.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(0.05)
    assert drain(rx, 1, timeout=0.2) == []
    assert rx.counters["bad_signature"] == 2
    # Replay of a signed frame is refused too.
    tx.mav.heartbeat_send(2, 12, 0, 0, 3)
    frame = None
    for m in drain(rx, 1):
        frame = m.get_msgbuf()
    assert frame is not None
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(frame, ("127.0.0.1", port))
    time.sleep(0.05)
    assert drain(rx, 1, timeout=0.2) == []
    for link in (rx, tx, unsigned, wrong):
        link.close()
    raw.close()


def test_signing_off_accepts_signed_and_unsigned() -> None:
    rx, tx, _ = pair(None, b"k" * 32)
    tx.mav.heartbeat_send(2, 12, 0, 0, 3)
    assert len(drain(rx, 1)) == 1
    rx.close(), tx.close()


def test_tlog_is_readable_by_pymavlink(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    rx, tx, _ = pair(tlog=path)
    for i in range(5):
        tx.mav.named_value_float_send(i, b"v", float(i))
    drain(rx, 5)
    tx.mav.heartbeat_send(2, 12, 0, 0, 3)
    drain(rx, 1)
    rx.mav.heartbeat_send(2, 12, 0, 0, 3)  # sent by rx (to its one client): logged too
    rx.close(), tx.close()
    log = mavutil.mavlink_connection(str(path))
    types = []
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            types.append(m.get_type())
    assert types.count("NAMED_VALUE_FLOAT") == 5 and types.count("HEARTBEAT") == 2


#: A TIMESYNC answer from PX4 v1.15 SITL (SIH) on this machine, in flight: 18 bytes of payload,
#: the two past the 16 of pymavlink 2.4.50's definition being the newer definition's
#: target_system and target_component. The scanner once refused every such frame as "longer
#: than its message": PX4's in-flight answers were all lost and the state's age unbounded.
PX4_TIMESYNC_WITH_TARGETS = bytes.fromhex(
    "fd1200008201016f0000006353c704000000a1b02ded010000003c0d1b0a"
)


def test_mavlink2_extension_fields_newer_than_the_dialect_are_accepted() -> None:
    res = scan(PX4_TIMESYNC_WITH_TARGETS, final=True)
    assert len(res.frames) == 1 and res.bad == 0
    rx, tx, port = pair()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(PX4_TIMESYNC_WITH_TARGETS, ("127.0.0.1", port))
    got = drain(rx, 1)
    assert [m.get_type() for m in got] == ["TIMESYNC"]
    assert got[0].tc1 == 20524000000 and got[0].ts1 == 8274161825
    # A MAVLink 1 frame longer than its message is still not a frame, and a longer MAVLink 2
    # frame still needs its checksum.
    from pymavlink.generator.mavcrc import x25crc

    body = bytes((0xFE, 11, 0, 7, 1, 0)) + bytes(11)  # HEARTBEAT (9 bytes) with 11
    crc = x25crc(body[1:] + bytes((mavlink2.MAVLink_heartbeat_message.crc_extra,))).crc
    assert scan(body + crc.to_bytes(2, "little"), final=True).frames == []
    corrupt = bytearray(PX4_TIMESYNC_WITH_TARGETS)
    corrupt[-3] ^= 0x01
    assert scan(bytes(corrupt), final=True).frames == []
    rx.close(), tx.close(), raw.close()


def test_an_extra_message_with_extension_bytes_decodes() -> None:
    from firmware_bridge.framing import EXTRA_MESSAGES

    d = EXTRA_MESSAGES[411]  # CURRENT_EVENT_SEQUENCE
    longer = bytes(range(1, d.length + 1)) + b"\x07\x08"
    fields = d.unpack(longer)
    assert fields == d.unpack(longer[: d.length])


def test_the_attitude_target_packer_sends_pymavlink_s_bytes() -> None:
    """``MavLink.send_attitude_target`` (the flight loop's own packer) against pymavlink's
    ``set_attitude_target_send``: the same bytes for random fields, all-zero payloads
    (trimmed to one byte) and trailing zeros, and the same sequence numbers with pymavlink's
    own sends interleaved. A signed link goes through pymavlink (its frames carry the flag)."""
    ours, theirs = MavLink("udpout:127.0.0.1:9", 1, 191), MavLink("udpout:127.0.0.1:9", 1, 191)
    got: dict[str, list[bytes]] = {"ours": [], "theirs": []}
    ours.write = got["ours"].append  # type: ignore[method-assign]
    theirs.write = got["theirs"].append  # type: ignore[method-assign]
    rng = np.random.default_rng(7)
    for i in range(600):
        q = tuple(float(v) for v in rng.normal(size=4)) if i % 5 else (0.0,) * 4
        rates = tuple(float(v) for v in rng.normal(size=3)) if i % 2 else (0.0, 0.0, 0.0)
        thrust = float(rng.random()) if i % 3 else 0.0
        ids = [int(v) for v in rng.integers(0, 256, size=3)] if i % 7 else [0, 0, 0]
        t_ms = int(rng.integers(0, 2**32)) if i % 11 else 0
        ours.send_attitude_target(t_ms, ids[0], ids[1], ids[2], q, rates, thrust)  # type: ignore[arg-type]
        theirs.mav.set_attitude_target_send(t_ms, ids[0], ids[1], ids[2], list(q), *rates, thrust)
        if i % 13 == 0:
            for link in (ours, theirs):
                link.mav.heartbeat_send(18, 8, 0, 0, 4)
    assert got["ours"] == got["theirs"]
    assert min(len(b) for b in got["ours"]) == 10 + 1 + 2  # an all-zero payload: one byte
    assert ours.mav.seq == theirs.mav.seq
    signed = MavLink("udpout:127.0.0.1:9", 1, 191, signing_key=b"k" * 32)
    frames_sent: list[bytes] = []
    signed.write = frames_sent.append  # type: ignore[method-assign]
    signed.send_attitude_target(5, 1, 1, 7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5)
    assert frames_sent[0][2] & mavlink2.MAVLINK_IFLAG_SIGNED and len(frames_sent[0]) > 13 + 13

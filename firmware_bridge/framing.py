"""MAVLink framing without trust: locate, length-check, CRC-check and authenticate raw frames.

This module knows the wire format and nothing about transports or pymavlink's parser state, so a
hostile byte string costs a bounded, linear amount of work:

* a candidate frame is rejected from its header alone (unknown ``incompat_flags`` bits, a
  MAVLink 1 payload longer than its message allows) before any checksum is computed; a MAVLink 2
  payload may be longer than this side's definition (extension fields of a newer one);
* a start marker whose claimed frame does not validate costs one byte, so a valid frame that
  follows garbage in the same datagram is still found;
* the checksum work per buffer is capped at a small multiple of the buffer's size.

Message ids that pymavlink's common dialect lacks but that autopilots send are described in
:data:`EXTRA_MESSAGES` (PX4's EVENT family), with their CRC extra computed from the definition the
same way the MAVLink generator does (:func:`crc_extra`); frames of those ids are CRC-checked and
decoded here into :class:`ExtraMessage`. A frame of an id nobody here knows cannot be CRC-checked;
when its boundaries are consistent (it ends the buffer or another start marker follows) it is
counted once as ``unknown`` and its bytes are not counted again as garbage, unless a valid frame
turns up inside them.

Signing (MAVLink 2): :class:`SignatureChecker` verifies the SHA-256 signature **before** it looks
at, or stores, the frame's timestamp, so a forged frame cannot advance a stream's timestamp and
lock the genuine sender out (pymavlink stores the timestamp first).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import struct
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

V1, V2 = 0xFE, 0xFD
IFLAG_SIGNED = 0x01
#: Header + maximum payload + CRC + signature of a MAVLink 2 frame.
MAX_FRAME = 10 + 255 + 2 + 13
SIGNATURE_LEN = 13
#: Ten microseconds per tick since 1 Jan 2015 (the signing timestamp's unit).
_TICKS_PER_S = 100_000
_START = re.compile(rb"[\xfd\xfe]")
#: A run of start markers (0xFD/0xFE, mixed or not) longer than a header: no frame can start
#: inside it. Its headers have incompat flags 0xFD or 0xFE (unknown bits: MAVLink 2) or claim
#: 253-254 payload bytes of STATUSTEXT (at most 54) or DEBUG (9) (MAVLink 1). The scan jumps to
#: the run's last header length of bytes, so a flood of markers costs no per-byte work.
_MARKER_RUN = re.compile(rb"[\xfd\xfe]{11,}")
_TYPE_SIZE = {"uint8_t": 1, "int8_t": 1, "uint16_t": 2, "int16_t": 2, "uint32_t": 4,
              "int32_t": 4, "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}  # fmt: skip
_STRUCT = {"uint8_t": "B", "uint16_t": "H", "uint32_t": "I"}


def crc_extra(name: str, fields: tuple[tuple[str, str, int], ...]) -> int:
    """The CRC extra byte of a message definition, as the MAVLink generator computes it.

    ``fields`` are ``(type, name, array_length)`` of the base (non-extension) fields in wire
    order (sorted by type size, largest first, stable); ``array_length`` is 0 for a scalar.
    """
    text = bytearray(f"{name} ".encode())
    for ftype, fname, n in fields:
        text += f"{ftype} {fname} ".encode()
        if n:
            text.append(n)
    crc = x25crc(bytes(text)).crc
    return (crc & 0xFF) ^ (crc >> 8)


@dataclass(frozen=True)
class ExtraDefinition:
    """A message outside pymavlink's dialect: its name, wire-order fields and CRC extra."""

    name: str
    fields: tuple[tuple[str, str, int], ...]

    @property
    def extra(self) -> int:
        return crc_extra(self.name, self.fields)

    @property
    def length(self) -> int:
        return sum(_TYPE_SIZE[t] * max(n, 1) for t, _, n in self.fields)

    def pack(self, values: dict[str, Any]) -> bytes:
        """The payload for ``values`` (missing fields are 0, arrays zero-padded)."""
        out = bytearray()
        for ftype, fname, n in self.fields:
            if n:
                arr = list(values.get(fname, ()))[:n]
                out += bytes(arr) + bytes(n - len(arr))
            else:
                out += struct.pack("<" + _STRUCT[ftype], int(values.get(fname, 0)))
        return bytes(out)

    def unpack(self, payload: bytes) -> dict[str, Any]:
        # MAVLink 2 trims trailing zeros, and a newer definition may append extension fields
        data = payload[: self.length] + bytes(max(self.length - len(payload), 0))
        out: dict[str, Any] = {}
        offset = 0
        for ftype, fname, n in self.fields:
            size = _TYPE_SIZE[ftype]
            if n:
                out[fname] = list(data[offset : offset + size * n])
                offset += size * n
            else:
                (out[fname],) = struct.unpack_from("<" + _STRUCT[ftype], data, offset)
                offset += size
        return out


#: PX4's user notifications (MAVLink common.xml, ids 410-413), absent from pymavlink 2.4.50.
EXTRA_MESSAGES: dict[int, ExtraDefinition] = {
    410: ExtraDefinition(
        "EVENT",
        (
            ("uint32_t", "id", 0),
            ("uint32_t", "event_time_boot_ms", 0),
            ("uint16_t", "sequence", 0),
            ("uint8_t", "destination_component", 0),
            ("uint8_t", "destination_system", 0),
            ("uint8_t", "log_levels", 0),
            ("uint8_t", "arguments", 40),
        ),
    ),
    411: ExtraDefinition(
        "CURRENT_EVENT_SEQUENCE", (("uint16_t", "sequence", 0), ("uint8_t", "flags", 0))
    ),
    412: ExtraDefinition(
        "REQUEST_EVENT",
        (
            ("uint16_t", "first_sequence", 0),
            ("uint16_t", "last_sequence", 0),
            ("uint8_t", "target_system", 0),
            ("uint8_t", "target_component", 0),
        ),
    ),
    413: ExtraDefinition(
        "RESPONSE_EVENT_ERROR",
        (
            ("uint16_t", "sequence", 0),
            ("uint16_t", "sequence_oldest_available", 0),
            ("uint8_t", "target_system", 0),
            ("uint8_t", "target_component", 0),
            ("uint8_t", "reason", 0),
        ),
    ),
}


def _known_ids() -> dict[int, tuple[int, int]]:
    """``msgid -> (crc_extra, max payload length)`` for every id this side can check."""
    table = {mid: (cls.crc_extra, cls.unpacker.size) for mid, cls in mavlink2.mavlink_map.items()}
    for mid, d in EXTRA_MESSAGES.items():
        table[mid] = (d.extra, d.length)
    return table


KNOWN_IDS = _known_ids()


class ExtraMessage:
    """A decoded frame of an :data:`EXTRA_MESSAGES` id, with pymavlink's message accessors."""

    def __init__(self, msg_id: int, frame: bytes, header: tuple[int, int, int]) -> None:
        d = EXTRA_MESSAGES[msg_id]
        self._type = d.name
        self._id = msg_id
        self._buf = frame
        self._seq, self._sys, self._comp = header
        payload_len = frame[1]
        self.__dict__.update(d.unpack(frame[10 : 10 + payload_len]))

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._id

    def get_srcSystem(self) -> int:
        return self._sys

    def get_srcComponent(self) -> int:
        return self._comp

    def get_seq(self) -> int:
        return self._seq

    def get_msgbuf(self) -> bytes:
        return self._buf


class OutgoingExtra(mavlink2.MAVLink_message):
    """An :data:`EXTRA_MESSAGES` message to send with a pymavlink ``MAVLink`` object (signed,
    sequenced and CRC'd like any other): ``mav.send(OutgoingExtra(410, id=..., ...))``."""

    def __init__(self, msg_id: int, **values: Any) -> None:
        d = EXTRA_MESSAGES[msg_id]
        super().__init__(msg_id, d.name)
        self._definition = d
        self._values = values

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self._definition.extra, self._definition.pack(self._values))


class Frame(NamedTuple):
    """One CRC-valid frame found in a buffer: its bytes, id and header fields (a named tuple:
    the compiled scan makes them without running Python code)."""

    data: bytes
    msg_id: int
    seq: int
    src_system: int
    src_component: int
    signed: bool


@dataclass
class ScanResult:
    frames: list[Frame]
    #: Bytes consumed; the rest is an incomplete frame that a stream keeps for the next read.
    used: int
    #: Garbage runs, rejected candidate frames and frames with unknown incompat_flags.
    bad: int = 0
    incompat: int = 0
    unknown: int = 0
    #: The CRC work cap was reached and the rest of the buffer was dropped.
    capped: bool = False


def message_id(frame: bytes | bytearray) -> int:
    """The message id in the header of one packed frame (v1 or v2); -1 when it is not one."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return -1


def _candidate(buf: bytes | bytearray, i: int, n: int) -> tuple[int, int, int, int] | None:
    """``(frame length, msg id, incompat flags, payload length)`` of the header at ``i``, or
    None if the header is incomplete. A length of 0 means "not a frame" (rejected by header)."""
    if buf[i] == V2:
        if n - i < 10:
            return None
        plen, iflags = buf[i + 1], buf[i + 2]
        mid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
        length = 12 + plen + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
        return length, mid, iflags, plen
    if n - i < 6:
        return None
    plen = buf[i + 1]
    return 8 + plen, buf[i + 5], 0, plen


def _crc_ok(buf: bytes | bytearray, i: int, header_len: int, plen: int, extra: int) -> bool:
    end = i + header_len + plen
    crc = x25crc(bytes(buf[i + 1 : end]) + bytes((extra,))).crc
    return crc == (buf[end] | buf[end + 1] << 8)


def _whole_frame(buf: bytes | bytearray, n: int) -> Frame | None:
    """``buf`` as one valid frame of a known id with no unknown flags, exactly filling it (what
    :func:`scan` would find, with nothing else: no garbage, no other frame), or None."""
    if n < 8 or buf[0] not in (V1, V2):
        return None
    cand = _candidate(buf, 0, n)
    if cand is None or cand[0] != n:
        return None
    length, mid, iflags, plen = cand
    info = KNOWN_IDS.get(mid)
    v2 = buf[0] == V2
    if info is None or iflags & ~IFLAG_SIGNED or (plen > info[1] and not v2):
        return None
    if not _crc_ok(buf, 0, 10 if v2 else 6, plen, info[0]):
        return None
    return _frame(buf, 0, length, mid, v2, iflags)


def scan(buf: bytes | bytearray, final: bool, work_factor: int = 4) -> ScanResult:
    """Find every valid frame in ``buf``.

    With ``final`` (a datagram) an incomplete candidate at the end is not a frame; otherwise
    (a byte stream) scanning stops there and :attr:`ScanResult.used` tells what to keep. At most
    ``work_factor * len(buf) + MAX_FRAME`` bytes are checksummed.

    The compiled scan (``firmware_bridge._framing_native``) when it is built
    (:data:`NATIVE_SCAN`), else :func:`scan_python`; the two give equal results (tested).
    """
    if _scanner is None:
        return scan_python(buf, final, work_factor)
    return ScanResult(*_scanner.scan(buf, final, work_factor))


_NOT_BUILT = "the compiled MAVLink scan (firmware_bridge._framing_native) is not built"


def scan_native(buf: bytes | bytearray, final: bool, work_factor: int = 4) -> ScanResult:
    """:func:`scan` compiled; raises RuntimeError when ``firmware_bridge._framing_native`` is
    not built."""
    if _compiled is None:
        raise RuntimeError(_NOT_BUILT)
    return ScanResult(*_compiled.scan(buf, final, work_factor))


def native_work() -> tuple[int, int]:
    """``(bytes checksummed, candidate headers decoded)`` by the compiled scan so far (for the
    tests of its work caps); raises RuntimeError when it is not built."""
    if _compiled is None:
        raise RuntimeError(_NOT_BUILT)
    return _compiled.crc_bytes, _compiled.candidates


def scan_python(buf: bytes | bytearray, final: bool, work_factor: int = 4) -> ScanResult:
    """:func:`scan` in Python: the reference of the compiled scan."""
    n = len(buf)
    whole = _whole_frame(buf, n)
    if whole is not None:  # the usual datagram: one valid frame, nothing else
        return ScanResult([whole], n)
    res = ScanResult([], 0)
    budget = work_factor * n + MAX_FRAME
    i = 0
    in_garbage = False
    unknown_at = unknown_until = -1
    while i < n:
        m = _START.search(buf, i)
        start = n if m is None else m.start()
        if unknown_until >= 0 and start >= unknown_until:
            # Past an unknown frame's bytes: garbage only if something lies between.
            i = max(i, unknown_until)
            unknown_at = unknown_until = -1
            in_garbage = False
        if start > i and not in_garbage:
            res.bad += 1
            in_garbage = True
        if m is None:
            i = n
            break
        i = start
        run = _MARKER_RUN.match(buf, i)
        if run is not None:
            in_garbage = _reject(res, in_garbage)
            i = run.end() - 10
            continue
        cand = _candidate(buf, i, n)
        if cand is None:
            if not final:
                break
            _reject(res, in_garbage)
            i = n
            break
        length, mid, iflags, plen = cand
        info = KNOWN_IDS.get(mid)
        v2 = buf[i] == V2
        header_len = 10 if v2 else 6
        if info is not None and plen > info[1] and not v2:
            # Longer than its message: not a MAVLink 1 frame. A MAVLink 2 frame may be: a newer
            # definition's extension fields (PX4 v1.15's TIMESYNC answers carry target ids that
            # pymavlink 2.4.50's common dialect lacks); its checksum decides, the decoder
            # reads the fields it knows.
            in_garbage = _reject(res, in_garbage)
            i += 1
            continue
        if i + length > n:
            if not final:
                break  # wait for the rest of the frame (at most MAX_FRAME bytes)
            in_garbage = _reject(res, in_garbage)
            i += 1
            continue
        if info is None:
            end = i + length
            if (
                end > unknown_until
                and not iflags & ~IFLAG_SIGNED
                and (end == n or buf[end] in (V1, V2))
            ):
                # Consistent framing, an id unknown here: count it once and treat its bytes as
                # spoken for. They are still searched (step one byte): a valid frame inside
                # proves it was garbage, and then it is counted as such instead.
                res.unknown += 1
                unknown_at, unknown_until = i, end
                in_garbage = True
            else:
                in_garbage = _reject(res, in_garbage)
            i += 1
            continue
        extra = info[0]
        budget -= header_len + plen
        if budget < 0:
            res.capped = True
            res.bad += 1
            i = n
            break
        if not _crc_ok(buf, i, header_len, plen, extra):
            in_garbage = _reject(res, in_garbage)
            i += 1
            continue
        in_garbage = False
        if unknown_at < i < unknown_until:
            res.unknown -= 1  # the "unknown frame" around this valid one was garbage
            res.bad += 1
            unknown_until = -1
        if iflags & ~IFLAG_SIGNED:
            res.incompat += 1  # a real frame with flags this side does not understand: drop
        else:
            res.frames.append(_frame(buf, i, length, mid, v2, iflags))
        i += length
    res.used = i if i < n else n
    return res


def _reject(res: ScanResult, in_garbage: bool) -> bool:
    """Count one garbage run (not every byte of it)."""
    if not in_garbage:
        res.bad += 1
    return True


def _frame(buf: bytes | bytearray, i: int, length: int, mid: int, v2: bool, iflags: int) -> Frame:
    data = bytes(buf[i : i + length])
    if v2:
        seq, sysid, compid = data[4], data[5], data[6]
    else:
        seq, sysid, compid = data[2], data[3], data[4]
    return Frame(data, mid, seq, sysid, compid, bool(iflags & IFLAG_SIGNED))


class SignatureChecker:
    """MAVLink 2 signature and replay check that only trusts verified frames.

    A stream is ``(link id, system, component)``. A frame is accepted when its signature
    verifies with the key and its timestamp is newer than the stream's last accepted one (a new
    stream may start at most ``new_stream_window`` seconds behind this side's clock). The stream
    table holds at most ``max_streams`` entries, least recently used first out.
    """

    def __init__(self, key: bytes, new_stream_window: float = 60.0, max_streams: int = 256):
        if len(key) != 32:
            raise ValueError("a MAVLink 2 signing key has 32 bytes")
        self.key = key
        self.window = int(new_stream_window * _TICKS_PER_S)
        self.max_streams = max_streams
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        #: Newest timestamp accepted (outgoing signing must not fall behind it).
        self.newest = 0

    def check(self, frame: Frame, now_ticks: int) -> str | None:
        """None if accepted, else the reason (``unsigned``, ``bad_signature``, ``replay``)."""
        data = frame.data
        if not frame.signed:
            return "unsigned"
        digest = hashlib.sha256(self.key + data[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, data[-6:]):
            return "bad_signature"
        link_id = data[-13]
        ts = int.from_bytes(data[-12:-6], "little")
        key = (link_id, frame.src_system, frame.src_component)
        last = self.streams.get(key)
        if last is None:
            if ts + self.window < now_ticks:
                return "replay"
        elif ts <= last:
            return "replay"
        self.streams[key] = ts
        self.streams.move_to_end(key)
        while len(self.streams) > self.max_streams:
            self.streams.popitem(last=False)
        self.newest = max(self.newest, ts)
        return None


#: ``FIRMWARE_BRIDGE_SCAN=python`` in the environment: :func:`scan` runs the Python reference
#: even where the compiled scan is built (to compare the two, or to rule the compiled one out).
SCAN_ENV = "FIRMWARE_BRIDGE_SCAN"


def _native_scanner() -> Any | None:
    """The compiled scan with this side's CRC extras and lengths by id, or None (not built)."""
    try:
        from firmware_bridge._framing_native import Scanner
    except ImportError:
        return None
    size = max(KNOWN_IDS) + 1
    extra, lengths = bytearray(size), bytearray(size)
    for mid, (crc, length) in KNOWN_IDS.items():
        assert 0 < length <= 255, (mid, length)  # 0 marks an unknown id in the tables
        extra[mid], lengths[mid] = crc, length
    return Scanner(bytes(extra), bytes(lengths), Frame)


_scanner = _native_scanner()
#: Where :func:`scan_native` finds the compiled scan (:data:`SCAN_ENV` does not turn it off).
_compiled = _scanner
if os.environ.get(SCAN_ENV, "").strip().lower() == "python":
    _scanner = None
#: True when :func:`scan` runs the compiled scan.
NATIVE_SCAN = _scanner is not None

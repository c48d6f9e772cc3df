"""A MAVLink link that survives bad input and never blocks: per-datagram parsing, bounded work,
drop counters, signing, a tlog.

Connection strings follow pymavlink/MAVProxy: ``udpin:HOST:PORT`` (listen; replies go to the
senders of valid MAVLink, at most ``MAX_UDP_CLIENTS``), ``udpout:HOST:PORT`` (send there,
receive the replies), ``tcp:HOST:PORT`` (connect, reconnecting in the background),
``tcpin:HOST:PORT`` (accept one client at a time) and a serial device path (with ``baud``;
reopened in the background when it is unplugged). Each transport is its own module in
:mod:`firmware_bridge.transports`; this module is what they share: framing, signing, counters,
the byte accounting of the link budget, and the tlog.

Receiving. Every UDP datagram is scanned on its own (:func:`firmware_bridge.framing.scan`): frames
are located by start marker, header and CRC, so garbage costs only its own bytes and a valid
frame after garbage in the same datagram is kept. TCP and serial are byte streams; the same scanner
runs over a carried-over buffer. A datagram longer than ``MAX_DATAGRAM`` is dropped unread.
:meth:`MavLink.poll` drains the transport for at most a time budget, so a flood delays nothing
else; what it leaves stays queued in a receive buffer of ``RECEIVE_BUFFER`` bytes.
:meth:`MavLink.lock_peer` restricts a ``udpin`` link to one sender (the vehicle, once its
heartbeat identified it); datagrams from other addresses are then dropped before parsing.

Everything dropped is counted in :attr:`MavLink.counters`: ``bad_frame`` (garbage runs, failed
CRC, truncated frames), ``oversize`` (datagram dropped unread), ``scan_capped`` (CRC work cap hit),
``incompat_flags`` (valid frame with ``incompat_flags`` bits this side does not know: MAVLink
says drop), ``unknown_id`` (an id nobody here can check; skipped whole), ``bad_signature``
(signing on: unsigned, wrong key, forged or replayed), ``duplicate`` (same sender, sequence number
and bytes as that sender's previous frame), ``other_target`` (addressed to another system or
component), ``other_source`` (a locked link heard another address), and ``received``; the
bytes each way are ``rx_bytes`` (everything read, garbage included: what used the line) and
``tx_bytes``, and per message id in :attr:`MavLink.rx_bytes_by_id` and
:attr:`MavLink.tx_bytes_by_id`; per sender, the frames received and those missing from its
sequence numbers and the gaps they come in (:attr:`MavLink.frames_from`, :attr:`MavLink.lost_from`,
:attr:`MavLink.loss_runs_from`). Frames whose
sequence number is behind the sender's newest are counted as ``reordered`` but delivered: sequence
numbers are not authenticated, so dropping on them would let one spoofed frame silence a genuine
stream; stale *state* is rejected by the consumer from the message's own timestamps.

Sending packs with a pymavlink ``MAVLink`` object (signed when a key is set) and writes the
bytes to every destination without blocking; errors are counted (``send_error``), never raised.

``tlog``: every frame sent and every CRC-valid frame received (also ids pymavlink does not decode,
e.g. PX4's EVENT) is written as an 8-byte big-endian microsecond UNIX timestamp and the raw
frame, the format MAVProxy and pymavlink read. It is flushed every :data:`TLOG_FLUSH_PERIOD`; a
write error (disk full, file size limit) disables it, counts ``log_error`` and warns once.
"""

from __future__ import annotations

import hashlib
import logging
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from firmware_bridge import framing
from firmware_bridge.transports import (
    SerialTransport,
    TcpTransport,
    UdpTransport,
    open_transport,
    parse_host_port,
)
from firmware_bridge.transports.udp import MAX_DATAGRAM, MAX_UDP_CLIENTS, RECEIVE_BUFFER

log = logging.getLogger(__name__)

__all__ = [
    "MAX_DATAGRAM",
    "MAX_UDP_CLIENTS",
    "POLL_BUDGET",
    "RECEIVE_BUFFER",
    "MavLink",
    "load_signing_key",
    "mavlink2",
    "parse_host_port",
    "signing_ticks",
]

MAVLink = mavlink2.MAVLink
MAVError = mavlink2.MAVError
#: Default time budget of one :meth:`MavLink.poll` [s].
POLL_BUDGET = 0.004
#: Ids of the messages that carry a target system or component (always decoded: the link
#: drops those addressed to others).
_TARGETED_IDS = frozenset(
    mid
    for mid, cls in mavlink2.mavlink_map.items()
    if {"target_system", "target_component"} & set(cls.fieldnames)
)
#: The longest run of missing sequence numbers one frame can count as lost.
MAX_COUNTED_GAP = 10
#: How often the tlog is flushed [s].
TLOG_FLUSH_PERIOD = 0.1
_MAX_STREAM_BUFFER = 4 * framing.MAX_FRAME
#: Epoch of MAVLink 2 signing timestamps (1 Jan 2015), in UNIX seconds.
_SIGNING_EPOCH = 1420070400
#: SET_ATTITUDE_TARGET's payload in wire order, and a MAVLink 2 header (msgid in 3 bytes).
_ATTITUDE_TARGET = mavlink2.MAVLink_set_attitude_target_message
_ATTITUDE_PAYLOAD = struct.Struct("<I4fffffBBB")
_HEADER_V2 = struct.Struct("<BBBBBBBHB")


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte signing key from a file: 32 raw bytes, 64 hex digits, or a passphrase (its
    SHA-256, as MAVProxy's ``signing setup`` does)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    try:
        text = data.decode("utf-8", errors="strict").strip()
    except UnicodeDecodeError:
        raise ValueError(f"signing key file {path} is neither 32 raw bytes nor text") from None
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


def signing_ticks(now: float | None = None) -> int:
    """The MAVLink 2 signing clock: 10 us ticks since 1 Jan 2015."""
    t = time.time() if now is None else now
    return int((max(t, _SIGNING_EPOCH) - _SIGNING_EPOCH) * 1e5)


class _Sink:
    """What pymavlink's ``MAVLink.send`` writes to: the link's send path."""

    def __init__(self, link: MavLink) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link.write(buf)


class MavLink:
    """One MAVLink connection with robust receiving (see the module docstring).

    Parameters
    ----------
    url : str
        Connection string.
    source_system, source_component : int
        This end's ids in every frame sent.
    baud : int, optional
        Serial speed, for a serial device (default 115,200).
    signing_key : bytes, optional
        Enables MAVLink 2 signing: outgoing frames are signed, incoming frames without a valid
        signature are dropped (``bad_signature``).
    tlog : path, optional
        File to write the telemetry log to.
    link_id : int
        MAVLink 2 signing link id of this end.
    capacity : float, optional
        Bytes per second the link carries each way, where the transport cannot know it (a
        radio whose air rate is below its UART's); a serial line's is its baud rate / 10.
    kernel_filter : bool
        ``udpin``: once locked onto the vehicle, connect the socket to it so the kernel drops
        every other sender (``UdpTransport.lock``).

    Messages that carry ``target_system``/``target_component`` are accepted when addressed to
    this end's ids or broadcast (0).
    """

    def __init__(
        self,
        url: str,
        source_system: int,
        source_component: int,
        baud: int | None = None,
        signing_key: bytes | None = None,
        tlog: str | Path | None = None,
        link_id: int = 0,
        capacity: float | None = None,
        kernel_filter: bool = True,
    ) -> None:
        for name, v in (("source_system", source_system), ("source_component", source_component)):
            if not 0 < v < 256:
                raise ValueError(f"{name} must lie in 1..255, got {v!r}")
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.counters: Counter[str] = Counter()
        #: Bytes of CRC-valid frames received / sent, per message id (the link budget's input).
        self.rx_bytes_by_id: Counter[int] = Counter()
        self.tx_bytes_by_id: Counter[int] = Counter()
        self.transport = open_transport(url, self.counters, baud, capacity, kernel_filter)
        self.mav = MAVLink(_Sink(self), source_system, source_component)
        # Receiving decodes with a separate object that has no key: signatures are checked here
        # (framing.SignatureChecker) before pymavlink sees the frame.
        self._decoder = MAVLink(None, source_system, source_component)
        self._signer: framing.SignatureChecker | None = None
        if signing_key is not None:
            self._signer = framing.SignatureChecker(signing_key)
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = link_id
            s.timestamp = signing_ticks()
            s.allow_unsigned_callback = None
        self._tlog: BinaryIO | None = None
        self._tlog_flushed = 0.0
        if tlog is not None:
            self._tlog = open(tlog, "wb")
        self._last_seq: dict[tuple[int, int], tuple[int, bytes]] = {}
        #: Per sender (system, component): frames received, and frames missing from its
        #: sequence numbers (the link's loss, ``frame_loss``).
        self.frames_from: Counter[tuple[int, int]] = Counter()
        self.lost_from: Counter[tuple[int, int]] = Counter()
        #: Per sender: the gaps in its sequence numbers (runs of lost frames; the mean run is
        #: ``lost_from / loss_runs_from``).
        self.loss_runs_from: Counter[tuple[int, int]] = Counter()
        self._stream = bytearray()
        #: Source address of the last datagram parsed (UDP), for :meth:`lock_peer`.
        self.last_source: tuple[str, int] | None = None
        self.decode_ids = None

    # -- transport ------------------------------------------------------------------------------
    @property
    def capacity(self) -> float | None:
        """Bytes per second the link carries each way, when known (serial: baud / 10)."""
        return self.transport.capacity

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP address (for tests and logs)."""
        t = self.transport
        return t.local_address if isinstance(t, UdpTransport) else None

    @property
    def bound_url(self) -> str:
        """The connection string with the port the socket was given (``udpin:HOST:0`` asks the
        kernel for a free one; this says which)."""
        addr = self.local_address
        kind, _, rest = self.url.partition(":")
        if kind != "udpin" or addr is None:
            return self.url
        host, _, _ = rest.rpartition(":")
        return f"{kind}:{host}:{addr[1]}"

    @property
    def tcp(self) -> TcpTransport | None:
        t = self.transport
        return t if isinstance(t, TcpTransport) else None

    @property
    def serial(self) -> SerialTransport | None:
        t = self.transport
        return t if isinstance(t, SerialTransport) else None

    def lock_peer(self, addr: tuple[str, int] | None) -> None:
        """Accept datagrams from ``addr`` only (``udpin``); replies go there only. None unlocks."""
        if isinstance(self.transport, UdpTransport):
            self.transport.lock(addr)

    def write(self, buf: bytes) -> None:
        """Send raw bytes to every destination (counted, never raising, never blocking)."""
        if not self.transport.write(buf):
            self.counters["send_error"] += 1
            return
        self.counters["sent"] += 1
        self.counters["tx_bytes"] += len(buf)
        self.tx_bytes_by_id[framing.message_id(buf)] += len(buf)
        self._log_frame(buf)

    def send(self, msg: Any) -> None:
        """Pack (sign) and send a pymavlink message object."""
        self.mav.send(msg)

    def send_attitude_target(
        self,
        time_boot_ms: int,
        target_system: int,
        target_component: int,
        type_mask: int,
        q: tuple[float, ...] | list[float],
        rates: tuple[float, float, float],
        thrust: float,
    ) -> None:
        """SET_ATTITUDE_TARGET, the flight loop's one message a tick, packed here: the same
        bytes as pymavlink's ``set_attitude_target_send`` (MAVLink 2, trailing zeros trimmed,
        the link's sequence), at about a third of its cost. A signed link (or one with a send
        callback) goes through pymavlink."""
        mav = self.mav
        if mav.signing.sign_outgoing or mav.send_callback is not None:
            mav.set_attitude_target_send(
                time_boot_ms, target_system, target_component, type_mask, q, *rates, thrust
            )
            return
        payload = _ATTITUDE_PAYLOAD.pack(
            time_boot_ms, q[0], q[1], q[2], q[3], rates[0], rates[1], rates[2], thrust,
            target_system, target_component, type_mask,
        )  # fmt: skip
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        msg_id = _ATTITUDE_TARGET.id
        header = _HEADER_V2.pack(
            253, n, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16
        )  # fmt: skip
        buf = header + payload[:n]
        crc = x25crc(buf[1:] + bytes((_ATTITUDE_TARGET.crc_extra,))).crc
        buf += struct.pack("<H", crc)
        self.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)

    def close(self) -> None:
        self.transport.close()
        self._close_tlog()

    def flush(self) -> None:
        if self._tlog is not None:
            try:
                self._tlog.flush()
            except OSError as exc:
                self._tlog_failed(exc)

    def _close_tlog(self) -> None:
        if self._tlog is not None:
            try:
                self._tlog.close()
            except OSError as exc:
                self._tlog_failed(exc)
            self._tlog = None

    def _tlog_failed(self, exc: OSError) -> None:
        self.counters["log_error"] += 1
        if self._tlog is not None:
            log.warning("tlog disabled after a write error: %s", exc)
            f, self._tlog = self._tlog, None
            try:
                f.close()
            except OSError:
                pass

    def _log_frame(self, buf: bytes | bytearray) -> None:
        if self._tlog is None:
            return
        try:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
        except OSError as exc:
            self._tlog_failed(exc)

    # -- receive --------------------------------------------------------------------------------
    def fileno(self) -> int | None:
        """The transport's descriptor to wait on for :meth:`poll` (None: none now)."""
        return self.transport.fileno()

    def poll(self, budget: float = POLL_BUDGET, count_budget: bool = True) -> list[Any]:
        """The messages that arrived, within about ``budget`` seconds, never blocking. A poll
        that stops at its budget is counted (``poll_budget``: more came than one poll reads),
        unless ``count_budget`` is False: a caller whose budget is its own deadline (the flight
        loop's wait, whose end leaves the rest to the tick)."""
        out: list[Any] = []
        end = time.perf_counter() + budget
        t = self.transport
        while True:
            got = t.receive()
            if got is None:
                break
            data, addr = got
            self.counters["rx_bytes"] += len(data)
            if t.is_stream:
                self._stream.extend(data)
                used = self._digest_stream(out)
                del self._stream[:used]
                if len(self._stream) > _MAX_STREAM_BUFFER:
                    self.counters["bad_frame"] += 1
                    self._stream.clear()
            else:
                msgs = self._digest(data, final=True)
                if msgs and addr is not None:
                    self.last_source = addr
                    if isinstance(t, UdpTransport):
                        t.heard(addr)  # only a sender of valid MAVLink gets replies
                    out.extend(msgs)
            if time.perf_counter() >= end:
                if count_budget:
                    self.counters["poll_budget"] += 1
                break
        now = time.monotonic()
        if self._tlog is not None and now - self._tlog_flushed >= TLOG_FLUSH_PERIOD:
            self._tlog_flushed = now
            self.flush()
        return out

    def _digest_stream(self, out: list[Any]) -> int:
        res = framing.scan(self._stream, final=False)
        out.extend(self._accept_all(res))
        return res.used

    def _digest(self, data: bytes, final: bool) -> list[Any]:
        return self._accept_all(framing.scan(data, final=final))

    def _accept_all(self, res: framing.ScanResult) -> list[Any]:
        c = self.counters
        if res.bad:
            c["bad_frame"] += res.bad
        if res.incompat:
            c["incompat_flags"] += res.incompat
        if res.unknown:
            c["unknown_id"] += res.unknown
        if res.capped:
            c["scan_capped"] += 1
        msgs: list[Any] = []
        for frame in res.frames:
            if self._signer is not None:
                why = self._signer.check(frame, signing_ticks())
                if why is not None:
                    c["bad_signature"] += 1
                    c["bad_signature_" + why] += 1
                    continue
                s = self.mav.signing
                s.timestamp = max(s.timestamp, self._signer.newest)
            if self.decode_ids is not None and frame.msg_id not in self._decoded:
                self._accept(None, frame)  # counted and logged like any other, not decoded
                continue
            msg = self._decode(frame)
            if msg is not None and self._accept(msg, frame):
                msgs.append(msg)
        return msgs

    @property
    def decode_ids(self) -> frozenset[int] | None:
        """Message ids :meth:`poll` returns (None: all). Frames of other ids are checked,
        counted and logged in the tlog as before, but not decoded: on a chatty link (PX4's
        onboard link, about 30 kinds of message) decoding what nobody reads was most of the
        receive path's cost. Ids whose messages carry target ids are decoded whatever is
        asked, so that ``other_target`` counts as before."""
        return self._decode_ids

    @decode_ids.setter
    def decode_ids(self, ids: frozenset[int] | None) -> None:
        self._decode_ids = ids
        self._decoded = frozenset() if ids is None else ids | _TARGETED_IDS

    def _decode(self, frame: framing.Frame) -> Any | None:
        if frame.msg_id in framing.EXTRA_MESSAGES:
            return framing.ExtraMessage(
                frame.msg_id, frame.data, (frame.seq, frame.src_system, frame.src_component)
            )
        try:
            return self._decoder.decode(bytearray(frame.data))
        except MAVError:
            self.counters["bad_frame"] += 1
        except Exception:  # a decoder bug must not take the link down
            self.counters["bad_frame"] += 1
        return None

    def _accept(self, msg: Any, frame: framing.Frame) -> bool:
        key = (frame.src_system, frame.src_component)
        last = self._last_seq.get(key)
        if last is not None:
            behind = (last[0] - frame.seq) % 256
            if behind == 0 and frame.data == last[1]:
                self.counters["duplicate"] += 1
                return False
            if 0 < behind <= 63:
                self.counters["reordered"] += 1  # counted, delivered (see the module docstring)
        if last is None or not 0 < (last[0] - frame.seq) % 256 <= 63:
            self._last_seq[key] = (frame.seq, frame.data)
            if last is not None:
                # Frames skipped since that sender's previous one: lost on the way (or garbled).
                # One gap counts at most MAX_COUNTED_GAP, so one spoofed sequence number cannot
                # fake a lossy link.
                gap = min((frame.seq - last[0] - 1) % 256, MAX_COUNTED_GAP)
                self.lost_from[key] += gap
                self.loss_runs_from[key] += gap > 0
        self.frames_from[key] += 1
        if len(self._last_seq) > 1024:
            # Spoofed sender ids cannot grow these without bound.
            self._last_seq.clear()
            self.frames_from.clear()
            self.lost_from.clear()
            self.loss_runs_from.clear()
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.source_system):
            self.counters["other_target"] += 1
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.source_component):
            self.counters["other_target"] += 1
            return False
        self.counters["received"] += 1
        self.rx_bytes_by_id[frame.msg_id] += len(frame.data)
        if frame.msg_id in framing.EXTRA_MESSAGES:
            self.counters["extra_id"] += 1
        self._log_frame(frame.data)
        return True

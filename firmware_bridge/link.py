"""A MAVLink link that survives bad input: per-datagram parsing, drop counters, signing, tlog.

Connection strings follow pymavlink/MAVProxy: ``udpin:HOST:PORT`` (listen; replies go to every
address that has sent a valid message), ``udpout:HOST:PORT`` (send there, receive the replies),
``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (accept) and a serial device (with ``baud``).

Receiving. pymavlink's parser treats UDP as one byte stream, so one malformed datagram can swallow
the valid datagrams after it. Here every UDP datagram is scanned on its own: frames are located
by their start marker and length, each is decoded (CRC, signature, known id) independently, and a
bad frame costs only its own bytes. TCP and serial are byte streams by nature; the same scanner
runs over a carried-over buffer. Everything dropped is counted in :attr:`MavLink.counters`:

``bad_frame`` (CRC, length, prefix garbage), ``unknown_id``, ``bad_signature`` (signing on:
unsigned, wrong key or replayed), ``duplicate`` (same sender, sequence number and bytes as the
previous frame), ``reordered`` (sequence number up to 63 behind the newest from that sender
within 2 s), ``other_target`` (addressed to another system or component), and ``received``.

Sending packs with a pymavlink :class:`MAVLink` object (signed when a key is set) and writes the
bytes to every destination; send errors are counted (``send_error``), never raised.

``tlog``: every frame sent and every frame accepted is written as an 8-byte big-endian
microsecond UNIX timestamp followed by the raw frame, the format MAVProxy, MAVExplorer and
pymavlink's ``mavlink_connection("x.tlog")`` read.
"""

from __future__ import annotations

import hashlib
import logging
import socket
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

MAVLink = mavlink2.MAVLink
MAVError = mavlink2.MAVError
_V1, _V2 = 0xFE, 0xFD
_SIGNED = 0x01
_MAX_STREAM_BUFFER = 4096
#: Epoch of MAVLink 2 signing timestamps (1 Jan 2015), in UNIX seconds.
_SIGNING_EPOCH = 1420070400


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte signing key from a file: 32 raw bytes, 64 hex digits, or a passphrase (its
    SHA-256, as MAVProxy's ``signing setup`` does)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("utf-8", errors="strict").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


def _frame_length(buf: bytes | bytearray, i: int) -> int | None:
    """Length of the frame starting at ``buf[i]`` (a start marker), or None if the header is
    not complete yet."""
    n = len(buf) - i
    if buf[i] == _V2:
        if n < 3:
            return None
        length = 12 + buf[i + 1]
        if buf[i + 2] & _SIGNED:
            length += 13
        return length
    if n < 2:
        return None
    return 8 + buf[i + 1]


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
    baud : int
        Serial speed, for a serial device.
    signing_key : bytes, optional
        Enables MAVLink 2 signing: outgoing frames are signed, incoming frames without a valid
        signature are dropped (``bad_signature``).
    tlog : path, optional
        File to write the telemetry log to.
    link_id : int
        MAVLink 2 signing link id of this end.

    Messages that carry ``target_system``/``target_component`` are accepted when addressed to
    this end's ids or broadcast (0).
    """

    def __init__(
        self,
        url: str,
        source_system: int,
        source_component: int,
        baud: int = 115200,
        signing_key: bytes | None = None,
        tlog: str | Path | None = None,
        link_id: int = 0,
    ) -> None:
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.counters: Counter[str] = Counter()
        self.mav = MAVLink(_Sink(self), source_system, source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key has 32 bytes")
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = link_id
            s.timestamp = int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * 1e5)
            s.allow_unsigned_callback = None
        self._tlog: BinaryIO | None = open(tlog, "wb") if tlog is not None else None
        self._last_seq: dict[tuple[int, int], tuple[int, float, bytes]] = {}
        self._stream = bytearray()
        self._udp: socket.socket | None = None
        self._conn: Any = None
        self._udp_clients: set[tuple[str, int]] = set()
        self._udp_dest: tuple[str, int] | None = None
        self._open(url, baud)

    # -- transport ------------------------------------------------------------------------------
    def _open(self, url: str, baud: int) -> None:
        kind, _, rest = url.partition(":")
        if kind in ("udpin", "udpout", "udp"):
            host, _, port = rest.rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"bad UDP connection string {url!r}: use udpin:HOST:PORT")
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if kind in ("udpin", "udp"):
                # No SO_REUSEADDR: a second listener on the same port is an error, not a thief.
                sock.bind((host, int(port)))
            else:
                self._udp_dest = (socket.gethostbyname(host), int(port))
                sock.bind(("0.0.0.0", 0))
            sock.setblocking(False)
            self._udp = sock
        elif kind in ("tcp", "tcpin"):
            self._conn = mavutil.mavlink_connection(url, autoreconnect=True)
        else:
            self._conn = mavutil.mavlink_connection(url, baud=baud)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP address (for tests and logs)."""
        return self._udp.getsockname() if self._udp is not None else None

    def write(self, buf: bytes) -> None:
        """Send raw bytes to every destination (counted, never raising)."""
        try:
            if self._udp is not None:
                dests = [self._udp_dest] if self._udp_dest else list(self._udp_clients)
                for d in dests:
                    if d is not None:
                        self._udp.sendto(buf, d)
            elif self._conn is not None:
                self._conn.write(buf)
            self.counters["sent"] += 1
        except OSError:
            self.counters["send_error"] += 1
            return
        self._log_frame(buf)

    def send(self, msg: Any) -> None:
        """Pack (sign) and send a pymavlink message object."""
        self.mav.send(msg)

    def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
        if self._conn is not None:
            self._conn.close()
        if self._tlog is not None:
            self._tlog.flush()
            self._tlog.close()
            self._tlog = None

    def flush(self) -> None:
        if self._tlog is not None:
            self._tlog.flush()

    def _log_frame(self, buf: bytes | bytearray) -> None:
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    # -- receive --------------------------------------------------------------------------------
    def poll(self, max_datagrams: int = 256) -> list[Any]:
        """All messages that arrived, without blocking."""
        out: list[Any] = []
        if self._udp is not None:
            for _ in range(max_datagrams):
                try:
                    data, addr = self._udp.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP port unreachable and the like
                    self.counters["recv_error"] += 1
                    break
                msgs, _ = self._scan(data, final=True)
                if msgs and self._udp_dest is None:
                    self._udp_clients.add(addr)  # only a sender of valid MAVLink gets replies
                out.extend(msgs)
        elif self._conn is not None:
            for _ in range(max_datagrams):
                try:
                    data = self._conn.recv(4096)
                except OSError:
                    self.counters["recv_error"] += 1
                    break
                if not data:
                    break
                self._stream.extend(data if isinstance(data, bytes | bytearray) else data.encode())
                msgs, used = self._scan(self._stream, final=False)
                del self._stream[:used]
                if len(self._stream) > _MAX_STREAM_BUFFER:
                    self.counters["bad_frame"] += 1
                    self._stream.clear()
                out.extend(msgs)
        return out

    def _scan(self, buf: bytes | bytearray, final: bool) -> tuple[list[Any], int]:
        """Decode every frame in ``buf``; returns ``(messages, bytes consumed)``. With
        ``final`` (a datagram) an incomplete frame at the end is garbage; otherwise it waits."""
        msgs: list[Any] = []
        i, n = 0, len(buf)
        garbage = False
        while i < n:
            b = buf[i]
            if b != _V1 and b != _V2:
                i += 1
                garbage = True
                continue
            length = _frame_length(buf, i)
            if length is None or i + length > n:
                if final:
                    self.counters["bad_frame"] += 1
                    return msgs, n
                return msgs, i
            frame = bytearray(buf[i : i + length])
            msg = self._decode(frame)
            if msg is None:
                i += 1  # resynchronise on the next start marker
                continue
            i += length
            if self._accept(msg, frame):
                msgs.append(msg)
        if garbage:
            self.counters["bad_frame"] += 1
        return msgs, n

    def _decode(self, frame: bytearray) -> Any | None:
        try:
            msg = self.mav.decode(frame)
        except MAVError as exc:
            reason = str(getattr(exc, "message", exc))
            self.counters["bad_signature" if "signature" in reason else "bad_frame"] += 1
            return None
        except Exception:  # a decoder bug must not take the link down
            self.counters["bad_frame"] += 1
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.counters["unknown_id"] += 1
            return None
        return msg

    def _accept(self, msg: Any, frame: bytearray) -> bool:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        now = time.monotonic()
        last = self._last_seq.get(key)
        if last is not None and now - last[1] < 2.0:
            behind = (last[0] - seq) % 256
            if behind == 0 and bytes(frame) == last[2]:
                self.counters["duplicate"] += 1
                return False
            if 0 < behind <= 63:
                self.counters["reordered"] += 1
                return False
        self._last_seq[key] = (seq, now, bytes(frame))
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.source_system):
            self.counters["other_target"] += 1
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.source_component):
            self.counters["other_target"] += 1
            return False
        self.counters["received"] += 1
        self._log_frame(frame)
        return True

"""A MAVLink link that survives bad input and never blocks: per-datagram parsing, bounded work,
drop counters, signing, a tlog.

Connection strings follow pymavlink/MAVProxy: ``udpin:HOST:PORT`` (listen; replies go to the
senders of valid MAVLink, at most :data:`MAX_UDP_CLIENTS`), ``udpout:HOST:PORT`` (send there,
receive the replies), ``tcp:HOST:PORT`` (connect, reconnecting in the background),
``tcpin:HOST:PORT`` (accept one client at a time) and a serial device (with ``baud``; needs
pyserial).

Receiving. Every UDP datagram is scanned on its own (:func:`firmware_bridge.framing.scan`): frames
are located by start marker, header and CRC, so garbage costs only its own bytes and a valid
frame after garbage in the same datagram is kept. TCP and serial are byte streams; the same scanner
runs over a carried-over buffer. A datagram longer than :data:`MAX_DATAGRAM` is dropped unread.
:meth:`MavLink.poll` drains the transport for at most a time budget, so a flood delays nothing
else; what it leaves stays queued in a receive buffer of :data:`RECEIVE_BUFFER` bytes.
:meth:`MavLink.lock_peer` restricts a ``udpin`` link to one sender (the vehicle, once its
heartbeat identified it); datagrams from other addresses are then dropped before parsing.

Everything dropped is counted in :attr:`MavLink.counters`: ``bad_frame`` (garbage runs, failed
CRC, truncated frames), ``oversize`` (datagram dropped unread), ``scan_capped`` (CRC work cap hit),
``incompat_flags`` (valid frame with ``incompat_flags`` bits this side does not know: MAVLink
says drop), ``unknown_id`` (an id nobody here can check; skipped whole), ``bad_signature``
(signing on: unsigned, wrong key, forged or replayed), ``duplicate`` (same sender, sequence number
and bytes as that sender's previous frame), ``other_target`` (addressed to another system or
component), ``other_source`` (a locked link heard another address), and ``received``. Frames whose
sequence number is behind the sender's newest are counted as ``reordered`` but delivered: sequence
numbers are not authenticated, so dropping on them would let one spoofed frame silence a genuine
stream; stale *state* is rejected by the consumer from the message's own timestamps.

Sending packs with a pymavlink :class:`MAVLink` object (signed when a key is set) and writes the
bytes to every destination without blocking; errors are counted (``send_error``), never raised.

``tlog``: every frame sent and every CRC-valid frame received (also ids pymavlink does not decode,
e.g. PX4's EVENT) is written as an 8-byte big-endian microsecond UNIX timestamp and the raw
frame, the format MAVProxy and pymavlink read. It is flushed every :data:`TLOG_FLUSH_PERIOD`; a
write error (disk full, file size limit) disables it, counts ``log_error`` and warns once.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import socket
import struct
import time
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge import framing

log = logging.getLogger(__name__)

MAVLink = mavlink2.MAVLink
MAVError = mavlink2.MAVError
#: Largest datagram parsed; a sender packing frames stays well below it (an Ethernet MTU is 1500).
MAX_DATAGRAM = 4096
#: Kernel receive buffer requested for UDP sockets [bytes] (holds a burst between polls).
RECEIVE_BUFFER = 4 << 20
#: Most UDP clients a ``udpin`` link replies to; the least recently heard goes first.
MAX_UDP_CLIENTS = 8
#: Default time budget of one :meth:`MavLink.poll` [s].
POLL_BUDGET = 0.004
#: How often the tlog is flushed [s].
TLOG_FLUSH_PERIOD = 0.1
#: Unsent TCP bytes kept while the socket is busy; beyond that frames are dropped and counted.
_MAX_TCP_BACKLOG = 64 * 1024
#: First reconnection attempt after a TCP drop [s]; doubles per failure up to the maximum.
_TCP_RECONNECT_FIRST, _TCP_RECONNECT_MAX = 0.1, 2.0
_MAX_STREAM_BUFFER = 4 * framing.MAX_FRAME
#: Epoch of MAVLink 2 signing timestamps (1 Jan 2015), in UNIX seconds.
_SIGNING_EPOCH = 1420070400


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


def parse_host_port(url: str, listen: bool = False) -> tuple[str, int]:
    """``HOST`` and ``PORT`` of ``kind:HOST:PORT``; ``ValueError`` naming the URL otherwise.
    A listening end may ask for port 0 (any free port)."""
    _, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    low = 0 if listen else 1
    if not host or not port.isdigit() or not low <= int(port) < 65536:
        raise ValueError(
            f"bad connection string {url!r}: use KIND:HOST:PORT with a port {low}-65535"
        )
    return host, int(port)


class _Sink:
    """What pymavlink's ``MAVLink.send`` writes to: the link's send path."""

    def __init__(self, link: MavLink) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link.write(buf)


class _TcpTransport:
    """A non-blocking TCP byte stream: a client that reconnects in the background, or a server
    that accepts one client at a time. Nothing here sleeps or waits."""

    def __init__(self, host: str, port: int, listen: bool, counters: Counter[str]) -> None:
        self.addr = (host, port)
        self.listen = listen
        self.counters = counters
        self.sock: socket.socket | None = None
        self.server: socket.socket | None = None
        self.connecting = False
        self.next_attempt = 0.0
        self.retry_delay = _TCP_RECONNECT_FIRST
        self.backlog = bytearray()
        #: Server side only: hold received bytes this long before parsing (see :meth:`read`).
        self.parse_delay: float | None = None
        self.staged: list[tuple[float, bytes]] = []
        if listen:
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(self.addr)
            srv.listen(1)
            srv.setblocking(False)
            self.server = srv
        else:
            self._connect()

    def _connect(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        err = s.connect_ex(self.addr)
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            s.close()
            self._schedule_retry()
            return
        self.sock, self.connecting = s, err != 0

    def _drop(self, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
            self.counters["tcp_disconnect"] += 1
            log.warning("TCP link %s:%d %s", *self.addr, why)
        self.sock, self.connecting = None, False
        self.backlog.clear()
        lost = sum(len(c) for _, c in self.staged)
        if lost:
            self.counters["lost_on_disconnect"] += lost
        self.staged.clear()
        self._schedule_retry()

    def _schedule_retry(self) -> None:
        self.next_attempt = time.monotonic() + self.retry_delay
        self.retry_delay = min(2.0 * self.retry_delay, _TCP_RECONNECT_MAX)

    def service(self) -> None:
        """Accept, finish or retry a connection, flush the backlog: all without blocking."""
        if self.server is not None and self.sock is None:
            try:
                conn, _ = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(False)
            self.sock = conn
        if self.sock is None:
            if not self.listen and time.monotonic() >= self.next_attempt:
                self._connect()
            return
        if self.connecting:
            err = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err not in (0, errno.EINPROGRESS):
                self._drop(f"connect failed ({errno.errorcode.get(err, err)})")
                return
            try:
                self.sock.getpeername()
            except OSError:
                return  # still connecting
            self.connecting = False
            self.retry_delay = _TCP_RECONNECT_FIRST
            self.counters["tcp_connect"] += 1
        if self.backlog:
            self._send_now()

    def _send_now(self) -> None:
        assert self.sock is not None
        try:
            sent = self.sock.send(self.backlog)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(f"write failed: {exc}")
            return
        del self.backlog[:sent]

    def write(self, buf: bytes) -> bool:
        if self.sock is None or self.connecting:
            return False
        if len(self.backlog) + len(buf) > _MAX_TCP_BACKLOG:
            return False
        self.backlog += buf
        self._send_now()
        return True

    def read(self) -> bytes:
        """What arrived; empty when nothing did. A closed connection is dropped and retried.

        With :attr:`parse_delay` set (the SITL peer as ArduPilot), bytes are released only after
        they have waited that long, and bytes still waiting when the peer disconnects are lost
        (counted ``lost_on_disconnect``): what ArduPilot SITL does to a command sent just before
        the client closes."""
        self.service()
        if self.sock is None or self.connecting:
            return b""
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            data = None
        except OSError as exc:
            self._drop(f"read failed: {exc}")
            return b""
        if data == b"":
            self._drop("closed by the peer")
            return b""
        if self.parse_delay is None:
            return data or b""
        now = time.monotonic()
        if data:
            self.staged.append((now, data))
        out = bytearray()
        while self.staged and now - self.staged[0][0] >= self.parse_delay:
            out += self.staged.pop(0)[1]
        return bytes(out)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.server is not None:
            self.server.close()
            self.server = None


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
        for name, v in (("source_system", source_system), ("source_component", source_component)):
            if not 0 < v < 256:
                raise ValueError(f"{name} must lie in 1..255, got {v!r}")
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.counters: Counter[str] = Counter()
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
        self._stream = bytearray()
        self._udp: socket.socket | None = None
        self._tcp: _TcpTransport | None = None
        self._serial: Any = None
        self._udp_clients: OrderedDict[tuple[str, int], None] = OrderedDict()
        self._udp_dest: tuple[str, int] | None = None
        self._locked: tuple[str, int] | None = None
        self._rx = bytearray(65536)
        #: Source address of the last datagram parsed (UDP), for :meth:`lock_peer`.
        self.last_source: tuple[str, int] | None = None
        self._open(url, baud)

    # -- transport ------------------------------------------------------------------------------
    def _open(self, url: str, baud: int) -> None:
        kind, _, _ = url.partition(":")
        if kind in ("udpin", "udpout", "udp"):
            host, port = parse_host_port(url, listen=kind != "udpout")
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            _grow_receive_buffer(sock)
            if kind in ("udpin", "udp"):
                # No SO_REUSEADDR: a second listener on the same port is an error, not a thief.
                sock.bind((host, port))
            else:
                self._udp_dest = (socket.gethostbyname(host), port)
                sock.bind(("0.0.0.0", 0))
            sock.setblocking(False)
            self._udp = sock
        elif kind in ("tcp", "tcpin"):
            host, port = parse_host_port(url, listen=kind == "tcpin")
            self._tcp = _TcpTransport(host, port, kind == "tcpin", self.counters)
        elif url.startswith("/dev/") or url.upper().startswith("COM"):
            try:
                import serial  # noqa: F401  (pyserial, used by pymavlink)
            except ImportError:
                raise ValueError(
                    f"serial link {url!r} needs pyserial: pip install pyserial"
                ) from None
            from pymavlink import mavutil

            self._serial = mavutil.mavlink_connection(url, baud=baud)
        else:
            raise ValueError(
                f"unknown connection string {url!r}: use udpin:, udpout:, tcp:, tcpin: or a "
                "serial device"
            )

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP address (for tests and logs)."""
        return self._udp.getsockname() if self._udp is not None else None

    @property
    def tcp(self) -> _TcpTransport | None:
        return self._tcp

    def lock_peer(self, addr: tuple[str, int] | None) -> None:
        """Accept datagrams from ``addr`` only (``udpin``); replies go there only. None unlocks."""
        if self._udp is None or self._udp_dest is not None:
            return
        self._locked = addr
        if addr is not None:
            self._udp_clients = OrderedDict([(addr, None)])

    def write(self, buf: bytes) -> None:
        """Send raw bytes to every destination (counted, never raising, never blocking)."""
        ok = True
        try:
            if self._udp is not None:
                dests = [self._udp_dest] if self._udp_dest else list(self._udp_clients)
                for d in dests:
                    if d is not None:
                        self._udp.sendto(buf, d)
            elif self._tcp is not None:
                ok = self._tcp.write(buf)
            elif self._serial is not None:
                self._serial.write(buf)
        except OSError:
            ok = False
        if not ok:
            self.counters["send_error"] += 1
            return
        self.counters["sent"] += 1
        self._log_frame(buf)

    def send(self, msg: Any) -> None:
        """Pack (sign) and send a pymavlink message object."""
        self.mav.send(msg)

    def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
        if self._tcp is not None:
            self._tcp.close()
        if self._serial is not None:
            self._serial.close()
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
    def poll(self, budget: float = POLL_BUDGET) -> list[Any]:
        """The messages that arrived, within about ``budget`` seconds, never blocking."""
        out: list[Any] = []
        end = time.perf_counter() + budget
        if self._udp is not None:
            self._poll_udp(out, end)
        elif self._tcp is not None:
            self._poll_stream(out, end, self._tcp.read)
        elif self._serial is not None:
            self._poll_stream(out, end, lambda: self._serial.recv(4096))
        now = time.monotonic()
        if self._tlog is not None and now - self._tlog_flushed >= TLOG_FLUSH_PERIOD:
            self._tlog_flushed = now
            self.flush()
        return out

    def _poll_udp(self, out: list[Any], end: float) -> None:
        assert self._udp is not None
        view = memoryview(self._rx)
        while True:
            try:
                n, addr = self._udp.recvfrom_into(self._rx)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable and the like
                self.counters["recv_error"] += 1
                return
            if self._locked is not None and addr != self._locked:
                self.counters["other_source"] += 1
            elif n > MAX_DATAGRAM:
                self.counters["oversize"] += 1  # dropped unread: no frame sequence is this long
            else:
                got = self._digest(view[:n].tobytes(), final=True)
                if got:
                    self.last_source = addr
                    if self._udp_dest is None:
                        self._remember_client(addr)  # only a sender of valid MAVLink gets replies
                    out.extend(got)
            if time.perf_counter() >= end:
                self.counters["poll_budget"] += 1
                return

    def _remember_client(self, addr: tuple[str, int]) -> None:
        if self._locked is not None:
            return
        clients = self._udp_clients
        clients[addr] = None
        clients.move_to_end(addr)
        while len(clients) > MAX_UDP_CLIENTS:
            clients.popitem(last=False)

    def _poll_stream(self, out: list[Any], end: float, read: Any) -> None:
        while True:
            try:
                data = read()
            except OSError:
                self.counters["recv_error"] += 1
                return
            if not data:
                return
            self._stream.extend(data if isinstance(data, bytes | bytearray) else data.encode())
            used = self._digest_stream(out)
            del self._stream[:used]
            if len(self._stream) > _MAX_STREAM_BUFFER:
                self.counters["bad_frame"] += 1
                self._stream.clear()
            if time.perf_counter() >= end:
                self.counters["poll_budget"] += 1
                return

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
            msg = self._decode(frame)
            if msg is not None and self._accept(msg, frame):
                msgs.append(msg)
        return msgs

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
        if len(self._last_seq) > 1024:
            self._last_seq.clear()  # spoofed sender ids cannot grow this without bound
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.source_system):
            self.counters["other_target"] += 1
            return False
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.source_component):
            self.counters["other_target"] += 1
            return False
        self.counters["received"] += 1
        if isinstance(msg, framing.ExtraMessage):
            self.counters["extra_id"] += 1
        self._log_frame(frame.data)
        return True


def _grow_receive_buffer(sock: socket.socket) -> None:
    """Ask for :data:`RECEIVE_BUFFER` (forced when privileged, else up to the system limit)."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, RECEIVE_BUFFER)
            return
        except OSError:
            pass
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
    except OSError:
        pass

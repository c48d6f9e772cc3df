"""TCP: ``tcp:HOST:PORT`` (connect, reconnecting in the background) and ``tcpin:HOST:PORT``
(accept one client at a time). A byte stream: frames may arrive split anywhere."""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections import Counter

from firmware_bridge.transports.base import Address, Backlog, Reconnector
from firmware_bridge.transports.udp import parse_host_port

log = logging.getLogger(__name__)

#: Unsent TCP bytes kept while the socket is busy; beyond that frames are dropped and counted.
MAX_TCP_BACKLOG = 64 * 1024
#: First reconnection attempt after a TCP drop [s]; doubles per failure up to the maximum.
TCP_RECONNECT_FIRST, TCP_RECONNECT_MAX = 0.1, 2.0


class TcpTransport:
    """A non-blocking TCP byte stream: a client that reconnects in the background, or a server
    that accepts one client at a time. Nothing here sleeps or waits."""

    is_stream = True

    def __init__(self, url: str, counters: Counter[str], capacity: float | None = None) -> None:
        kind, _, _ = url.partition(":")
        self.listen = kind == "tcpin"
        self.addr = parse_host_port(url, listen=self.listen)
        self.counters = counters
        self.capacity = capacity
        self.sock: socket.socket | None = None
        self.server: socket.socket | None = None
        self.connecting = False
        self.retry = Reconnector(TCP_RECONNECT_FIRST, TCP_RECONNECT_MAX)
        self.backlog = Backlog(MAX_TCP_BACKLOG)
        #: Server side only: hold received bytes this long before parsing (see :meth:`read`).
        self.parse_delay: float | None = None
        self.staged: list[tuple[float, bytes]] = []
        if self.listen:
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
            self.retry.failed()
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
        self.retry.failed()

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
            if not self.listen and self.retry.due():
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
            self.retry.succeeded()
            self.counters["tcp_connect"] += 1
        if self.backlog.data:
            self._send_now()

    def _send_now(self) -> None:
        assert self.sock is not None
        try:
            sent = self.sock.send(self.backlog.data)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(f"write failed: {exc}")
            return
        self.backlog.consumed(sent)

    def write(self, data: bytes) -> bool:
        if self.sock is None or self.connecting:
            return False
        if not self.backlog.add(data):
            return False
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

    def receive(self) -> tuple[bytes, Address | None] | None:
        data = self.read()
        return (data, None) if data else None

    def fileno(self) -> int | None:
        if self.sock is None or self.connecting or self.parse_delay is not None:
            return None  # nothing to read yet, or (the peer's staging) ready by the clock
        return self.sock.fileno()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.server is not None:
            self.server.close()
            self.server = None

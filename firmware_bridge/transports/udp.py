"""UDP: ``udpin:HOST:PORT`` (listen; replies go to the senders of valid MAVLink, at most
:data:`MAX_UDP_CLIENTS`) and ``udpout:HOST:PORT`` (send there, receive the replies).

Each datagram is one unit for the framing above (garbage in one cannot cost the next). A
datagram longer than :data:`MAX_DATAGRAM` is dropped unread (``oversize``). :meth:`lock` keeps
a ``udpin`` link to one sender (the vehicle, once its heartbeat identified it): datagrams from
other addresses are then dropped before parsing (``other_source``).
"""

from __future__ import annotations

import socket
from collections import Counter, OrderedDict

from firmware_bridge.transports.base import Address

#: Largest datagram parsed; a sender packing frames stays well below it (an Ethernet MTU is 1500).
MAX_DATAGRAM = 4096
#: Kernel receive buffer requested for UDP sockets [bytes] (holds a burst between polls).
RECEIVE_BUFFER = 4 << 20
#: Most UDP clients a ``udpin`` link replies to; the least recently heard goes first.
MAX_UDP_CLIENTS = 8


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


class UdpTransport:
    """A non-blocking UDP socket (see the module docstring)."""

    is_stream = False

    def __init__(
        self,
        url: str,
        counters: Counter[str],
        capacity: float | None = None,
        kernel_filter: bool = True,
    ) -> None:
        kind, _, _ = url.partition(":")
        host, port = parse_host_port(url, listen=kind != "udpout")
        self.counters = counters
        self.capacity = capacity
        self.kernel_filter = kernel_filter
        self.connected = False
        self.dest: Address | None = None
        self.locked: Address | None = None
        self.clients: OrderedDict[Address, None] = OrderedDict()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _grow_receive_buffer(sock)
        if kind == "udpout":
            self.dest = (socket.gethostbyname(host), port)
            sock.bind(("0.0.0.0", 0))
        else:
            # No SO_REUSEADDR: a second listener on the same port is an error, not a thief.
            sock.bind((host, port))
        sock.setblocking(False)
        self.sock = sock
        self._bound = (host, port)
        self._rx = bytearray(65536)
        self._view = memoryview(self._rx)

    @property
    def local_address(self) -> Address:
        return self.sock.getsockname()

    def lock(self, addr: Address | None) -> None:
        """Accept datagrams from ``addr`` only (``udpin``); replies go there only. None unlocks.

        With ``kernel_filter`` the socket is also connected to ``addr``: the kernel then drops
        every other sender's datagrams before they are queued, so a flood from elsewhere costs
        the daemon nothing and cannot push the vehicle's frames out of the receive buffer.
        Datagrams queued before the lock are still checked here (``other_source``)."""
        if self.dest is not None:
            return
        if addr is None and self.connected:
            self._reopen()  # a connected UDP socket cannot be unconnected portably
        self.locked = addr
        if addr is not None:
            self.clients = OrderedDict([(addr, None)])
            if self.kernel_filter and not self.connected:
                try:
                    self.sock.connect(addr)
                    self.connected = True
                except OSError:
                    self.counters["connect_error"] += 1  # the user-space filter still holds

    def _reopen(self) -> None:
        self.sock.close()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _grow_receive_buffer(sock)
        sock.bind(self._bound)
        sock.setblocking(False)
        self.sock, self.connected = sock, False

    def heard(self, addr: Address) -> None:
        """``addr`` sent valid MAVLink: it gets replies (``udpin``)."""
        if self.dest is not None or self.locked is not None:
            return
        clients = self.clients
        clients[addr] = None
        clients.move_to_end(addr)
        while len(clients) > MAX_UDP_CLIENTS:
            clients.popitem(last=False)

    def receive(self) -> tuple[bytes, Address | None] | None:
        buf = self._rx
        while True:
            try:
                n, addr = self.sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError:  # ICMP port unreachable and the like
                self.counters["recv_error"] += 1
                return None
            if self.locked is not None and addr != self.locked:
                self.counters["other_source"] += 1
            elif n > MAX_DATAGRAM:
                self.counters["oversize"] += 1  # dropped unread: no frame sequence is this long
            else:
                return self._view[:n].tobytes(), addr

    def write(self, data: bytes) -> bool:
        try:
            if self.connected:
                self.sock.send(data)
                return True
            dests = [self.dest] if self.dest is not None else list(self.clients)
            for d in dests:
                self.sock.sendto(data, d)
        except OSError:
            return False
        return True

    def fileno(self) -> int | None:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()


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

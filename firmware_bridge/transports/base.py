"""The interface every transport implements, and what they share.

A transport moves bytes and nothing else: :class:`~firmware_bridge.link.MavLink` above it does
the framing (one scan per datagram, or over a carried-over buffer for a byte stream), the
signing, the counters that concern frames, and the tlog. A transport never blocks and never
raises on I/O: a failed read or write is counted in the link's counters, and a transport that
can lose its connection (TCP, a serial device) reopens it in the background.
"""

from __future__ import annotations

import time
from typing import Protocol

#: A datagram's source (UDP); None for byte streams.
Address = tuple[str, int]


class Transport(Protocol):
    """What :class:`~firmware_bridge.link.MavLink` needs of a transport."""

    #: True for byte streams (TCP, serial: frames may be split anywhere), False for datagrams.
    is_stream: bool
    #: Bytes per second the transport can carry in each direction, when it is known (a serial
    #: line's baud rate / 10); None for links without a known limit.
    capacity: float | None

    def receive(self) -> tuple[bytes, Address | None] | None:
        """One datagram with its source, or the stream bytes that wait (source None); None when
        nothing waits. Never blocks."""
        ...

    def write(self, data: bytes) -> bool:
        """Queue or send ``data`` without blocking; False when it was dropped."""
        ...

    def fileno(self) -> int | None:
        """The descriptor that turns readable when :meth:`receive` has bytes to give; None
        while there is none to wait on (a connection or a device being reopened)."""
        ...

    def close(self) -> None: ...


class Reconnector:
    """Back-off for a transport that reopens what it lost: the first attempt after ``first``
    seconds, doubling per failure up to ``most``."""

    def __init__(self, first: float, most: float) -> None:
        self.first, self.most = first, most
        self.delay = first
        self.next_attempt = 0.0

    def due(self) -> bool:
        return time.monotonic() >= self.next_attempt

    def failed(self) -> None:
        self.next_attempt = time.monotonic() + self.delay
        self.delay = min(2.0 * self.delay, self.most)

    def succeeded(self) -> None:
        self.delay = self.first


class Backlog:
    """Bytes written while the transport could not take them all, bounded: beyond ``limit``
    a frame is dropped whole (a partial frame on the wire would cost the receiver a resync)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.data = bytearray()

    def add(self, buf: bytes) -> bool:
        if len(self.data) + len(buf) > self.limit:
            return False  # counted by the link as a send error
        self.data += buf
        return True

    def consumed(self, n: int) -> None:
        del self.data[:n]

    def clear(self) -> None:
        self.data.clear()

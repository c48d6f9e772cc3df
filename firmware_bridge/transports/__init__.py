"""The transports under :class:`~firmware_bridge.link.MavLink`, one module each behind one
interface (``Transport``): UDP, TCP and serial devices.

:func:`open_transport` picks one by the connection string (pymavlink/MAVProxy syntax).
"""

from __future__ import annotations

from collections import Counter

from firmware_bridge.transports.base import Address, Transport
from firmware_bridge.transports.serial import SerialOpenError, SerialTransport, is_serial_url
from firmware_bridge.transports.tcp import TcpTransport
from firmware_bridge.transports.udp import UdpTransport, parse_host_port

__all__ = [
    "Address",
    "SerialOpenError",
    "SerialTransport",
    "TcpTransport",
    "Transport",
    "UdpTransport",
    "open_transport",
    "parse_host_port",
]

#: Default serial speed when none is given (pymavlink's).
DEFAULT_BAUD = 115200


def open_transport(
    url: str,
    counters: Counter[str],
    baud: int | None = None,
    capacity: float | None = None,
    kernel_filter: bool = True,
) -> UdpTransport | TcpTransport | SerialTransport:
    """The transport for ``url``; ValueError naming the URL when it is not one.

    ``capacity`` [bytes/s each way] is what the link carries when the transport cannot know it
    (a radio behind a fast UART); a serial line's own capacity is its baud rate / 10."""
    if capacity is not None and not (capacity > 0 and capacity < float("inf")):
        raise ValueError(f"link capacity {capacity!r} must be a positive number of bytes/s")
    kind, _, _ = url.partition(":")
    if kind in ("udpin", "udpout", "udp"):
        return UdpTransport(url, counters, capacity, kernel_filter)
    if kind in ("tcp", "tcpin"):
        return TcpTransport(url, counters, capacity)
    if is_serial_url(url):
        return SerialTransport(url, DEFAULT_BAUD if baud is None else baud, counters, capacity)
    raise ValueError(
        f"unknown connection string {url!r}: use udpin:, udpout:, tcp:, tcpin: or a "
        "serial device path"
    )

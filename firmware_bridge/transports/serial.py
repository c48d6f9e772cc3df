"""A serial device: ``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``/dev/serial/by-id/...``, a
pseudo-terminal, ``COM3``, at ``baud`` (8N1: 10 bits a byte on the wire).

pyserial opens and configures the port (raw mode, any baud rate the driver takes); reading and
writing go straight to its file descriptor without blocking, because pyserial's own non-blocking
write spins while the driver's buffer is full. A byte stream: frames may arrive split anywhere.

A device that fails (a USB adapter unplugged: EIO/ENODEV/ENXIO, the path vanishes) is closed
and counted (``serial_disconnect``); it is reopened in the background, at most every
:data:`REOPEN_MAX` seconds, and counted again (``serial_connect``) when it is back. Bytes
written while it is gone are dropped (``send_error`` in the link). At start-up, a device that
does not exist or cannot be opened is a :class:`SerialOpenError` (a ``ValueError``) with the
likely fix, before anything is sent.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from collections import Counter
from typing import Any

from firmware_bridge.transports.base import Address, Backlog, Reconnector

log = logging.getLogger(__name__)

#: Bits per byte on an 8N1 line (start, eight data, stop).
BITS_PER_BYTE = 10
#: Baud rates accepted (what USB adapters and autopilot UARTs run at).
MIN_BAUD, MAX_BAUD = 1200, 12_000_000
#: Reopen attempts after a device was lost [s]: first, then doubling up to the maximum.
REOPEN_FIRST, REOPEN_MAX = 0.2, 1.0
#: Unsent bytes kept while the driver's buffer is full: 0.2 s of the line, at least 1 KiB.
BACKLOG_SECONDS = 0.2
_READ_SIZE = 4096
#: How often an idle port checks that its device node still exists [s].
PATH_CHECK_PERIOD = 0.25


class SerialOpenError(ValueError):
    """The device cannot be used (missing, no permission, busy, not a serial port)."""


def is_serial_url(url: str) -> bool:
    """A device path or a Windows COM port (what is not ``kind:...``)."""
    return url.startswith("/") or url.upper().startswith("COM")


def check_baud(baud: Any) -> int:
    """``baud`` as an int in [:data:`MIN_BAUD`, :data:`MAX_BAUD`], else ValueError."""
    if isinstance(baud, bool) or not isinstance(baud, int | float) or baud != int(baud):
        raise ValueError(f"baud {baud!r} is not a whole number")
    if not MIN_BAUD <= baud <= MAX_BAUD:
        raise ValueError(f"baud {int(baud)} is outside {MIN_BAUD}..{MAX_BAUD}")
    return int(baud)


def line_capacity(baud: int) -> float:
    """Bytes per second each way on an 8N1 line."""
    return baud / BITS_PER_BYTE


def _open_error(path: str, exc: BaseException) -> SerialOpenError:
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code == errno.ENOENT or "No such file" in text:
        hint = "no such device: is the adapter plugged in? (ls /dev/ttyUSB* /dev/ttyACM*)"
    elif code in (errno.EACCES, errno.EPERM) or "Permission denied" in text:
        hint = (
            "permission denied: add the user to the dialout group "
            "(sudo usermod -aG dialout $USER, then log in again)"
        )
    elif code == errno.EBUSY or "busy" in text.lower() or "exclusively lock" in text:
        hint = "the device is busy: another program (a router, a ground station) has it open"
    else:
        hint = text
    return SerialOpenError(f"serial device {path}: {hint}")


class SerialTransport:
    """A non-blocking serial port that survives being unplugged (see the module docstring)."""

    is_stream = True

    def __init__(
        self, path: str, baud: int, counters: Counter[str], capacity: float | None = None
    ) -> None:
        try:
            import serial  # pyserial
        except ImportError:
            raise SerialOpenError(
                f"serial device {path} needs pyserial: pip install pyserial"
            ) from None
        self._serial_module = serial
        self.path = path
        self.baud = check_baud(baud)
        self.counters = counters
        line = line_capacity(self.baud)
        self.capacity = line if capacity is None else min(capacity, line)
        self.port: Any = None
        self.retry = Reconnector(REOPEN_FIRST, REOPEN_MAX)
        self.backlog = Backlog(max(1024, int(BACKLOG_SECONDS * line)))
        self._check_path = path.startswith("/")
        self._next_path_check = 0.0
        try:
            self._open()
        except (OSError, serial.SerialException) as exc:
            raise _open_error(path, exc) from None

    def _open(self) -> None:
        serial = self._serial_module
        port = serial.Serial(self.path, self.baud, timeout=0, write_timeout=0, exclusive=True)
        fd = port.fileno()
        os.set_blocking(fd, False)
        self.port = port

    @property
    def connected(self) -> bool:
        return self.port is not None

    def _close_port(self) -> bool:
        """Close the port if open; True if it was."""
        if self.port is None:
            return False
        try:
            self.port.close()
        except (OSError, self._serial_module.SerialException):
            pass
        self.port = None
        return True

    def _lost(self, why: str) -> None:
        if self._close_port():
            self.counters["serial_disconnect"] += 1
            log.warning("serial device %s lost: %s", self.path, why)
        self.backlog.clear()
        self.retry.failed()

    def _service(self) -> None:
        """Reopen a lost device when due (never blocking: the open is non-blocking)."""
        if self.port is not None or not self.retry.due():
            return
        try:
            self._open()
        except (OSError, self._serial_module.SerialException, ValueError):
            self.retry.failed()
            return
        self.retry.succeeded()
        self.counters["serial_connect"] += 1
        log.warning("serial device %s is back", self.path)

    def receive(self) -> tuple[bytes, Address | None] | None:
        self._service()
        if self.port is None:
            return None
        if self.backlog.data:
            self._send_now()
            if self.port is None:
                return None
        try:
            data = os.read(self.port.fileno(), _READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:  # EIO / ENODEV / ENXIO: unplugged
            self._lost(f"read failed: {exc}")
            return None
        if not data:
            # A tty in raw mode (VMIN 0) reads 0 bytes when none wait; some USB drivers do so
            # after a hang-up too, so a device node that vanished is noticed here.
            now = time.monotonic()
            if self._check_path and now >= self._next_path_check:
                self._next_path_check = now + PATH_CHECK_PERIOD
                if not os.path.exists(self.path):
                    self._lost("the device node vanished")
            return None
        return data, None

    def _send_now(self) -> None:
        assert self.port is not None
        try:
            n = os.write(self.port.fileno(), self.backlog.data)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lost(f"write failed: {exc}")
            return
        self.backlog.consumed(n)

    def fileno(self) -> int | None:
        return None if self.port is None else int(self.port.fileno())

    def write(self, data: bytes) -> bool:
        self._service()
        if self.port is None or not self.backlog.add(data):
            return False
        self._send_now()
        return self.port is not None

    def close(self) -> None:
        self._close_port()

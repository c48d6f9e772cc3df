"""A serial line for tests: two pseudo-terminal pairs joined by a relay thread that carries the
bytes each way at a baud rate (10 bits a byte, 8N1), the way a UART or a telemetry radio does.

``a_path`` and ``b_path`` are stable paths (symlinks to the pseudo-terminals' slave ends) that
the daemon and the SITL peer open as serial devices. Options: byte loss and bit errors (each
byte independently, or in bursts of a mean length, or of a fixed length at a fixed spacing:
:class:`ByteErrors`), a radio's air rate below the UART's (``air_rate``: the line carries that
many bytes a second, whatever baud the two ends were told), a bounded buffer per direction
(default 4 KiB, a flight controller's serial buffer: 0.7 s at 57,600 baud; bytes beyond it are
lost, as a UART or a radio drops them), bytes injected into one direction (a router sharing
the port), and :meth:`unplug` / :meth:`replug` (the master ends close, the paths vanish, then
come back on new pseudo-terminals).
"""

from __future__ import annotations

import errno
import os
import pty
import random
import select
import socket
import threading
import time
import tty
from collections import deque
from pathlib import Path

from firmware_bridge import framing  # the router's parser: it forwards whole frames


class _Pty:
    def __init__(self, path: Path) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)  # no echo, no line discipline before the opener configures it
        self.slave_name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self.master, False)
        self.path = path
        if path.is_symlink() or path.exists():
            path.unlink()
        path.symlink_to(self.slave_name)

    def close(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(self.master)


class _Direction:
    """Bytes waiting to cross one way, and what happened to them."""

    def __init__(self, limit: int) -> None:
        self.queue: deque[bytes] = deque()
        self.queued = 0
        self.limit = limit
        self.carried = 0
        self.lost = 0
        self.corrupted = 0
        self.overflowed = 0
        self.credit = 0.0
        self.max_queued = 0

    def put(self, data: bytes) -> None:
        room = self.limit - self.queued
        if len(data) > room:
            self.overflowed += len(data) - max(room, 0)
            data = data[: max(room, 0)]
        if data:
            self.queue.append(data)
            self.queued += len(data)
            self.max_queued = max(self.max_queued, self.queued)

    def take(self, n: int) -> bytes:
        out = bytearray()
        while self.queue and len(out) < n:
            chunk = self.queue.popleft()
            need = n - len(out)
            if len(chunk) > need:
                self.queue.appendleft(chunk[need:])
                chunk = chunk[:need]
            out += chunk
        self.queued -= len(out)
        return bytes(out)


class ByteErrors:
    """Which bytes a line loses or flips: ``loss`` and ``bit_error`` are the shares of bytes
    (in the long run); with ``burst_bytes`` (mean length) they come in spells, as a radio fade
    or a noise burst on a wire makes them: a two-state chain per byte, every byte of a spell
    hit (lost or flipped in the same proportion). Without it, each byte independently. With
    ``periodic`` as well, the spells are exactly ``burst_bytes`` long and come at a fixed
    spacing (``burst_bytes / share`` bytes from the start of one to the next, the first one
    ending a spacing in), as interference from a periodic source makes them: a window of the
    line as long as the spacing holds one whatever its phase, which a test can rely on."""

    def __init__(
        self,
        loss: float,
        bit_error: float,
        rng: random.Random,
        burst_bytes: float | None = None,
        periodic: bool = False,
    ) -> None:
        self.loss, self.bit_error, self.rng = loss, bit_error, rng
        share = loss + bit_error
        if burst_bytes is not None and not (burst_bytes >= 1.0 and 0.0 <= share < 1.0):
            raise ValueError(f"burst_bytes {burst_bytes} needs >= 1 and a share below 1")
        if periodic and (burst_bytes is None or share <= 0.0):
            raise ValueError("periodic needs burst_bytes and a share above 0")
        self.burst = burst_bytes
        # Periodic: byte i is hit when it is among the last `spell` of its `spacing`.
        self._spell = round(burst_bytes) if periodic and burst_bytes else 0
        self._spacing = round(self._spell / share) if self._spell else 0
        self._index = 0
        # Into a spell after a good byte, out of it after a bad one: the spells' mean length
        # is burst_bytes and the share of bytes in them is loss + bit_error.
        self._leave = 1.0 / burst_bytes if burst_bytes else 1.0
        self._enter = share * self._leave / (1.0 - share) if burst_bytes else 0.0
        self._bad = False

    @property
    def active(self) -> bool:
        return bool(self.loss or self.bit_error)

    def garble(self, data: bytes) -> tuple[bytes, int, int]:
        """``data`` as it arrives, and how many of its bytes were lost and flipped."""
        out, lost, flipped = bytearray(), 0, 0
        rng, share = self.rng, self.loss + self.bit_error
        for byte in data:
            if self.burst is None:
                r = rng.random()
                hit = r < share
            elif self._spacing:
                hit = self._index % self._spacing >= self._spacing - self._spell
                self._index += 1
                r = rng.random() * share if hit else share
            else:
                self._bad = rng.random() >= self._leave if self._bad else rng.random() < self._enter
                hit, r = self._bad, rng.random() * share
            if hit and r < self.loss:
                lost += 1
                continue
            if hit:
                byte ^= 1 << rng.randrange(8)
                flipped += 1
            out.append(byte)
        return bytes(out), lost, flipped


class PacedRelay:
    """See the module docstring. Use as a context manager; :meth:`stats` tells what crossed."""

    def __init__(
        self,
        folder: Path,
        baud: int,
        loss: float = 0.0,
        bit_error: float = 0.0,
        buffer_bytes: int = 4096,
        seed: int = 0,
        burst_bytes: float | None = None,
        air_rate: float | None = None,
        periodic: bool = False,
    ) -> None:
        self.folder = folder
        self.rate = baud / 10.0 if air_rate is None else min(baud / 10.0, air_rate)
        self.rng = random.Random(seed)
        self.errors = {
            key: ByteErrors(loss, bit_error, self.rng, burst_bytes, periodic)
            for key in ("a->b", "b->a")
        }
        self.a_path, self.b_path = folder / "ttyA", folder / "ttyB"
        self.dirs = {"a->b": _Direction(buffer_bytes), "b->a": _Direction(buffer_bytes)}
        self._lock = threading.Lock()
        self._ptys: tuple[_Pty, _Pty] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.plug()

    def __enter__(self) -> PacedRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.unplug()

    def plug(self) -> None:
        with self._lock:
            if self._ptys is None:
                self._ptys = (_Pty(self.a_path), _Pty(self.b_path))

    def unplug(self) -> None:
        """Both ends vanish (the device node too); bytes in flight are lost."""
        with self._lock:
            if self._ptys is not None:
                for p in self._ptys:
                    p.close()
                self._ptys = None
                for d in self.dirs.values():
                    d.lost += d.queued
                    d.queue.clear()
                    d.queued = 0

    def inject(self, direction: str, data: bytes) -> None:
        """Bytes that join one direction's queue as if a third party had sent them."""
        with self._lock:
            self.dirs[direction].put(data)

    def device(self, side: str) -> str:
        """The pseudo-terminal behind ``a_path`` or ``b_path`` (``"a"``/``"b"``), for a program
        that wants the device itself (ArduPilot SITL's ``--serial0 uart:DEVICE:BAUD``)."""
        assert self._ptys is not None, "unplugged"
        return self._ptys[0 if side == "a" else 1].slave_name

    def stats(self) -> dict[str, dict[str, int]]:
        with self._lock:
            keys = ("carried", "lost", "corrupted", "overflowed", "max_queued")
            return {k: {key: getattr(d, key) for key in keys} for k, d in self.dirs.items()}

    def _garble(self, data: bytes, key: str) -> bytes:
        errors, d = self.errors[key], self.dirs[key]
        if not errors.active:
            return data
        out, lost, flipped = errors.garble(data)
        d.lost += lost
        d.corrupted += flipped
        return out

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                ptys = self._ptys
            if ptys is None:
                time.sleep(0.005)
                last = time.monotonic()
                continue
            try:
                select.select([ptys[0].master, ptys[1].master], [], [], 0.001)
            except (OSError, ValueError):
                continue  # unplugged meanwhile
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                if self._ptys is not ptys:
                    continue
                waiting = {key: d.queued for key, d in self.dirs.items()}  # before this read
                for src, dst, key in ((ptys[0], ptys[1], "a->b"), (ptys[1], ptys[0], "b->a")):
                    d = self.dirs[key]
                    try:
                        d.put(os.read(src.master, 65536))
                    except OSError as exc:  # EAGAIN: nothing; EIO: no opener on the slave yet
                        if exc.errno not in (errno.EAGAIN, errno.EIO):
                            raise
                    # The line carries rate bytes/s, never a burst of more than 2 ms of them
                    # after an idle spell; after this thread was starved, the bytes that were
                    # waiting then went out meanwhile, as a UART goes on sending whatever the
                    # CPU does (so the rig's own stalls do not shrink the line).
                    cap = max(0.002 * self.rate + 1.0, min(dt * self.rate, waiting[key]))
                    d.credit = min(d.credit + dt * self.rate, cap)
                    n = int(d.credit)
                    if n <= 0 or not d.queue:
                        continue
                    chunk = d.take(n)
                    d.credit -= len(chunk)
                    out = self._garble(chunk, key)
                    try:
                        written = os.write(dst.master, out) if out else 0
                    except OSError:
                        written = 0  # the other end's input is full or not open: lost
                    d.carried += written
                    d.lost += len(out) - written


class ForwardingRouter:
    """A router that owns the serial port and forwards, as MAVProxy with ``--streamrate=-1``
    (or mavlink-router) does: the frames read from the line go to a UDP client, one frame a
    datagram (routers parse the stream; a frame split across datagrams would be lost), every
    datagram from it goes down the line; it asks the vehicle for nothing itself. ``client`` is
    the UDP address the first datagrams go to (a daemon on ``udpin``)."""

    def __init__(self, device: Path, baud: int, client: tuple[str, int]) -> None:
        import serial

        self.port = serial.Serial(str(device), baud, timeout=0)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.client = client
        self.carried = {"up": 0, "down": 0}
        self._stream = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> ForwardingRouter:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.port.close()
        self.sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.port.fileno(), self.sock], [], [], 0.01)
            if self.port.fileno() in ready:
                self._stream += self.port.read(4096)
                res = framing.scan(self._stream, final=False)
                del self._stream[: res.used]
                for frame in res.frames:
                    self.sock.sendto(frame.data, self.client)
                    self.carried["down"] += len(frame.data)
            if self.sock in ready:
                try:
                    data, addr = self.sock.recvfrom(4096)
                except (BlockingIOError, InterruptedError):
                    continue
                self.client = addr
                self.port.write(data)
                self.carried["up"] += len(data)

"""The bridge's flight log, written so that a kill, a full disk or a bad folder costs only logs.

* Rows go into a preallocated ``LogRecorder`` (nothing allocated per
  step) and, every ``chunk_period`` seconds, the rows since the last chunk are written to
  ``bridge.chunks/NNNNN.npz`` by :class:`rtalloc.sim.chunks.ChunkWriter` (under a temporary
  name, then renamed: every chunk on disk is complete), one step per tick
  (:meth:`FlightLog.tick`: create the file, one field, close, rename; about 0.1 ms each), so no
  tick of the flight loop writes a whole chunk (a few milliseconds). After a SIGKILL,
  :func:`read_flight_log` joins the chunks.
* With a log folder the buffer is a rolling one of at most :data:`ROLLING_ROWS` rows: once a
  chunk is on disk its rows are forgotten, so resident memory does not grow with the flight
  (service mode may fly for hours). A chunk that cannot be written keeps its rows in memory
  until the buffer is full; then rows are dropped and counted (``dropped_rows``).
* At the end, ``bridge.npz`` holds every row (the same arrays as ``rtalloc simulate``), joined
  from the chunks; once it is on disk the chunks are removed (they hold the same rows).
* One folder, one flight: chunks left by an earlier flight that never finished (a kill, a
  crash: ``bridge.npz`` was not written) are moved aside with its ``bridge.json`` into
  ``bridge.chunks.N`` (N = 1, 2, ...; :attr:`FlightLog.set_aside`), never joined into the new
  flight's log nor overwritten by it.
* ``bridge.json`` (the outcome, counters and events) is rewritten atomically whenever the
  daemon's stage changes, so after a kill it says how far the flight got.
* Any ``OSError`` (ENOSPC, EFBIG under ``RLIMIT_FSIZE``, a read-only folder) is counted in
  ``FlightLog.errors``, warned about once, and never raised: logging degrades, the flight
  goes on.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from rtalloc.sim.chunks import ChunkWriter, load_joined
from rtalloc.sim.outputs import save_log
from rtalloc.sim.simulation import LogRecorder, SimulationLog

log = logging.getLogger(__name__)

CHUNK_DIR = "bridge.chunks"
#: Rows the rolling buffer holds (a minute at 1 kHz, 20 minutes at 50 Hz): at least a few chunks
#: that could not be written.
ROLLING_ROWS = 60_000


class FlightLog:
    """Log files of one flight in ``log_dir`` (None: keep rows in memory only)."""

    def __init__(self, log_dir: Path | None, chunk_period: float = 1.0) -> None:
        self.dir = log_dir
        self.recorder: LogRecorder | None = None
        self.chunk_period = chunk_period
        self.errors = 0
        self._written = 0  # rows of the buffer already in chunks
        self.dropped_rows = 0
        self._next_chunk_time = chunk_period
        self._warned = False
        self._chunk_end: int | None = None  # the buffer's end of the chunk being written
        #: Where an unfinished earlier flight's chunks were moved (None: there were none).
        self.set_aside: Path | None = None
        self._writer = None
        if log_dir is not None:
            self.set_aside = self._set_aside_earlier(log_dir)
            self._writer = ChunkWriter(log_dir / CHUNK_DIR, self._failed)

    def _set_aside_earlier(self, log_dir: Path) -> Path | None:
        """Move an unfinished earlier flight's chunks (and its ``bridge.json``) out of the way."""
        chunks = log_dir / CHUNK_DIR
        if not chunks.is_dir() or not any(chunks.iterdir()):
            return None
        k = 1
        while (log_dir / f"{CHUNK_DIR}.{k}").exists():
            k += 1
        aside = log_dir / f"{CHUNK_DIR}.{k}"
        try:
            chunks.rename(aside)
            summary = log_dir / "bridge.json"
            if summary.exists():
                summary.rename(aside / "bridge.json")
        except OSError as exc:
            self._failed(exc)
            return None
        return aside

    def allocate(self, capacity: int) -> LogRecorder:
        """The row buffer for a flight of up to ``capacity`` samples (allocated once; with a
        log folder at most :data:`ROLLING_ROWS`, rolled over as chunks are written)."""
        if self.dir is not None:
            capacity = min(capacity, ROLLING_ROWS)
        self.recorder = LogRecorder(capacity)
        return self.recorder

    def full(self) -> bool:
        """The buffer is full: the next row would be dropped (counted)."""
        rec = self.recorder
        return rec is not None and rec.n >= rec.capacity

    def _try(self, action: Any) -> bool:
        try:
            action()
            return True
        except OSError as exc:
            self._failed(exc)
            return False

    def _failed(self, exc: Exception) -> None:
        self.errors += 1
        if not self._warned:
            log.warning("flight log degraded (%s); the flight continues", exc)
            self._warned = True

    def tick(self, t: float) -> None:
        """Once per tick of the flight loop (``t``: flight time): one step of the chunk being
        written, or, when ``chunk_period`` has passed and none is, the start of the chunk of
        the rows since the last one."""
        writer = self._writer
        if writer is None or self.recorder is None:
            return
        if self._chunk_end is not None:
            self._step_chunk(writer)
        elif t >= self._next_chunk_time:
            self._next_chunk_time = t + self.chunk_period
            self._begin_chunk(writer)

    def _begin_chunk(self, writer: ChunkWriter) -> None:
        rec = self.recorder
        assert rec is not None
        n = rec.n
        if n <= self._written:
            return
        # Views: rows before the buffer's end are not written again until the chunk is done
        # (the buffer rolls over only then, in _chunk_done).
        writer.begin({k: v[self._written : n] for k, v in rec.arrays.items()})
        self._chunk_end = n

    def _step_chunk(self, writer: ChunkWriter) -> None:
        if writer.step():
            self._chunk_done()
        elif not writer.busy:  # abandoned (an OSError, counted): its rows stay in the buffer
            self._chunk_end = None

    def _chunk_done(self) -> None:
        """The chunk is on disk: its rows are forgotten; past half the buffer, the rows logged
        since the chunk began move to its start (the buffer rolls over)."""
        rec, end = self.recorder, self._chunk_end
        assert rec is not None and end is not None
        self._written, self._chunk_end = end, None
        if end >= rec.capacity // 2:
            later = rec.n - end
            for v in rec.arrays.values():
                v[:later] = v[end : rec.n]
            rec.n, self._written = later, 0

    def write_chunk(self) -> None:
        """The chunk in progress completed, then the rows since, whole, now; if they cannot be
        written they stay in the buffer for the next chunk."""
        writer = self._writer
        if writer is None or self.recorder is None:
            return
        while self._chunk_end is not None:
            self._step_chunk(writer)
        self._begin_chunk(writer)
        while self._chunk_end is not None:
            self._step_chunk(writer)

    def finish(self, summary: dict[str, Any]) -> SimulationLog | None:
        """The last chunk, ``bridge.npz`` and ``bridge.json``; returns the whole log (joined
        from the chunks once, for whoever needs it next: the metrics)."""
        d, rec = self.dir, self.recorder
        whole = None
        if rec is not None:
            self.write_chunk()
            whole = self.whole_log()
        if d is None:
            return whole
        if whole is not None and self._try(lambda: save_log(whole, d / "bridge.npz")):
            self._try(lambda: shutil.rmtree(d / CHUNK_DIR))  # the same rows, now in bridge.npz
        self.write_summary(summary)
        return whole

    def whole_log(self) -> SimulationLog | None:
        """Every row of the flight: the chunks on disk and the buffer's unwritten rows."""
        rec = self.recorder
        if rec is None:
            return None
        if self._writer is None or self._writer.chunks == 0:
            return rec.log("bridge")
        tail = {k: v[self._written : rec.n] for k, v in rec.arrays.items()}
        try:
            return SimulationLog(load_joined(self._writer.folder, tail), "bridge")
        except (OSError, ValueError) as exc:  # a chunk lost on disk: what the buffer still has
            self._failed(exc)
            return rec.log("bridge")

    def write_summary(self, summary: dict[str, Any]) -> None:
        if self.dir is None:
            return
        path = self.dir / "bridge.json"
        tmp = path.with_suffix(".json.tmp")

        def write() -> None:
            tmp.write_text(json.dumps(summary, indent=2, default=str) + "\n")
            os.replace(tmp, path)

        self._try(write)


def read_flight_log(log_dir: str | Path) -> dict[str, np.ndarray]:
    """The flight's arrays: ``bridge.npz`` if the daemon finished, else the chunks joined
    (``log_dir`` may also be a chunk folder itself, such as one set aside)."""
    d = Path(log_dir)
    whole = d / "bridge.npz"
    if whole.exists():
        with np.load(whole) as z:
            return {k: z[k] for k in z.files}
    joined = load_joined(d / CHUNK_DIR) or load_joined(d)
    if not joined:
        raise FileNotFoundError(f"no flight log in {d}")
    return joined

"""The daemon's flight log over long flights: a rolling buffer whose rows are forgotten once
their chunk is on disk (memory does not grow with the flight), every row in bridge.npz at the
end, and rows counted, not silently lost, when chunks cannot be written. Python only."""

from __future__ import annotations

import numpy as np

from firmware_bridge.flightlog import ROLLING_ROWS, FlightLog, read_flight_log
from rtalloc import AllocationBounds, QuadParams, SQPAllocator
from rtalloc.sim import chunks

RESULT = SQPAllocator(QuadParams(), AllocationBounds.paper()).allocate(
    [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, QuadParams().hover_thrust]
)
STATE = (0.0,) * 12
REF = (0.0,) * 9


def _fly(log: FlightLog, rows: int, chunk_every: int) -> None:
    rec = log.allocate(10**9)  # "an hour and more": the buffer stays bounded
    for k in range(rows):
        if log.full():
            log.dropped_rows += 1
        rec.record_values(k * 0.02, STATE, REF, (0.0, 0.0, 0.0), RESULT, (6.0, 0.0, 0.0, 0.0))
        if k % chunk_every == chunk_every - 1:
            log.write_chunk()


def test_a_long_flight_rolls_over_and_keeps_every_row(tmp_path) -> None:
    log = FlightLog(tmp_path)
    _fly(log, 2 * ROLLING_ROWS + 1234, chunk_every=500)
    assert log.recorder is not None and log.recorder.capacity == ROLLING_ROWS
    assert log.recorder.n < ROLLING_ROWS and log.dropped_rows == 0
    log.finish({"outcome": "done"})
    whole = read_flight_log(tmp_path)
    assert whole["t"].size == 2 * ROLLING_ROWS + 1234
    assert np.all(np.diff(whole["t"]) > 0)  # every row once, in order
    assert log.errors == 0


def test_chunks_that_cannot_be_written_cost_counted_rows_never_a_crash(tmp_path, monkeypatch):
    log = FlightLog(tmp_path)

    def full_disk(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(chunks.zipfile, "ZipFile", full_disk)  # every chunk file fails
    _fly(log, ROLLING_ROWS + 100, chunk_every=500)
    assert log.dropped_rows == 100 and log.errors > 0
    assert log.recorder is not None and log.recorder.n == ROLLING_ROWS

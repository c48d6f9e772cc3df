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


def _fly_ticks(log: FlightLog, rows: int, period: float = 0.02) -> None:
    """As the daemon's loop does: a row, then the log's tick, every period."""
    rec = log.allocate(rows + 10)
    for k in range(rows):
        rec.record_values(k * period, STATE, REF, (0.0, 0.0, 0.0), RESULT, (6.0, 0.0, 0.0, 0.0))
        log.tick(k * period)


def test_chunks_are_written_a_step_per_tick_and_join_to_every_row(tmp_path, monkeypatch):
    log = FlightLog(tmp_path, chunk_period=1.0)
    steps = [0]
    real_step = chunks.ChunkWriter.step

    def counted(self):
        steps[0] += 1
        return real_step(self)

    monkeypatch.setattr(chunks.ChunkWriter, "step", counted)
    rec = log.allocate(600)
    per_tick = []
    for k in range(50 * 10 + 7):  # 10 s at 50 Hz
        rec.record_values(k * 0.02, STATE, REF, (0.0, 0.0, 0.0), RESULT, (6.0, 0.0, 0.0, 0.0))
        before = steps[0]
        log.tick(k * 0.02)
        per_tick.append(steps[0] - before)
    writer = log._writer
    assert writer is not None and writer.chunks >= 8
    assert max(per_tick) == 1  # a chunk is ~22 steps (open, 19 fields, close, rename), a tick one
    on_disk = chunks.load_joined(writer.folder)
    assert np.all(np.diff(on_disk["t"]) > 0)
    log.finish({"outcome": "done"})
    whole = read_flight_log(tmp_path)
    assert whole["t"].size == 507 and np.allclose(whole["t"], np.arange(507) * 0.02)
    assert not (tmp_path / "bridge.chunks").exists()  # in bridge.npz now


def test_rows_logged_while_a_chunk_is_written_survive_the_roll_over(tmp_path):
    log = FlightLog(tmp_path, chunk_period=0.5)
    rec = log.allocate(10**9)
    n = ROLLING_ROWS + 3000
    for k in range(n):
        if log.full():
            log.dropped_rows += 1
        rec.record_values(k * 0.001, STATE, REF, (0.0, 0.0, 0.0), RESULT, (6.0, 0.0, 0.0, 0.0))
        log.tick(k * 0.001)
    assert log.dropped_rows == 0 and rec.n < ROLLING_ROWS
    log.finish({"outcome": "done"})
    t = read_flight_log(tmp_path)["t"]
    assert t.size == n and np.allclose(t, np.arange(n) * 0.001)


def test_an_unfinished_earlier_flight_is_set_aside_not_joined(tmp_path):
    """A flight killed in the air leaves chunks and no bridge.npz; the next flight in the same
    folder must hold its own rows only, and the killed one stays readable."""
    crashed = FlightLog(tmp_path, chunk_period=1.0)
    _fly_ticks(crashed, 50 * 6)  # 6 s, then a "SIGKILL": finish never runs
    crashed.write_summary({"outcome": "not started", "stage": "flying"})
    assert crashed._writer is not None and crashed._writer.chunks >= 4
    second = FlightLog(tmp_path, chunk_period=1.0)
    assert second.set_aside == tmp_path / "bridge.chunks.1"
    _fly_ticks(second, 50 * 2)
    second.finish({"outcome": "trajectory done"})
    assert read_flight_log(tmp_path)["t"].size == 100
    earlier = read_flight_log(second.set_aside)
    assert 200 <= earlier["t"].size <= 300 and np.all(np.diff(earlier["t"]) > 0)
    assert (second.set_aside / "bridge.json").exists()
    third = FlightLog(tmp_path)  # a finished flight leaves nothing to set aside
    assert third.set_aside is None


def test_chunks_join_in_the_order_written_past_99999(tmp_path):
    folder = tmp_path / "c"
    w = chunks.ChunkWriter(folder)
    w.chunks = 99_998
    for k in range(4):
        assert w.write({"t": np.array([float(k)])})
    names = sorted(p.name for p in folder.glob("*.npz"))
    assert "100000.npz" in names and names[0] == "100000.npz"  # as text, it sorts first
    assert chunks.load_joined(folder)["t"].tolist() == [0.0, 1.0, 2.0, 3.0]

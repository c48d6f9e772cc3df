"""The chunked flight log (rtalloc.sim.chunks): chunks written a field at a time appear whole
or not at all, read back bit for bit, and a disk that fails costs counted rows, never an
exception. Python only (no engine)."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from rtalloc.sim.chunks import ChunkWriter, load_chunks, load_joined
from rtalloc.sim.simulation import LogRecorder


def _rows(n: int, seed: int) -> dict[str, np.ndarray]:
    """A recorder's arrays with n rows of random values (the log's real fields and dtypes)."""
    rng = np.random.default_rng(seed)
    rec = LogRecorder(n)
    out = {}
    for name, a in rec.arrays.items():
        if a.dtype == bool:
            out[name] = rng.random(a.shape) < 0.5
        elif a.dtype.kind == "U":
            out[name] = rng.choice(["converged", "deadline", "fallback"], a.shape)
        else:
            out[name] = rng.normal(size=a.shape)
    return out


def test_a_chunk_written_one_field_per_step_appears_whole_and_reads_back_bit_for_bit(
    tmp_path: Path,
) -> None:
    w = ChunkWriter(tmp_path / "c")
    rows = _rows(500, 1)
    w.begin(rows)
    steps = 0
    while w.busy:
        assert load_chunks(w.folder) == []  # nothing on disk until the chunk is complete
        steps += 1
        done = w.step()
        assert done == (not w.busy)
    assert steps == len(rows) + 3  # the file, one field per step, its close, its rename
    (back,) = load_chunks(w.folder)
    assert back.keys() == rows.keys()
    for name, a in rows.items():
        np.testing.assert_array_equal(back[name], a, err_msg=name)
        assert back[name].dtype == a.dtype
    assert w.chunks == 1 and w.errors == 0 and w.lost_rows == 0


def test_chunks_join_in_order_and_a_new_chunk_finishes_the_one_in_progress(tmp_path: Path) -> None:
    w = ChunkWriter(tmp_path / "c")
    parts = [_rows(n, seed) for seed, n in enumerate((7, 300, 1))]
    w.begin(parts[0])
    w.step()  # one field only
    w.begin(parts[1])  # the first is completed before the second starts
    assert w.chunks == 1
    assert w.write(parts[2]) and w.chunks == 3
    tail = _rows(5, 9)
    whole = load_joined(w.folder, tail)
    for name in tail:
        np.testing.assert_array_equal(
            whole[name], np.concatenate([p[name] for p in (*parts, tail)]), err_msg=name
        )
    w.begin({name: a[:0] for name, a in tail.items()})  # no rows: no chunk
    assert not w.busy and w.chunks == 3


def test_a_failing_disk_costs_counted_rows_and_one_warning_never_an_exception(
    tmp_path: Path, monkeypatch, caplog
) -> None:
    w = ChunkWriter(tmp_path / "c")
    real_replace = os.replace

    def full_disk(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with caplog.at_level(logging.WARNING):
        for seed in range(3):
            w.begin(_rows(100, seed))
            w.finish()
    assert w.chunks == 0 and w.errors == 3 and w.lost_rows == 300
    assert sum("flight log degraded" in r.message for r in caplog.records) == 1
    monkeypatch.setattr(os, "replace", real_replace)
    assert w.write(_rows(10, 5)) and w.chunks == 1  # the disk is back: chunks again
    assert len(load_chunks(w.folder)) == 1 and w.lost_rows == 300


def test_an_unwritable_folder_is_an_error_like_any_other(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    seen: list[Exception] = []
    w = ChunkWriter(blocker / "c", on_error=seen.append)
    assert not w.write(_rows(3, 0))
    assert len(seen) == 2 and all(isinstance(e, OSError) for e in seen)  # mkdir, then the chunk
    assert w.lost_rows == 3 and not w.busy


@pytest.mark.parametrize("n", [1, 64])
def test_the_temporary_file_is_never_read_as_a_chunk(tmp_path: Path, n: int) -> None:
    w = ChunkWriter(tmp_path / "c")
    w.begin(_rows(n, 0))
    w.step()
    assert (w.folder / "chunk.tmp").exists() and load_chunks(w.folder) == []
    w.finish()
    assert not (w.folder / "chunk.tmp").exists() and len(load_chunks(w.folder)) == 1


def test_the_join_holds_the_log_once_not_twice(tmp_path: Path) -> None:
    """Joined into arrays allocated once and filled chunk by chunk: the join's peak is the log
    and one chunk (reading every chunk and concatenating, the old join, peaked at twice the
    log). Counted by tracemalloc, which sees numpy's buffers."""
    import tracemalloc

    w = ChunkWriter(tmp_path / "c")
    parts = [_rows(500, seed) for seed in range(40)]
    for rows in parts:
        assert w.write(rows)
    size = sum(a.nbytes for rows in parts for a in rows.values())
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        whole = load_joined(w.folder)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert sum(a.nbytes for a in whole.values()) == size
    assert peak - before < 1.25 * size, (peak - before) / size
    for name in whole:
        np.testing.assert_array_equal(whole[name], np.concatenate([p[name] for p in parts]))


def test_the_join_of_nothing_and_of_a_tail_alone(tmp_path: Path) -> None:
    folder = tmp_path / "none"
    folder.mkdir()
    assert load_joined(folder) == {}
    tail = _rows(3, 1)
    joined = load_joined(folder, tail)
    assert all(np.array_equal(joined[k], tail[k]) for k in tail)


@pytest.mark.parametrize("defect", ["missing field", "wrong trailing shape", "unequal lengths",
                                    "not a zip", "tail with other fields"])  # fmt: skip
def test_a_chunk_that_does_not_fit_the_log_is_a_clear_error(tmp_path: Path, defect: str) -> None:
    """Never a silently broadcast or misaligned log: a chunk of (3,) vectors where the log has
    (3, 3) matrices would be broadcast into every row by numpy's assignment."""
    w = ChunkWriter(tmp_path / "c")
    assert w.write(_rows(10, 0))
    bad = _rows(10, 1)
    name = next(k for k, a in bad.items() if a.ndim == 2)
    tail = None
    if defect == "missing field":
        del bad[name]
    elif defect == "wrong trailing shape":
        bad[name] = bad[name][:, :1]
    elif defect == "unequal lengths":
        bad[name] = bad[name][:5]
    elif defect == "tail with other fields":
        tail, bad = {"t": np.zeros(2)}, None
    if defect == "not a zip":
        (w.folder / "00001.npz").write_bytes(b"PK\x03\x04 half a chunk")
    elif bad is not None:
        assert w.write(bad)
    with pytest.raises(ValueError, match=r"00001\.npz|tail"):
        load_joined(w.folder, tail)

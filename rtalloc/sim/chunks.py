"""A flight's log written in chunks while it flies, so that memory does not grow with the flight.

A chunk holds the rows logged since the previous one, in ``<folder>/NNNNN.npz`` (the arrays of
:class:`~rtalloc.sim.simulation.SimulationLog`), written under a temporary name and then
renamed: every chunk on disk is complete, and after a kill :func:`load_joined` reads what was
written. Used by ``rtalloc run`` and by the bridge daemon's flight log.

Writing a chunk whole takes a few milliseconds (3.5 ms for 500 rows of the 17 fields on a
2-core EPYC), longer than a tick at 500 Hz; a loop with a short period writes one field per
tick instead (:meth:`ChunkWriter.begin`, then :meth:`ChunkWriter.step` once per tick: create
the file, one field, close, rename), about 0.1 ms each.

Errors: any ``OSError`` (ENOSPC, EFBIG under ``RLIMIT_FSIZE``, a read-only folder) goes to the
writer's ``on_error`` (by default: counted in ``errors`` and warned about once) and is never
raised: the rows of that chunk are lost from disk (counted in ``lost_rows``), the flight goes
on.
"""

from __future__ import annotations

import logging
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

Rows = dict[str, NDArray]


class ChunkWriter:
    """Chunks ``00000.npz``, ``00001.npz``, ... in ``folder``.

    Parameters
    ----------
    folder : Path
        Created if missing (a failure is an error as any other).
    on_error : callable, optional
        Called with each ``OSError`` instead of the default (count and warn once).
    """

    def __init__(self, folder: Path, on_error: Callable[[Exception], None] | None = None) -> None:
        self.folder = folder
        self.chunks = 0  # complete chunks on disk
        self.errors = 0
        self.lost_rows = 0
        self._on_error = on_error or self._count
        self._warned = False
        self._pending: list[tuple[str, NDArray]] = []
        self._rows = 0
        self._stage: str | None = None  # "open", "fields", "rename"; None: idle
        self._zip: zipfile.ZipFile | None = None
        self._tmp = folder / "chunk.tmp"
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._on_error(exc)

    @property
    def busy(self) -> bool:
        """A chunk is being written (its file not yet complete and renamed)."""
        return self._stage is not None

    def begin(self, rows: Rows) -> None:
        """Start the chunk of ``rows`` (arrays of equal length that the writer keeps until the
        chunk is done: give copies, or views nobody writes to meanwhile). A chunk still being
        written is finished first. Nothing touches the disk until :meth:`step`."""
        self.finish()
        n = len(next(iter(rows.values())))
        if n == 0:
            return
        self._pending = list(rows.items())[::-1]
        self._rows = n
        self._stage = "open"

    def step(self) -> bool:
        """One step of the chunk in progress, each about 0.1 ms: create its file, write one
        field, close the file after the last, rename it. True when a chunk was completed by
        this call."""
        stage = self._stage
        if stage is None:
            return False
        try:
            if stage == "open":
                self._zip = zipfile.ZipFile(self._tmp, "w", zipfile.ZIP_STORED, allowZip64=True)
                self._stage = "fields"
            elif stage == "fields":
                assert self._zip is not None
                if self._pending:
                    name, array = self._pending.pop()
                    with self._zip.open(name + ".npy", "w", force_zip64=True) as f:
                        _write_array(f, array)
                else:
                    self._zip.close()
                    self._zip = None
                    self._stage = "rename"
            else:
                os.replace(self._tmp, self.folder / f"{self.chunks:05d}.npz")
                self._stage = None
                self.chunks += 1
                return True
        except OSError as exc:
            self._abandon(exc)
        return False

    def finish(self) -> None:
        """Complete the chunk in progress now."""
        while self._stage is not None:
            self.step()

    def write(self, rows: Rows) -> bool:
        """Write the chunk of ``rows`` now, whole; True if it is on disk."""
        before = self.chunks
        self.begin(rows)
        self.finish()
        return self.chunks > before

    def _abandon(self, exc: OSError) -> None:
        zf, self._zip, self._pending, self._stage = self._zip, None, [], None
        try:
            if zf is not None:
                zf.close()
            self._tmp.unlink(missing_ok=True)
        except OSError:
            pass  # the disk that failed the chunk may fail its clean-up too
        self._lose(exc, self._rows)

    def _lose(self, exc: OSError, rows: int) -> None:
        self.lost_rows += rows
        self._on_error(exc)

    def _count(self, exc: Exception) -> None:
        self.errors += 1
        if not self._warned:
            log.warning("flight log degraded (%s); the flight continues", exc)
            self._warned = True


class ChunkedRows:
    """A flight's rows on their way to disk: every ``rows_per_chunk`` rows a chunk is started
    (:meth:`ChunkWriter.begin` on copies), and each tick writes one field of it.

    ``None`` as the writer keeps every row in memory instead (no output folder)."""

    def __init__(self, writer: ChunkWriter | None, rows_per_chunk: int) -> None:
        self.writer = writer
        self.rows_per_chunk = max(1, rows_per_chunk)

    def tick(self, rows: Callable[[], dict[str, np.ndarray]], pending: int) -> bool:
        """One tick with ``pending`` rows not yet in a chunk; ``rows()`` gives them (copies).
        True when a chunk was started (the caller forgets those rows)."""
        writer = self.writer
        if writer is None:
            return False
        if pending >= self.rows_per_chunk:
            writer.begin(rows())
            return True
        writer.step()
        return False

    def whole(self, tail: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every row: the chunks on disk, then ``tail`` (the rows not yet in one)."""
        if self.writer is None:
            return tail
        self.writer.finish()
        return load_joined(self.writer.folder, tail)


def _write_array(f: IO[bytes], array: NDArray) -> None:
    np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


def chunk_paths(folder: Path) -> list[Path]:
    """The chunks of ``folder`` in the order they were written: by number, not by name
    (``100000.npz``, 28 hours at one a second, comes after ``99999.npz``)."""
    paths = [p for p in folder.glob("*.npz") if p.stem.isdigit()]
    return sorted(paths, key=lambda p: int(p.stem))


def load_chunks(folder: Path) -> list[Rows]:
    """The complete chunks of ``folder``, in order, each read whole and its file closed."""
    out = []
    for path in chunk_paths(folder):
        with np.load(path) as z:
            out.append({k: z[k] for k in z.files})
    return out


def load_joined(folder: Path, tail: Rows | None = None) -> Rows:
    """The rows of ``folder``'s complete chunks in order, then ``tail``'s, one array per field.

    Each field is allocated once at its whole length (from the chunks' ``.npy`` headers) and
    filled a chunk at a time, so joining needs the log and one chunk in memory; reading every
    chunk and then concatenating held the log twice. Dtypes combine as in
    :func:`numpy.concatenate`. No chunk and no tail: ``{}``.

    Raises
    ------
    ValueError
        A chunk that is not an ``.npz`` of equal-length arrays with the first chunk's fields.
    """
    paths = chunk_paths(folder)
    layouts = [_chunk_layout(path) for path in paths]
    if tail is not None:
        layouts.append({k: (v.shape, v.dtype) for k, v in tail.items()})
    if not layouts:
        return {}
    fields = list(layouts[0])  # in the first chunk's order
    where = [*paths, "tail"][: len(layouts)]
    lengths = [_rows_of(layout, layouts[0], w) for layout, w in zip(layouts, where, strict=True)]
    out: Rows = {}
    for k in fields:
        shape = layouts[0][k][0]
        dtype = np.result_type(*(layout[k][1] for layout in layouts))
        out[k] = np.empty((sum(lengths), *shape[1:]), dtype)
    start = 0
    for path, n in zip(paths, lengths[: len(paths)], strict=True):
        with np.load(path) as z:
            for k in fields:
                out[k][start : start + n] = z[k]  # one field of one chunk in memory at a time
        start += n
    if tail is not None:
        for k in fields:
            out[k][start:] = tail[k]
    return out


Layout = dict[str, tuple[tuple[int, ...], np.dtype]]


def _chunk_layout(path: Path) -> Layout:
    """Each field's shape and dtype, from its ``.npy`` header (no data read)."""
    fmt = np.lib.format
    layout: Layout = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for name in zf.namelist():
                with zf.open(name) as f:
                    version = fmt.read_magic(f)
                    read = (
                        fmt.read_array_header_1_0
                        if version == (1, 0)
                        else fmt.read_array_header_2_0
                    )
                    shape, _, dtype = read(f)
                layout[name.removesuffix(".npy")] = (shape, dtype)
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{path}: not a complete chunk ({exc})") from None
    return layout


def _rows_of(layout: Layout, first: Layout, where: object) -> int:
    """The rows of a chunk with ``first``'s fields, each of the same length and of ``first``'s
    trailing shape (numpy would broadcast a mismatch silently)."""
    if sorted(layout) != sorted(first):
        raise ValueError(f"{where}: fields {sorted(layout)} differ from {sorted(first)}")
    shapes = [layout[k][0] for k in first]
    if any(not s or s[1:] != first[k][0][1:] for s, k in zip(shapes, first, strict=True)):
        raise ValueError(f"{where}: a field's shape differs from the first chunk's")
    if len({s[0] for s in shapes}) != 1:
        raise ValueError(f"{where}: fields of unequal lengths")
    return shapes[0][0]

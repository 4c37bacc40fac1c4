"""Per-cycle telemetry to a Parquet file, with bounded memory and no disk I/O on the reply path.

Rows go into a preallocated numpy chunk; a full chunk is handed to a writer thread and the next
one is taken from a fixed pool. If the disk falls so far behind that the pool is empty, rows are
dropped and counted, never queued without bound. The writer turns each chunk into one Parquet
row group: one vectorised Arrow call per column, then zstd and the write in Arrow's C++ with
the GIL released (``benchmarks/bench_recorder.py`` measures what it costs a thread beside it).
The file format and its reader are ``rsi_controller.recording``.

The writer thread closes the file (its footer written, the file flushed to the disk with fsync,
the part readable on its own) after ``part_row_groups`` row groups or ``part_s`` seconds since
the part's first row group, whichever comes first, also while no chunk comes; the next chunk
opens the next part. Two reasons:

* memory: a Parquet writer keeps the metadata of every row group it wrote until it closes
  (~44 kB per 1000-row group here) and needs about as much again to write the footer, so a
  single file grew the service by ~26 MB an hour; a part's worth is the most it holds;
* a kill (SIGKILL, the watchdog, power loss) loses the open part, whose footer is never written,
  and the rows not yet handed to the writer: the rows of at most ``part_s`` plus the time one
  chunk takes to fill (more only if the disk had fallen behind by whole chunks, up to the pool).

The defaults, 30 s and 50 groups: 5 or 6 row groups per part with both links on a 12 ms cycle
(6 s per 1000-row chunk), 15 on 4 ms; the group bound is for chunks so small that time alone
would let a part hold many. 30 s so that the first part, and with it the most the writer holds,
is closed within the service's first minute of streaming (``benchmarks/soak.py`` counts growth
from then on, ``benchmarks/bench_service_memory.py`` measures it).

A recording never replaces an earlier one: every part is created exclusively, and a name whose
first file or any part file exists is refused (FileExistsError; ``runtime.open_recording`` then
picks a free name beside it).
"""

from __future__ import annotations

import os
import queue
import threading
import time
import uuid
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from rsi_controller.recording import (
    FORMAT,
    LINKS,
    ROW,
    SUFFIX,
    free_name,
    part_path,
    read_recording,
    recording_parts,
    schema,
    to_table,
)

#: Row groups per part file, at most (see the module's docstring).
PART_ROW_GROUPS = 50
#: Seconds from a part's first row group to its close, at most (see the module's docstring).
PART_S = 30.0


class Recorder:
    def __init__(
        self,
        path: Path,
        chunk_rows: int = 1000,
        pool: int = 4,
        meta: dict[str, Any] | None = None,
        part_row_groups: int = PART_ROW_GROUPS,
        part_s: float = PART_S,
    ) -> None:
        import pyarrow as pa

        if part_row_groups < 1:
            raise ValueError(f"part_row_groups must be at least 1, not {part_row_groups}")
        if not part_s > 0:
            raise ValueError(f"part_s must be above 0, not {part_s}")
        self._arrow_error = pa.ArrowException
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        stray = recording_parts(self.path)[1:]
        if stray:  # parts of an earlier recording of this name, whose first file may be gone
            raise FileExistsError(f"{stray[0]}: a part of an earlier recording of this name")
        # The id tells this recording's parts from any other file that happens to bear a part name.
        self.schema = schema({**(meta or {}), "recording": uuid.uuid4().hex})
        self.part_row_groups = part_row_groups
        self.part_s = part_s
        #: Every file of this recording so far, in order (``path`` first).
        self.parts: list[Path] = []
        self._file: BinaryIO | None = None
        self._writer: Any = None
        self._groups_open = 0
        self._part_due = float("inf")  # monotonic time at which the open part is closed
        #: The most row groups one open writer held (what it keeps in memory is proportional).
        self.most_row_groups_open = 0
        # "x": an earlier recording is never overwritten (FileExistsError; see open_recording).
        self._open_part(exclusive_name=True)
        self._free: queue.Queue[np.ndarray] = queue.Queue()
        for _ in range(pool):
            self._free.put(np.zeros(chunk_rows, dtype=ROW))
        self._full: queue.Queue[tuple[np.ndarray, int] | None] = queue.Queue()
        self._chunk: np.ndarray | None = self._free.get()
        self._n = 0
        self.rows = 0
        self.dropped = 0
        self.write_errors = 0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def row(self) -> np.void | None:
        """The next row to fill (zeroed fields are not reset: fill every field you care about)."""
        if self._chunk is None:
            try:
                self._chunk = self._free.get_nowait()
                self._n = 0
            except queue.Empty:
                self.dropped += 1
                return None
        r = self._chunk[self._n]
        self._n += 1
        self.rows += 1
        if self._n == self._chunk.size:
            self._full.put((self._chunk, self._n))
            self._chunk = None
        return r  # type: ignore[no-any-return]

    def _open_part(self, exclusive_name: bool = False) -> None:
        import pyarrow.parquet as pq

        index = len(self.parts)
        while True:
            path = part_path(self.path, index)
            try:
                fh = path.open("xb")
                break
            except FileExistsError:
                if exclusive_name:
                    raise
                # Not ours (our parts' names are never reused): leave it, take the next number.
                index += 1
        try:
            self._writer = pq.ParquetWriter(fh, self.schema, compression="zstd")
        except BaseException:
            fh.close()
            raise
        self._file = fh
        self.parts.append(path)
        self._groups_open = 0

    def _close_part(self) -> None:
        writer, fh = self._writer, self._file
        self._writer = self._file = None
        self._part_due = float("inf")
        if writer is None or fh is None:
            return
        try:
            writer.close()  # the footer: from here the part is readable on its own
            fh.flush()
            os.fsync(fh.fileno())  # and it stays so after a power loss, with its name:
            directory = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(directory)
            finally:
                os.close(directory)
        finally:
            fh.close()

    def _write(self, rows: np.ndarray) -> None:
        if self._writer is None:
            self._open_part()
        self._writer.write_table(to_table(rows, self.schema))
        if self._groups_open == 0:
            self._part_due = time.monotonic() + self.part_s
        self._groups_open += 1
        self.most_row_groups_open = max(self.most_row_groups_open, self._groups_open)
        if self._groups_open >= self.part_row_groups or time.monotonic() >= self._part_due:
            self._close_part()  # the next part opens with the next chunk, not empty at close

    def _next_chunk(self) -> tuple[np.ndarray, int] | None:
        """The next full chunk (None: closing); an open part that falls due meanwhile is closed."""
        while True:
            wait = self._part_due - time.monotonic()
            if wait == float("inf"):
                return self._full.get()
            try:
                return self._full.get(timeout=max(wait, 0.0))
            except queue.Empty:
                try:
                    self._close_part()
                except (OSError, self._arrow_error):
                    self.write_errors += 1

    def _run(self) -> None:
        while True:
            item = self._next_chunk()
            if item is None:
                break
            chunk, n = item
            try:
                self._write(chunk[:n])
            except (OSError, self._arrow_error):
                # A full disk must not stop the service: the rows are lost and counted.
                self.write_errors += 1
                self.dropped += n
            self._free.put(chunk)

    def close(self) -> None:
        if self._chunk is not None and self._n:
            self._full.put((self._chunk, self._n))
            self._chunk = None
        self._full.put(None)
        self._thread.join()
        self._close_part()


__all__ = [
    "FORMAT",
    "LINKS",
    "PART_ROW_GROUPS",
    "ROW",
    "SUFFIX",
    "Recorder",
    "free_name",
    "read_recording",
    "recording_parts",
]

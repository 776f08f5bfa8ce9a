"""A process's columns on disk: an Arrow IPC stream appended while it runs, Parquet at the end.

The stream survives a kill -9 up to its last complete batch (Parquet would not: its footer is
written last), so a killed site loses at most the rows of its last flush interval. Nothing is
kept in memory once written: `finish()` copies the stream into Parquet batch by batch, so a
session of any length takes the memory of one batch.
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from common.traces import rows_to_table

log = logging.getLogger(__name__)

# rows per Parquet row group at the end of a run (a 40-column trace: ~10 MB at a time)
ROW_GROUP_ROWS = 32_768


class ColumnStream:
    """Append columns in batches to `<stem>.arrows`; `finish()` writes `<stem>.parquet`."""

    def __init__(self, stem: Path, schema: pa.Schema) -> None:
        self.stem = stem
        self.schema = schema
        self.rows = 0
        self._sink = pa.OSFile(str(stem.with_suffix(".arrows")), "wb")
        self._writer = ipc.new_stream(self._sink, schema)

    def write_columns(self, columns: Mapping[str, np.ndarray]) -> None:
        """Append one batch (every column, equal lengths) and flush it to disk."""
        batch = pa.record_batch([pa.array(columns[f.name]) for f in self.schema], self.schema)
        if batch.num_rows == 0:
            return
        self._writer.write_batch(batch)
        self._sink.flush()
        self.rows += batch.num_rows

    def discard(self) -> None:
        """Close and delete the stream (the run never started)."""
        self._writer.close()
        self._sink.close()
        self.stem.with_suffix(".arrows").unlink(missing_ok=True)

    def finish(self) -> Path:
        """Close the stream and copy it into Parquet, batch by batch; remove the stream."""
        self._writer.close()
        self._sink.close()
        stream = self.stem.with_suffix(".arrows")
        path = self.stem.with_suffix(".parquet")
        with pq.ParquetWriter(path, self.schema, compression="zstd") as out:
            # whole row groups: one per streamed batch (a few hundred rows) made the writer's
            # metadata alone ~90 MB for a 10-minute trace (and its copy 7x slower)
            pending: list[pa.RecordBatch] = []
            rows = 0
            for batch in _batches(stream):
                pending.append(batch)
                rows += batch.num_rows
                if rows >= ROW_GROUP_ROWS:
                    out.write_table(pa.Table.from_batches(pending, self.schema))
                    pending, rows = [], 0
            if pending:
                out.write_table(pa.Table.from_batches(pending, self.schema))
        stream.unlink(missing_ok=True)
        return path


class TraceFile(ColumnStream):
    """A site's trace: one float64 column per trace column, rows appended as they come."""

    def __init__(self, stem: Path, columns: Sequence[str]) -> None:
        self.columns = tuple(columns)
        super().__init__(stem, pa.schema([(c, pa.float64()) for c in self.columns]))
        # the first conversion costs ~10 ms (lazy initialisation inside pyarrow): pay it
        # here, before the clock starts, not as a stall in the middle of a 1 kHz loop
        rows_to_table([tuple(0.0 for _ in self.columns)], self.columns).to_batches()

    def write(self, rows: Sequence[tuple[float, ...]]) -> None:
        """Append rows (tuples in column order) and flush them to disk."""
        if rows:
            self.write_array(np.asarray(rows, dtype=np.float64))

    def write_array(self, data: np.ndarray) -> None:
        """Append an (n, columns) float64 array of rows."""
        if len(data):
            self.write_columns({c: data[:, i] for i, c in enumerate(self.columns)})


def _batches(stream: Path) -> Iterator[pa.RecordBatch]:
    """The complete batches of a stream, one at a time (a batch cut off by a kill ends it)."""
    with pa.OSFile(str(stream), "rb") as f:
        reader = ipc.open_stream(f)
        while True:
            try:
                yield reader.read_next_batch()
            except StopIteration:
                return


def read_columns(stem: Path) -> pa.Table:
    """What a process wrote under `stem`: the Parquet file, or what a killed process's stream
    holds (up to its last complete batch)."""
    parquet = stem.with_suffix(".parquet")
    if parquet.exists():
        return pq.read_table(parquet)
    stream = stem.with_suffix(".arrows")
    if not stream.exists():
        raise FileNotFoundError(
            errno.ENOENT, f"no {parquet.name} (nor {stream.name}, a killed process's)", str(parquet)
        )
    batches: list[pa.RecordBatch] = []
    schema = None
    try:
        with pa.OSFile(str(stream), "rb") as f:
            reader = ipc.open_stream(f)
            schema = reader.schema
            while True:
                try:
                    batches.append(reader.read_next_batch())
                except StopIteration:
                    break
    except (pa.ArrowInvalid, OSError) as exc:
        # a batch cut off by the kill: keep what was complete
        log.warning(
            "stream %s ends in a partial batch (%s); keeping %d batches", stream, exc, len(batches)
        )
        if schema is None:
            raise
    return pa.Table.from_batches(batches, schema=schema)


# a site's trace is read like any other column stream
read_trace = read_columns

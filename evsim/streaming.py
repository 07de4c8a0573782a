"""A frame written to its run directory in parquet row groups while the run goes on.

`ParquetStream` takes a run's rows as they come (`ParquetStream.write`), keeps fewer than one row
group of them in memory, and writes every full group of `ROWS_PER_GROUP` rows to the part file it
has open. `close_part` makes what it holds a readable part of ``NAME.parts/`` (a checkpoint: the
rows so far survive ``kill -9``); `finish` puts every row into ``NAME.parquet`` (atomically) and
removes the parts. Every group of the final file holds `ROWS_PER_GROUP` rows but the last, however
the run was checkpointed, so the file is the same bytes for the same rows.

`read_frame` reads either form back: the final file, or the closed parts of a run that did not
finish.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["ROWS_PER_GROUP", "ParquetStream", "parts_dir", "read_frame"]

ROWS_PER_GROUP = 1 << 18  # 262,144 rows: 13-15 MB of the ev_slots frame (6-7 columns of 8 bytes)
_OPEN = ".open"  # the suffix of the part file being written (unreadable until closed)


def parts_dir(path: Path) -> Path:
    """Where the stream of ``NAME.parquet`` keeps its parts: ``NAME.parts``."""
    return Path(path).with_suffix(".parts")


def read_frame(path: Path) -> pd.DataFrame:
    """The frame at ``path`` (a parquet file), or, where it is not there, the rows of its stream's
    closed parts (`parts_dir`); an empty frame when there is neither."""
    path = Path(path)
    if path.is_file():
        return pd.read_parquet(path)
    parts = sorted(parts_dir(path).glob("part-*.parquet"))
    if not parts:
        return pd.DataFrame()
    return pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Groups:
    """Rows waiting for a full row group, and the writer of one parquet file they go to."""

    def __init__(self, path: Path, rows_per_group: int):
        self.path, self.rows_per_group = path, rows_per_group
        self.pending: list[pa.Table] = []
        self.pending_rows = 0
        self.writer: pq.ParquetWriter | None = None

    def add(self, table: pa.Table) -> None:
        self.pending.append(table)
        self.pending_rows += table.num_rows
        while self.pending_rows >= self.rows_per_group:
            self._write(self.rows_per_group)

    def _write(self, n: int) -> None:
        table = pa.concat_tables(self.pending)
        rest = table.slice(n)
        self.pending = [rest] if rest.num_rows else []
        self.pending_rows = rest.num_rows
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.path, table.schema, compression="zstd")
        # contiguous columns: the same rows give the same pages however they arrived
        self.writer.write_table(table.slice(0, n).combine_chunks(), row_group_size=self.rows_per_group)

    def close(self) -> bool:
        """Write the rows still waiting (a short last group); whether the file was written."""
        if self.pending_rows:
            self._write(self.pending_rows)
        if self.writer is None:
            return False
        self.writer.close()
        _fsync(self.path)
        return True


class ParquetStream:
    """The rows of one frame, streamed into ``path`` (``NAME.parquet`` in a run directory), in row
    groups of ``rows_per_group`` rows (default `ROWS_PER_GROUP`)."""

    def __init__(self, path: Path, rows_per_group: int | None = None):
        self.path = Path(path)
        self.rows_per_group = int(ROWS_PER_GROUP if rows_per_group is None else rows_per_group)
        if self.rows_per_group < 1:
            raise ValueError(f"rows_per_group={rows_per_group!r} is invalid: a row group holds at least 1 row")
        self.parts = parts_dir(self.path)
        self.rows = 0  # rows written so far
        self._groups: _Groups | None = None
        self._n_parts = 0
        self._schema: pd.DataFrame | None = None  # the frame's columns and dtypes, no rows
        self.finished = False

    def write(self, frame: pd.DataFrame) -> None:
        """Rows at the end of the frame: full row groups go to disk, the rest waits."""
        if self.finished:
            raise RuntimeError(f"the stream of {self.path} is finished")
        if self._schema is None:
            self._schema = frame.iloc[:0]
        if not len(frame):
            return
        if self._groups is None:
            self.parts.mkdir(parents=True, exist_ok=True)
            self._groups = _Groups(self.parts / f"part-{self._n_parts:05d}.parquet{_OPEN}", self.rows_per_group)
        self._groups.add(pa.Table.from_pandas(frame, preserve_index=False))
        self.rows += len(frame)

    def close_part(self) -> None:
        """Every row so far on disk, in closed parts that `read_frame` reads (a checkpoint)."""
        groups, self._groups = self._groups, None
        if groups is not None and groups.close():
            os.replace(groups.path, groups.path.with_suffix(""))
            self._n_parts += 1

    def finish(self) -> Path:
        """Every row in ``path``, in groups of ``rows_per_group`` (the last one shorter); the parts
        removed. Once finished, the stream takes no more rows, and finishing again does nothing."""
        if self.finished:
            return self.path
        self.close_part()
        parts = sorted(self.parts.glob("part-*.parquet"))
        if len(parts) == 1:
            os.replace(parts[0], self.path)
        elif parts:
            self._merge(parts)
        else:  # no row at all: the frame's columns
            tmp = self.path.with_name(f".{self.path.name}.empty{_OPEN}")
            pq.write_table(pa.Table.from_pandas(self._schema if self._schema is not None else pd.DataFrame(),
                                                preserve_index=False), tmp, compression="zstd")
            _fsync(tmp)
            os.replace(tmp, self.path)
        shutil.rmtree(self.parts, ignore_errors=True)
        self.finished = True
        return self.path

    def _merge(self, parts: list[Path]) -> None:
        """The parts' rows into one file, re-cut into full row groups (one group at a time in memory)."""
        merged = _Groups(self.path.with_name(f".{self.path.name}.merge{_OPEN}"), self.rows_per_group)
        try:
            for part in parts:
                file = pq.ParquetFile(part)
                for batch in file.iter_batches(batch_size=self.rows_per_group):
                    merged.add(pa.Table.from_batches([batch], schema=file.schema_arrow))
            merged.close()
            os.replace(merged.path, self.path)
        except BaseException:
            if merged.writer is not None:
                with contextlib.suppress(Exception):
                    merged.writer.close()
            merged.path.unlink(missing_ok=True)
            raise

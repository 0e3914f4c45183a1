"""The sweep's table on disk: Parquet files in the sweep's folder, written as rows arrive.

Rows are buffered for at most ``flush_s`` seconds, then written as a new file
``rows-<session>-<n>.parquet`` (first to a hidden temporary name, then renamed, so a file that
is there is whole). A sweep killed at any moment therefore loses at most its unwritten
buffer, and those runs are simply not stored: the next session runs them. When a session ends
its files are merged into one. Reading takes the union of every file and keeps each run once.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from visplan.atomic import atomic_path

ROW_FILES = "rows-*.parquet"

ARROW_TYPES = {"str": pa.string(), "int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}


def arrow_schema(columns: Sequence[tuple[str, str]]) -> pa.Schema:
    """The Parquet schema of :func:`visplan.sweep.runs.columns`."""
    return pa.schema([(name, ARROW_TYPES[kind]) for name, kind in columns])


def row_files(out_dir: Path) -> list[Path]:
    """The row files of a sweep folder, oldest session first."""
    return sorted(Path(out_dir).glob(ROW_FILES))


def stored_ids(out_dir: Path) -> set[str]:
    """The run ids already stored in ``out_dir``."""
    ids: set[str] = set()
    for path in row_files(out_dir):
        ids.update(pq.read_table(path, columns=["run_id"]).column("run_id").to_pylist())
    return ids


def read_rows(out_dir: Path) -> pa.Table:
    """Every stored row of ``out_dir``, each run once (the first stored), as one table."""
    tables = [pq.read_table(path) for path in row_files(out_dir)]
    if not tables:
        raise FileNotFoundError(f"{out_dir}: no {ROW_FILES} files (run `visplan sweep` first)")
    table = pa.concat_tables(tables, promote_options="default")
    first: dict[str, int] = {}
    for i, run_id in enumerate(table.column("run_id").to_pylist()):
        first.setdefault(run_id, i)
    return table.take(sorted(first.values())) if len(first) < len(table) else table


class RowStore:
    """Rows of one session, appended to ``out_dir`` as they come."""

    def __init__(self, out_dir: Path, columns: Sequence[tuple[str, str]],
                 flush_s: float = 1.0) -> None:
        self.out_dir = Path(out_dir)
        self.schema = arrow_schema(columns)
        self.flush_s = flush_s
        self._buffer: list[dict[str, Any]] = []
        self._flushed_at = time.monotonic()
        self._session = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
        self._count = 0

    def add(self, row: dict[str, Any]) -> None:
        """Buffer a row; write the buffer if it is ``flush_s`` old."""
        self._buffer.append(row)
        if time.monotonic() - self._flushed_at >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as a new file."""
        self._flushed_at = time.monotonic()
        if not self._buffer:
            return
        self._write(pa.Table.from_pylist(self._buffer, schema=self.schema),
                    f"rows-{self._session}-{self._count:05d}.parquet")
        self._count += 1
        self._buffer = []

    def compact(self) -> None:
        """Merge every row file of the folder into one (each run once)."""
        self.flush()
        paths = row_files(self.out_dir)
        if len(paths) < 2:
            return
        self._write(read_rows(self.out_dir), f"rows-{self._session}-all.parquet")
        for path in paths:
            path.unlink()

    def _write(self, table: pa.Table, name: str) -> None:
        with atomic_path(self.out_dir / name) as tmp:
            pq.write_table(table, tmp)

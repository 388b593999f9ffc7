"""The sweep's results on disk: one JSON line per run, appended as each run ends.

Why JSON lines (not Parquet): a line is written and flushed the moment its run ends
(and fsync'd within a second), so a sweep killed at any instant keeps every finished
run and at worst leaves one torn last line, which :func:`open_store` cuts off; it
needs no dependency beyond the standard library, and ``pandas.read_json(path,
lines=True)`` or pyarrow read it directly for analysis. ``--resume`` skips every
run id already on file.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from hil.core import jsonsafe

RESULTS = "runs.jsonl"
FSYNC_S = 1.0


class ResultStore:
    """Append-only rows in ``DIR/runs.jsonl``; ``rows`` holds what is on file."""

    def __init__(self, directory: Path, rows: dict[str, dict[str, Any]]) -> None:
        self.directory = directory
        self.path = directory / RESULTS
        self.rows = rows
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._synced = time.monotonic()

    def append(self, row: dict[str, Any]) -> None:
        """Write one row. Flushed at once, so a killed sweep keeps it (the kernel holds
        it); fsync'd at most every FSYNC_S, so a machine crash loses at most that much
        (an fsync per run costs ~12 ms here, a fifth of a 5 s flight)."""
        self._fh.write(jsonsafe.dumps(row, sort_keys=True, default=str) + "\n")
        self._fh.flush()
        now = time.monotonic()
        if now - self._synced >= FSYNC_S:
            os.fsync(self._fh.fileno())
            self._synced = now
        self.rows[row["run_id"]] = row

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_rows(path: Path) -> tuple[dict[str, dict[str, Any]], int]:
    """(rows by run id, bytes of the file that are whole lines)."""
    rows: dict[str, dict[str, Any]] = {}
    good = 0
    if not path.exists():
        return rows, 0
    with open(path, "rb") as fh:
        for line in fh:
            if not line.endswith(b"\n"):
                break  # torn by a kill mid-write
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                break
            if isinstance(row, dict) and isinstance(row.get("run_id"), str):
                rows[row["run_id"]] = row
            good += len(line)
    return rows, good


def open_store(directory: str | Path, resume: bool) -> ResultStore:
    """The store in ``directory``. Results already there need ``resume`` (a new sweep
    never mixes into an old one's file); a torn last line is cut off."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    path = d / RESULTS
    rows, good = read_rows(path)
    if path.exists() and path.stat().st_size and not resume:
        raise FileExistsError(f"{path} already holds {len(rows)} runs: pass --resume to "
                              f"finish that sweep, or --out another directory")
    if path.exists() and path.stat().st_size != good:
        with open(path, "r+b") as fh:
            fh.truncate(good)
    return ResultStore(d, rows)

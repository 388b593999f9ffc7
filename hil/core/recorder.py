"""Crash-safe per-flight recorder: fixed-width float64 rows → a ``.npy`` that is always loadable.

Why this format: a killed daemon (SIGKILL, OOM, a crash in a driver) must leave a log
that opens with one numpy call, up to its last flush (at most ``flush_s``, default
0.1 s, old). A plain ``.npy`` written with a large maximum row count is unreadable
when truncated, and one with the true count is only written at the end. Here the file
*is* a ``.npy`` from the first flush on:

* a NumPy format 1.0 header of fixed size :data:`HEADER_BYTES` (padded with spaces, so
  any row count fits without moving the data), followed by the rows, little-endian
  float64, C order;
* each flush appends the new rows, then (optionally ``fsync``) rewrites the header in
  place with the new count (one ``pwrite`` of under 1 KiB into the first page).

np.load reads ``count`` rows and ignores anything after them, so at every instant the
file loads as "every row up to the last completed flush". A process killed between the
data write and the header rewrite leaves complete extra rows after the counted ones;
:func:`load` (``recover=True``) returns those too. (Against power loss, set
``fsync=True``: data is then synced before the header that counts it.)

Rows are ``width`` float64 (e.g. :data:`hil.runtime.flightlog.LOG_N`); with ``dtype`` (a
structured dtype of the same itemsize, e.g. :data:`hil.runtime.flightlog.LOG_DTYPE`) the header
describes named fields, so ``np.load(path)["pos"]`` works. A sidecar ``PATH.json``
holds metadata (flight, config digest, ...), ``closed`` and the dropped-row count.

Producer side: rows go into a preallocated ring (``ring`` float64[slots, width] and
``ctr`` int64[3] = head, tail, dropped). The producer writes a row then advances head;
the writer thread copies [tail, head) to the file and advances tail. A full ring drops
the row and counts it — the producer never waits. :func:`ring_push` is the compiled
(numba) producer for the 10 kHz tick; :meth:`Recorder.append` is the Python one.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from hil.core.config import shipped_if_none

MAGIC = b"\x93NUMPY\x01\x00"
HEADER_BYTES = 1024  # total header incl. magic; multiple of 64 (numpy's alignment)
C_HEAD, C_TAIL, C_DROPPED = 0, 1, 2
SIDECAR_SUFFIX = ".json"


def _header(dtype: np.dtype, width: int, count: int, structured: bool) -> bytes:
    shape = f"({count},)" if structured else f"({count}, {width})"
    descr = np.lib.format.dtype_to_descr(dtype)
    d = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape}, }}"
    body_len = HEADER_BYTES - len(MAGIC) - 2
    if len(d) + 1 > body_len:
        raise ValueError(f"dtype description too long for a {HEADER_BYTES}-byte header")
    body = d.ljust(body_len - 1) + "\n"
    return MAGIC + body_len.to_bytes(2, "little") + body.encode("latin-1")


@njit(cache=True, nogil=True)
def ring_push(ring: np.ndarray, ctr: np.ndarray, row: np.ndarray) -> bool:
    """Compiled producer: copy ``row`` into the ring; False (and counted) if full."""
    slots = ring.shape[0]
    head = ctr[C_HEAD]
    if head - ctr[C_TAIL] >= slots:
        ctr[C_DROPPED] += 1
        return False
    i = head % slots
    for j in range(ring.shape[1]):
        ring[i, j] = row[j]
    ctr[C_HEAD] = head + 1  # publish after the row is written
    return True


def flight_log_path(directory: str | Path, name: str, when: float | None = None) -> Path:
    """A new, unique ``DIR/YYYYmmdd-HHMMSS-NAME.npy`` for one flight."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name) or "flight"
    p = d / f"{stamp}-{safe}.npy"
    k = 1
    while p.exists():
        p = d / f"{stamp}-{safe}-{k}.npy"
        k += 1
    return p


class Recorder:
    """One flight's log file, written by its own thread from a preallocated ring.

    ``append`` never blocks and never allocates a file write on the caller's thread;
    ``close`` drains, writes the final header and marks the sidecar closed.
    """

    def __init__(
        self,
        path: str | Path,
        width: int,
        *,
        dtype: np.dtype | None = None,
        ring_rows: int | None = None,
        flush_s: float | None = None,
        fsync: bool | None = None,
        meta: Mapping[str, Any] | None = None,
        ring: np.ndarray | None = None,
        ctr: np.ndarray | None = None,
    ) -> None:
        # left out (None): the shipped [recorder] values (configs/default.toml)
        ring_rows = shipped_if_none(ring_rows, "recorder.ring_rows")
        flush_s = shipped_if_none(flush_s, "recorder.flush_s")
        fsync = shipped_if_none(fsync, "recorder.fsync")
        if width < 1:
            raise ValueError("width must be >= 1")
        if dtype is not None and np.dtype(dtype).itemsize != 8 * width:
            raise ValueError(f"dtype itemsize {np.dtype(dtype).itemsize} != 8 * width {width}")
        if not 0 < flush_s <= 1.0:
            raise ValueError("flush_s must be in (0, 1] s")
        self.path = Path(path)
        self.width = int(width)
        self.structured = dtype is not None
        self.dtype = np.dtype(dtype) if dtype is not None else np.dtype("<f8")
        self.flush_s = float(flush_s)
        self.fsync = bool(fsync)
        self.meta = dict(meta or {})
        # a long-lived producer (the daemon's loop) may hand in its own ring; the
        # recorder then drains from the ring's current tail
        self.ring = ring if ring is not None else np.zeros((int(ring_rows), self.width))
        self.ctr = ctr if ctr is not None else np.zeros(3, np.int64)
        self.rows_written = 0
        self._closed = False
        self._lock = threading.Lock()  # serialises drains (writer thread vs close)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        os.pwrite(self._fd, self._header(0), 0)
        os.lseek(self._fd, HEADER_BYTES, os.SEEK_SET)
        self._write_sidecar(closed=False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.path.name}",
                                        daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer
    def append(self, row: np.ndarray) -> bool:
        """Queue one row (copied); False if the ring is full (the row is dropped, counted)."""
        ctr = self.ctr
        head = int(ctr[C_HEAD])
        slots = self.ring.shape[0]
        if head - int(ctr[C_TAIL]) >= slots:
            ctr[C_DROPPED] += 1
            return False
        self.ring[head % slots] = row
        ctr[C_HEAD] = head + 1
        return True

    def append_many(self, rows: np.ndarray) -> int:
        """Queue several rows; returns how many fit (the rest are dropped and counted)."""
        n = 0
        for r in np.asarray(rows).reshape(-1, self.width):
            if not self.append(r):
                self.ctr[C_DROPPED] += len(rows) - n - 1
                break
            n += 1
        return n

    @property
    def dropped(self) -> int:
        return int(self.ctr[C_DROPPED])

    # ------------------------------------------------------------------ writer
    def _header(self, count: int) -> bytes:
        return _header(self.dtype, self.width, count, self.structured)

    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            self._drain()

    def _drain(self) -> int:
        with self._lock:
            if self._closed:
                return 0
            head = int(self.ctr[C_HEAD])
            tail = int(self.ctr[C_TAIL])
            n = head - tail
            if n <= 0:
                return 0
            slots = self.ring.shape[0]
            i0 = tail % slots
            first = min(n, slots - i0)
            chunks = [self.ring[i0:i0 + first]]
            if first < n:
                chunks.append(self.ring[: n - first])
            for c in chunks:
                buf = memoryview(np.ascontiguousarray(c, "<f8")).cast("B")
                while len(buf):
                    k = os.write(self._fd, buf)
                    buf = buf[k:]
            self.ctr[C_TAIL] = head  # slots free for the producer again
            self.rows_written += n
            if self.fsync:
                os.fsync(self._fd)
            os.pwrite(self._fd, self._header(self.rows_written), 0)
            return n

    def flush(self) -> int:
        """Write what is queued now (from any thread); returns rows written."""
        return self._drain()

    def close(self) -> Path:
        """Drain, final header, fsync, sidecar ``closed: true``. Idempotent."""
        if self._closed:
            return self.path
        self._stop.set()
        self._thread.join(5.0)
        self._drain()
        with self._lock:
            self._closed = True
            os.fsync(self._fd)
            os.close(self._fd)
        self._write_sidecar(closed=True)
        return self.path

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write_sidecar(self, closed: bool) -> None:
        info = {
            "format": "hil-recorder/1",
            "width": self.width,
            "fields": list(self.dtype.names or []),
            "created": self.meta.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
            "closed": closed,
            "rows": self.rows_written,
            "dropped": self.dropped,
            "meta": self.meta,
        }
        self.meta.setdefault("created", info["created"])
        side = sidecar_path(self.path)
        tmp = side.with_name(side.name + ".tmp")
        tmp.write_text(json.dumps(info, indent=1, default=str))
        os.replace(tmp, side)


def sidecar_path(path: str | Path) -> Path:
    """``LOG.npy`` → ``LOG.npy.json``."""
    p = Path(path)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def read_sidecar(path: str | Path) -> dict[str, Any] | None:
    """The sidecar metadata, or None when there is none (or it is unreadable)."""
    try:
        return json.loads(sidecar_path(path).read_text())
    except (OSError, ValueError):
        return None


def load(path: str | Path, recover: bool = True) -> np.ndarray:
    """The rows of a recorder file (same as ``np.load``), plus, with ``recover``, complete
    rows a killed writer appended after its last header rewrite."""
    path = Path(path)
    if not recover:
        return np.load(path)
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(f)
        offset = f.tell()
    if fortran:
        return np.load(path)
    row_items = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    row_bytes = dtype.itemsize * row_items
    n_file = (path.stat().st_size - offset) // row_bytes
    n = max(int(shape[0]), int(n_file))
    arr = np.fromfile(path, dtype=dtype, count=n * row_items, offset=offset)
    return arr.reshape((n, *shape[1:]))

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

Checksum (format ``hil-recorder/3``): a ``.npy`` of version 2.0 whose header ends with
a fixed field, ``# hil-recorder/3 rows=N crc32=XXXXXXXX state=S``, at a fixed place (the
last bytes before the header's newline): the CRC-32 of the dtype and the N counted rows
and the writer's state (``o`` open, ``c`` closed, ``f`` failed: the disk was full or a
write failed, the file ends there), written in the same ``pwrite`` that publishes N
(numpy evaluates the header as a Python literal, so the comment is invisible to
``np.load``). The reader requires the field in every version-2.0 file: a damaged or
missing one is a corrupt file, never "no checksum". Version 1.0 files are the legacy
ones (``hil-recorder/2``, the same comment anywhere in the header, or none at all
before checksums and from ``np.save``). It is a running CRC the writer thread extends
per flushed block, never the producer: the 10 kHz tick only copies into the ring. Per
block, not at close, because a file whose writer was killed never reaches its close
and must still verify; CRC-32 (zlib, GB/s) rather than sha256 because this guards
against corruption (a flipped bit, a torn copy), not tampering, and the writer shares
two cores with the loop. :func:`read` checks it before returning a row, and says which
rows it could not vouch for (a torn tail, a file cut short, a legacy log);
:meth:`LogFile.unverified` lists them, and the tools refuse such a file without
``--force``.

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

import ast
import json
import os
import re
import threading
import time
import warnings
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from hil.core import jsonsafe
from hil.core.config import shipped_if_none
from hil.core.files import FileRefused, atomic_output, open_regular, read_text, write_atomic

MAGIC = b"\x93NUMPY\x02\x00"  # version 2.0: this recorder's, the checksum field required
HEADER_BYTES = 1024  # total header incl. magic; multiple of 64 (numpy's alignment)
C_HEAD, C_TAIL, C_DROPPED = 0, 1, 2
SIDECAR_SUFFIX = ".json"


FORMAT = "hil-recorder/3"
_SUM = re.compile(r"#\s*hil-recorder/(\d+)\s+rows=(\d+)\s+crc32=([0-9a-f]{8})\s*$")  # legacy /2
_FIELD = re.compile(r"# hil-recorder/3 rows=(\d{20}) crc32=([0-9a-f]{8}) state=([ocf])")
FIELD_BYTES = len("# hil-recorder/3 rows= crc32= state=") + 20 + 8 + 1
STATES = {"o": "open", "c": "closed", "f": "failed"}
MAX_HEADER_BYTES = 10_000  # numpy's own limit for a header it parses safely
MAX_ROW_BYTES = 1 << 20  # a recorder row is a few hundred bytes; a bigger one is a lie


class RecorderWarning(UserWarning):
    """A log loaded with rows the checksum does not cover (torn tail, cut short, no sum)."""


class CorruptLog(ValueError):
    """A file that is not a flight-recorder log, or whose checksum does not match."""


def crc_seed(dtype: np.dtype, row_shape: tuple[int, ...], fmt: str = FORMAT) -> int:
    """The CRC-32 the data's running sum starts from: it covers the format, the dtype and
    the row shape, so a header edited to reinterpret the bytes fails the check too."""
    descr = np.lib.format.dtype_to_descr(np.dtype(dtype))
    return zlib.crc32(f"{fmt} {descr!r} {tuple(row_shape)!r}".encode("latin-1"))


def _header(dtype: np.dtype, width: int, count: int, structured: bool, crc: int,
            state: str = "o") -> bytes:
    """The fixed-size header: the ``.npy`` dict, padding, then the checksum field at its
    fixed place (the last ``FIELD_BYTES`` before the newline)."""
    shape = f"({count},)" if structured else f"({count}, {width})"
    descr = np.lib.format.dtype_to_descr(dtype)
    d = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape}, }}"
    fld = f"# {FORMAT} rows={count:020d} crc32={crc:08x} state={state}"
    body_len = HEADER_BYTES - len(MAGIC) - 4
    if len(d) + 1 + FIELD_BYTES + 1 > body_len:
        raise ValueError(f"dtype description too long for a {HEADER_BYTES}-byte header")
    body = d.ljust(body_len - 1 - FIELD_BYTES) + fld + "\n"
    return MAGIC + body_len.to_bytes(4, "little") + body.encode("latin-1")


def write_array(path: str | Path, arr: np.ndarray) -> Path:
    """Write a whole log at once in the recorder's checksummed format, atomically (temp
    file + rename: never a half file). ``arr`` is float64[n, width] or a structured array
    of float64 fields; ``np.load`` reads the result like any ``.npy``."""
    a = np.ascontiguousarray(arr)
    structured = a.dtype.names is not None
    if structured:
        if a.ndim != 1:
            raise ValueError("a structured log is one-dimensional")
        width, dtype = a.dtype.itemsize // 8, a.dtype
    else:
        if a.ndim != 2:
            raise ValueError("a plain log is float64[n, width]")
        a = a.astype("<f8", copy=False)
        width, dtype = a.shape[1], a.dtype
    data = memoryview(a).cast("B")
    crc = zlib.crc32(data, crc_seed(dtype, () if structured else (width,)))
    p = Path(path)
    with atomic_output(p) as fh:  # whole or not at all (a full disk leaves nothing)
        fh.write(_header(dtype, width, len(a), structured, crc, "c"))
        fh.write(data)
    return p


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
        start: int | None = None,
        tap: Callable[[np.ndarray, int], None] | None = None,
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
        # recorder then drains from the ring's current tail, or from ``start`` (a ring
        # index, counted like the head): the rows before it are another flight's, left
        # in the ring after its recorder closed, and are discarded, not written here
        self.ring = ring if ring is not None else np.zeros((int(ring_rows), self.width))
        self.ctr = ctr if ctr is not None else np.zeros(3, np.int64)
        if start is not None:
            if ring is None or ctr is None:
                raise ValueError("start is a position in a ring handed in (ring, ctr)")
            head, tail = int(self.ctr[C_HEAD]), int(self.ctr[C_TAIL])
            # never before what an earlier recorder took, never past what exists
            self.ctr[C_TAIL] = min(max(int(start), tail), head)
            self.ctr[C_DROPPED] = 0  # this file's drops only
        self.first_index = int(self.ctr[C_TAIL])  # the ring index of this file's row 0
        self.rows_written = 0
        # called with each block of rows once written (rows, index of the first): a
        # host-side reader such as the live scope
        self.tap = tap
        self.tap_error: str | None = None
        self._crc = crc_seed(self.dtype, () if self.structured else (self.width,))
        self._state = "o"  # the header's state letter: open, closed, failed
        self.failed: str | None = None  # why the writer stopped, when a write failed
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
        return _header(self.dtype, self.width, count, self.structured, self._crc,
                       self._state)

    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            try:
                self._drain()
            except OSError as exc:  # a full disk, a yanked drive: the file ends here
                self._fail(exc)
                return

    def _fail(self, exc: OSError) -> None:
        """Stop writing and say so in the file itself: the header keeps counting the rows
        that were written whole (a ``pwrite`` into its first page needs no new space on a
        full disk) with state ``f``, and the sidecar names the cause if it can be
        written. The producer never waits: rows queued from here on are dropped."""
        with self._lock:
            if self.failed is not None:
                return
            self.failed = (f"{exc.strerror or exc} (errno {exc.errno})" if exc.errno
                           else str(exc) or type(exc).__name__)
            self._state = "f"
            try:
                os.pwrite(self._fd, self._header(self.rows_written), 0)
            except OSError:
                pass  # the file is past saving; its header still says "open"
        try:
            self._write_sidecar(closed=False)
        except OSError:
            pass

    def _drain(self) -> int:
        with self._lock:  # the tap inside too: its blocks arrive in order, whoever drains
            n, tapped = self._drain_locked()
            if tapped is not None:
                self._tap(tapped, self.rows_written - n)
        return n

    def _tap(self, rows: np.ndarray, first: int) -> None:
        """Hand written rows to ``tap`` (the live scope), which may never stop the
        recorder: its first exception switches it off, kept in ``tap_error``."""
        try:
            self.tap(rows, first)
        except Exception as exc:
            self.tap, self.tap_error = None, f"{type(exc).__name__}: {exc}"

    def _drain_locked(self) -> tuple[int, np.ndarray | None]:
        """Write what is queued (the caller holds the lock); (rows, the tap's copy)."""
        if self._closed or self.failed is not None:
            return 0, None
        head = int(self.ctr[C_HEAD])
        tail = int(self.ctr[C_TAIL])
        n = head - tail
        if n <= 0:
            return 0, None
        slots = self.ring.shape[0]
        i0 = tail % slots
        first = min(n, slots - i0)
        chunks = [self.ring[i0:i0 + first]]
        if first < n:
            chunks.append(self.ring[: n - first])
        crc = self._crc
        for c in chunks:
            buf = memoryview(np.ascontiguousarray(c, "<f8")).cast("B")
            crc = zlib.crc32(buf, crc)  # the writer thread's, once a block
            while len(buf):
                k = os.write(self._fd, buf)
                buf = buf[k:]
        if self.fsync:
            os.fsync(self._fd)
        # counted only once written whole: a failed write leaves the header counting
        # (and the sum covering) the rows before this block
        self._crc = crc
        # the tap's copy, taken before the producer may reuse the slots
        tapped = np.concatenate(chunks) if self.tap is not None else None
        self.ctr[C_TAIL] = head  # slots free for the producer again
        self.rows_written += n
        os.pwrite(self._fd, self._header(self.rows_written), 0)
        return n, tapped

    def note(self, key: str, entry: Any) -> None:
        """Append ``entry`` to the list ``meta[key]`` and write the sidecar now (events a
        reader needs beside the rows, e.g. a parameter set with its tick)."""
        with self._lock:
            self.meta.setdefault(key, []).append(entry)
            if not self._closed:
                self._write_sidecar(closed=False)

    def flush(self) -> int:
        """Write what is queued now (from any thread); returns rows written."""
        return self._drain()

    def close(self) -> Path:
        """Drain, final header, fsync, sidecar ``closed: true``. Idempotent."""
        if self._closed:
            return self.path
        self._stop.set()
        self._thread.join(5.0)
        try:
            self._drain()
            with self._lock:
                if self.failed is None:
                    self._state = "c"
                    os.pwrite(self._fd, self._header(self.rows_written), 0)
                    os.fsync(self._fd)
        except OSError as exc:
            self._fail(exc)
        with self._lock:
            self._closed = True
            os.close(self._fd)
        if self.failed is None:
            self._write_sidecar(closed=True)
        return self.path

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write_sidecar(self, closed: bool) -> None:
        info = {
            "format": FORMAT,
            "width": self.width,
            "fields": list(self.dtype.names or []),
            "created": self.meta.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
            "closed": closed,
            "failed": self.failed,
            "rows": self.rows_written,
            "dropped": self.dropped,
            "meta": self.meta,
        }
        self.meta.setdefault("created", info["created"])
        write_atomic(sidecar_path(self.path), json.dumps(info, indent=1, default=jsonsafe.default))


def sidecar_path(path: str | Path) -> Path:
    """``LOG.npy`` → ``LOG.npy.json``."""
    p = Path(path)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def read_sidecar(path: str | Path) -> dict[str, Any] | None:
    """The sidecar metadata, or None when there is none (or it is not JSON, or not a
    JSON object: it is a hint beside the log, never trusted to have a shape). Read
    bounded: a sidecar that is a device, a FIFO, a directory or oversized is refused
    (``FileRefused``, one line), never read until memory runs out or waited on."""
    side_path = sidecar_path(path)
    if not os.path.lexists(side_path):
        return None
    try:
        side = json.loads(read_text(side_path, "sidecar"))
    except (ValueError, RecursionError) as exc:
        if isinstance(exc, FileRefused):
            raise
        return None
    return side if isinstance(side, dict) else None


@dataclass
class LogFile:
    """What :func:`read` found: the rows, and how far the checksum vouches for them."""

    rows: np.ndarray
    counted: int  # rows the header counts
    recovered: int = 0  # complete rows after the counted ones (writer killed mid-flush)
    missing: int = 0  # counted rows the file no longer holds (cut short)
    torn_bytes: int = 0  # a partial last row, dropped
    checksum: str = "verified"  # "verified" | "absent" (legacy file) | "unverifiable"
    state: str | None = None  # the writer's: "open", "closed", "failed" (None: legacy)
    notes: list[str] = field(default_factory=list)

    def unverified(self) -> list[str]:
        """What the checksum does not vouch for, one line each (empty: every row is
        verified and the writer closed or was killed between two whole flushes). The
        tools refuse a file with any of these unless told ``--force``."""
        out = []
        if self.checksum != "verified":
            out.append("no checksum (a legacy log)" if self.checksum == "absent" else
                       f"cut short: {self.missing} of its {self.counted} counted rows are "
                       "missing, so its checksum cannot be checked")
        if self.recovered:
            out.append(f"{self.recovered} rows after the checksummed ones (appended, or "
                       "a writer killed mid-flush)")
        if self.torn_bytes:
            out.append(f"{self.torn_bytes} bytes of a partial last row")
        if self.state == "failed":
            out.append("incomplete: its writer failed (a full disk or a failed write) and "
                       "the flight went on unrecorded")
        return out


def _parse_header(head: bytes, size: int) -> tuple[dict[str, Any], int, str]:
    """(header dict, data offset, header text) of a ``.npy``; CorruptLog on anything off."""
    if size == 0:
        raise CorruptLog("empty file")
    if head[:6] != MAGIC[:6]:
        short = len(head) < 6 and MAGIC.startswith(head)
        raise CorruptLog("truncated header" if short else "not a .npy file (bad magic)")
    if size < 10:
        raise CorruptLog("truncated header")
    major, minor = head[6], head[7]
    if (major, minor) not in ((1, 0), (2, 0), (3, 0)):
        raise CorruptLog(f"unsupported .npy version {major}.{minor}")
    n_len = 2 if major == 1 else 4
    if size < 8 + n_len:
        raise CorruptLog("truncated header")
    hlen = int.from_bytes(head[8:8 + n_len], "little")
    offset = 8 + n_len + hlen
    if hlen > MAX_HEADER_BYTES:
        raise CorruptLog(f"header length {hlen} bytes is over {MAX_HEADER_BYTES}")
    if offset > size:
        raise CorruptLog(f"truncated header: its length field says {hlen} bytes, the file "
                         f"holds {size - 8 - n_len}")
    try:
        text = head[8 + n_len:offset].decode("utf-8" if major == 3 else "latin-1")
        with warnings.catch_warnings():  # a hostile header's bad escapes: no stderr noise
            warnings.simplefilter("ignore")
            d = ast.literal_eval(text)
    except (UnicodeDecodeError, SyntaxError, ValueError, TypeError, MemoryError,
            RecursionError) as e:
        raise CorruptLog(f"unreadable header ({type(e).__name__})") from None
    if not isinstance(d, dict) or set(d) != {"descr", "fortran_order", "shape"}:
        raise CorruptLog("header is not a .npy header dictionary")
    return d, offset, text


def _checksum_field(major: int, text: str) -> tuple[int, int, str | None, str] | None:
    """(rows, crc32, writer state, format) of the header's checksum field, or None for a legacy
    file (version 1.0) without one. Version 2.0 is this recorder's: the field must sit
    whole at its fixed place, or the file is corrupt (so no edit of the padding can turn
    the check off)."""
    if major == 2:
        m = _FIELD.fullmatch(text[-FIELD_BYTES - 1:-1]) if text.endswith("\n") else None
        if m is None:
            raise CorruptLog("its checksum field is missing or damaged: the header was "
                             "edited or corrupted")
        return int(m.group(1)), int(m.group(2), 16), STATES[m.group(3)], FORMAT
    m = _SUM.search(text)  # hil-recorder/2: the comment anywhere in a 1.0 header
    if m is None:
        return None
    if int(m.group(1)) != 2:
        raise CorruptLog(f"checksum format hil-recorder/{m.group(1)} is unknown")
    return int(m.group(2)), int(m.group(3), 16), None, "hil-recorder/2"


def _check_layout(d: dict[str, Any]) -> tuple[np.dtype, tuple[int, ...], int]:
    """(dtype, shape, bytes per row) of a log header; CorruptLog unless it is a log's."""
    shape = d["shape"]
    if (not isinstance(shape, tuple) or not 1 <= len(shape) <= 2
            or not all(type(x) is int and x >= 0 for x in shape)):
        raise CorruptLog(f"shape {shape!r} is not a log's (rows,) or (rows, width)")
    try:
        dtype = np.lib.format.descr_to_dtype(d["descr"])
    except Exception as e:  # numpy's parser of an untrusted descr raises any of a dozen
        raise CorruptLog(f"unreadable dtype ({type(e).__name__})") from None
    if dtype.hasobject:
        raise CorruptLog("dtype holds Python objects: not a flight log")
    leaves = [dtype] if dtype.names is None else [dtype.fields[n][0] for n in dtype.names]
    if any(leaf.base.kind not in "biuf" for leaf in leaves):
        raise CorruptLog(f"dtype {dtype} is not numeric: not a flight log")
    if d["fortran_order"] not in (False, True) or (d["fortran_order"] and len(shape) > 1):
        raise CorruptLog("Fortran-ordered array: not a flight log")
    row_bytes = dtype.itemsize * (shape[1] if len(shape) == 2 else 1)
    if not 0 < row_bytes <= MAX_ROW_BYTES:
        raise CorruptLog(f"a row of {row_bytes} bytes is not a log's (1..{MAX_ROW_BYTES})")
    return dtype, shape, row_bytes


def read(path: str | Path, recover: bool = True) -> LogFile:
    """A recorder log, checked: header, layout and CRC before a row is returned.

    Raises :class:`CorruptLog` (a ``ValueError``, one line) for a file that is not a log
    or whose checksum fails, ``OSError`` for one that cannot be read. With ``recover``,
    complete rows after the counted ones (a writer killed between its data write and its
    header rewrite) and the complete rows of a file cut short are returned too, and
    :attr:`LogFile.notes` says how many and that the checksum does not cover them.
    """
    path = Path(path)
    with open_regular(path, "recording") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(min(size, 12 + MAX_HEADER_BYTES))
        d, offset, text = _parse_header(head, size)
        dtype, shape, row_bytes = _check_layout(d)
        counted = shape[0]
        n_file, torn = divmod(size - offset, row_bytes)
        m = _checksum_field(head[6], text)
        if m is not None and m[0] != counted:
            raise CorruptLog(f"the header counts {counted} rows, its checksum field "
                             f"{m[0]}: the header was edited")
        rec = LogFile(rows=np.zeros(0), counted=counted, torn_bytes=int(torn),
                      state=m[2] if m is not None else None)
        if rec.state == "failed":
            rec.notes.append("incomplete: its writer failed (a full disk or a failed "
                             "write); the rows it counts are the ones written whole")
        if m is None:
            rec.checksum = "absent"
            rec.notes.append("no checksum (a log written before checksums, or by np.save): "
                             "its rows are not verified")
        if n_file < counted:
            if not recover:
                raise CorruptLog(f"cut short: the header counts {counted} rows, the file "
                                 f"holds {n_file}")
            rec.missing = counted - n_file
            if m is not None:
                rec.checksum = "unverifiable"
            rec.notes.append(f"cut short: recovered {n_file} of the {counted} rows its "
                             "header counts, not verified (the checksum covers all of them)")
        n_keep = min(counted, n_file)
        n_tail = n_file - counted if recover and n_file > counted else 0
        buf = np.empty((n_keep + n_tail) * row_bytes, np.uint8)  # bounded by the file's size
        f.seek(offset)
        got = f.readinto(memoryview(buf))
        if got != len(buf):
            raise CorruptLog("the file changed while it was read")
        if m is not None and n_file >= counted:
            kept = memoryview(buf)[:n_keep * row_bytes]
            if zlib.crc32(kept, crc_seed(dtype, tuple(shape[1:]), m[3])) != m[1]:
                raise CorruptLog(f"checksum mismatch over its {counted} rows: the data was "
                                 "corrupted or edited")
        if n_tail:
            rec.recovered = n_tail
            rec.notes.append(f"{n_tail} complete rows after the last checksummed flush "
                             "(the writer was killed mid-flush) recovered, not verified")
        if recover and torn:
            rec.notes.append(f"a torn last row ({torn} of {row_bytes} bytes) dropped")
    rec.rows = buf.view(dtype).reshape((n_keep + n_tail, *shape[1:]))
    return rec


def load(path: str | Path, recover: bool = True) -> np.ndarray:
    """The rows of a recorder file (what ``np.load`` gives), checked by :func:`read`;
    each note (rows the checksum does not cover) is a :class:`RecorderWarning`."""
    rec = read(path, recover=recover)
    for note in rec.notes:
        warnings.warn(f"{Path(path).name}: {note}", RecorderWarning, stacklevel=2)
    return rec.rows

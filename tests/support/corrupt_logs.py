"""Flight-recorder files broken in every way issue #16 found (and a few more), built from
one good log, for the recorder's own tests and for ``hil-log``'s table of bad inputs.

Each maker takes the good file's bytes and returns the broken bytes; ``CORRUPT`` are
files :func:`hil.core.recorder.read` must refuse, ``TORN`` are files it must recover
(every complete row, with a note), with the rows expected back.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.core import recorder
from hil.runtime.flightlog import L_T, LOG_DTYPE, LOG_N

ROWS = 200
ROW_BYTES = 8 * LOG_N


def good_rows() -> np.ndarray:
    """The good log's rows: seeded, t increasing, no cut-off."""
    rows = np.random.default_rng(16).normal(size=(ROWS, LOG_N))
    rows[:, L_T] = np.arange(ROWS) * 1e-4
    rows[:, -1] = 0.0  # cutoff column
    return rows


def write_good(path: Path) -> Path:
    """A closed, checksummed recorder log of :data:`ROWS` rows, written by the Recorder."""
    with recorder.Recorder(path, LOG_N, dtype=LOG_DTYPE, flush_s=1.0,
                           meta={"flight": "good"}) as rec:
        assert rec.append_many(good_rows()) == ROWS
    return path


def _flip(pos: int, bit: int = 0) -> Callable[[bytes], bytes]:
    def make(b: bytes) -> bytes:
        out = bytearray(b)
        out[pos] ^= 1 << bit
        return bytes(out)
    return make


def _header_sub(pattern: str, repl: str) -> Callable[[bytes], bytes]:
    """Edit the header text in place, keeping its length (so only the meaning changes)."""
    def make(b: bytes) -> bytes:
        head = b[:recorder.HEADER_BYTES].decode("latin-1")
        new = re.sub(pattern, repl, head, count=1)
        assert new != head, pattern
        new = new[:recorder.HEADER_BYTES - 1].ljust(recorder.HEADER_BYTES - 1) + "\n"
        return new.encode("latin-1") + b[recorder.HEADER_BYTES:]
    return make


def _random(seed: int, n: int) -> Callable[[bytes], bytes]:
    return lambda b: np.random.default_rng(seed).bytes(n)


H = recorder.HEADER_BYTES
DATA = H + 40 * ROW_BYTES  # a byte inside row 40

CORRUPT: dict[str, Callable[[bytes], bytes]] = {
    "empty": lambda b: b"",
    "magic only": lambda b: b[:3],
    "truncated header, 9 bytes": lambda b: b[:9],
    "truncated header, 500 bytes": lambda b: b[:500],
    "header without data or end": lambda b: b[:H - 1],
    "bad magic": lambda b: b"\x00" + b[1:],
    "a zip file": lambda b: b"PK\x03\x04" + b[4:],
    "wrong version 9.0": lambda b: b[:6] + b"\x09\x00" + b[8:],
    "header length lies, 0xffff": lambda b: b[:8] + b"\xff\xff\x00\x00" + b[12:],
    "header length lies, 2^31": lambda b: b[:8] + b"\x00\x00\x00\x80" + b[12:],
    "header length lies, 100": lambda b: b[:8] + b"\x64\x00\x00\x00" + b[12:],
    "header length lies, 0": lambda b: b[:8] + b"\x00\x00\x00\x00" + b[12:],
    "version downgraded to 1.0 (legacy)": lambda b: b[:6] + b"\x01\x00" + b[8:],
    "row count edited, checksum line not": _header_sub(r"'shape': \(200,\)",
                                                       "'shape': (150,)"),
    "row count edited to more": _header_sub(r"'shape': \(200,\)", "'shape': (900,)"),
    "checksum field's count edited": _header_sub(r"rows=0+200", "rows=" + "199".zfill(20)),
    "checksum field blanked": _header_sub(r"# hil-recorder", "  hil-recorder"),
    "checksum field's state edited": _header_sub(r"state=c", "state=x"),
    "checksum field moved into the padding": _header_sub(
        r"(\s+)(# hil-recorder/3 .*)$", lambda m: m.group(2) + m.group(1)),
    "checksum digit flipped": _header_sub(r"crc32=(.)", lambda m: "crc32=" + (
        "0" if m.group(1) != "0" else "1")),
    "unknown checksum format": _header_sub(r"hil-recorder/3", "hil-recorder/7"),
    "dtype edited (f8 -> i8)": _header_sub(r"'<f8'", "'<i8'"),
    "dtype is Python objects": _header_sub(r"\[\('t', '<f8'\)", "[('t', '|O')"),
    "a row of a terabyte": _header_sub(r"\('pos', '<f8', \(3,\)\)",
                                       "('pos', '<f8', (99999999999,))"),
    "negative shape": _header_sub(r"'shape': \(200,\)", "'shape': (-20,)"),
    "shape is not a tuple": _header_sub(r"'shape': \(200,\)", "'shape': 'abc'"),
    "extra header key": _header_sub(r"'fortran_order': False",
                                    "'fortran_order': False, 'x': 1"),
    "header not a dict": lambda b: b[:12] + b"[1, 2, 3]".ljust(H - 13) + b"\n" + b[H:],
    "deeply nested header": lambda b: b[:12] + (b"(" * 3000).ljust(H - 13) + b"\n" + b[H:],
    "header bytes not text": lambda b: b[:12] + b"\xfe\xff" * ((H - 12) // 2) + b[H:],
    "bit flipped in row 40": _flip(DATA),
    "bit flipped in the first row": _flip(H, 7),
    "bit flipped in the last counted row": _flip(H + ROWS * ROW_BYTES - 1, 3),
    "row 40 zeroed": lambda b: b[:DATA] + bytes(ROW_BYTES) + b[DATA + ROW_BYTES:],
    "two rows swapped": lambda b: (b[:H] + b[H + ROW_BYTES:H + 2 * ROW_BYTES] + b[H:H + ROW_BYTES]
                                   + b[H + 2 * ROW_BYTES:]),
    "random bytes, 1 KiB": _random(1, 1024),
    "random bytes, 100 KiB": _random(2, 100_000),
    "random bytes after a good magic": lambda b: b[:10] + np.random.default_rng(3).bytes(4000),
}


def _cut_rows(n: int, extra: int = 0) -> Callable[[bytes], bytes]:
    return lambda b: b[:H + n * ROW_BYTES + extra]


def _tail(k: int, torn: int) -> Callable[[bytes], bytes]:
    """As if killed after writing k more rows and part of one, before the header."""
    def make(b: bytes) -> bytes:
        extra = good_rows()[:k + 1] + 1000.0
        return b + extra[:k].tobytes() + extra[k].tobytes()[:torn]
    return make


# name -> (maker, rows expected back: good rows [:n], then (k) tail rows)
TORN: dict[str, tuple[Callable[[bytes], bytes], int, int]] = {
    "cut mid-row": (_cut_rows(123, 17), 123, 0),
    "cut at a row boundary": (_cut_rows(50), 50, 0),
    "cut to the header alone": (_cut_rows(0), 0, 0),
    "killed mid-flush, 3 rows past the header": (_tail(3, 0), ROWS, 3),
    "killed mid-flush, 2 rows and a torn one": (_tail(2, 100), ROWS, 2),
    "a torn row only": (_tail(0, 5), ROWS, 0),
}


def expected_rows(n: int, k: int) -> np.ndarray:
    """The rows a torn file should give back (``n`` good ones, then ``k`` tail rows)."""
    rows = good_rows()
    return np.vstack([rows[:n], rows[:k] + 1000.0])


def build(directory: Path, table: dict, good: bytes) -> dict[str, Path]:
    """Write every case of ``table`` under ``directory``; {name: path}."""
    out = {}
    for i, (name, entry) in enumerate(table.items()):
        maker = entry[0] if isinstance(entry, tuple) else entry
        p = directory / f"case{i:02d}.npy"
        p.write_bytes(maker(good))
        out[name] = p
    return out

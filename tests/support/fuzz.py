"""Seeded, bounded mutation for the loaders' fuzz tests (issue #16, deliver 5).

Every fuzz test draws its cases from :func:`cases` (a count and a wall-time budget, so a
slow machine runs fewer, never longer) and damages a good input with
:func:`mutate_text` (values swapped for hostile tokens, lines cut, duplicated or
garbled: what a careless user writes) or :func:`mutate_bytes` (bit flips, cuts,
insertions, random bytes: what a disk or a network does). The property each test then
asserts is the same: refused cleanly (the loader's own one-line error) or loaded valid.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator

import numpy as np

HOSTILE_TOKENS = (
    "0", "-1", "1e308", "-1e308", "1e-320", "nan", "inf", "-inf", "1.5", "2147483648",
    "9223372036854775808", "true", "false", '""', '"x"', '"' + "y" * 300 + '"', "[]",
    "[1, 2]", "[[1, 2, 3]]", '["a"]', "{}", "{ a = 1 }", "1979-05-27", "0x10", "1_000",
    "[" * 50 + "]" * 50, '"\\u0000"', '"\\n"', "-0.0", "3", "0.5", "1e9", "65536",
)
_VALUE = re.compile(r"=\s*([^\n#]+)")


def cases(count: int, seconds: float) -> Iterator[int]:
    """0, 1, ... up to ``count`` cases, stopping early when ``seconds`` have passed."""
    t_end = time.monotonic() + seconds
    for i in range(count):
        if time.monotonic() > t_end:
            return
        yield i


def mutate_text(rng: np.random.Generator, text: str) -> str:
    """One to three edits of a TOML/JSON text: a value swapped for a hostile token, a line
    dropped, duplicated or cut short, a character inserted, or a key renamed."""
    for _ in range(int(rng.integers(1, 4))):
        lines = text.split("\n")
        i = int(rng.integers(len(lines)))
        kind = int(rng.integers(6))
        if kind <= 1:  # the most common careless edit: a bad value
            m = _VALUE.search(lines[i])
            if m:
                tok = HOSTILE_TOKENS[int(rng.integers(len(HOSTILE_TOKENS)))]
                lines[i] = lines[i][:m.start(1)] + tok
        elif kind == 2:
            del lines[i]
        elif kind == 3:
            lines.insert(i, lines[i])
        elif kind == 4:
            lines[i] = lines[i][:int(rng.integers(len(lines[i]) + 1))]
        else:
            pos = int(rng.integers(len(lines[i]) + 1))
            ch = "[]{}=\",.#x0-\\"[int(rng.integers(13))]
            lines[i] = lines[i][:pos] + ch + lines[i][pos:]
        text = "\n".join(lines) if lines else ""
    return text


def mutate_bytes(rng: np.random.Generator, data: bytes) -> bytes:
    """One damage: bit flips, an overwritten run, a cut, an insertion or random bytes."""
    b = bytearray(data)
    kind = int(rng.integers(5))
    pos = int(rng.integers(max(1, len(b))))
    if kind == 0 and b:
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    elif kind == 1:
        n = int(rng.integers(1, 64))
        b[pos:pos + n] = rng.bytes(n)
    elif kind == 2:
        del b[pos:]
    elif kind == 3:
        b[pos:pos] = rng.bytes(int(rng.integers(1, 40)))
    else:
        b = bytearray(rng.bytes(int(rng.integers(0, 4000))))
    return bytes(b)

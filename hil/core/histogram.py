"""Fixed-size log-linear latency histogram, recorded from compiled code.

Why: the loop must record a latency every tick without allocating, and an operator
must be able to read p99.9/max while it runs. A fixed int64 array does both: the
loop does ``hist_record`` (a few integer ops), another thread reads the array.

Buckets (HdrHistogram-style, values in integer ns):
- ``0 <= v < 256``: one bucket per ns (exact);
- above, each power-of-two octave ``[2**n, 2**(n+1))`` is split into 128 equal
  buckets, so a bucket is at most 1/128 (0.8 %) of its value wide: 0.25 µs wide at
  40 µs, 1 µs at 100-200 µs, 0.5 ms at 100 ms;
- values up to ``MAX_TRACKABLE_NS`` (2**36 ns ~ 68 s); larger values go to the last
  bucket and are counted in ``HG_OVERFLOW`` (``HG_MAX`` stays exact).
Negative values are recorded as 0 and counted in ``HG_NEGATIVE``.

Array layout ``h[HEADER + N_BUCKETS]`` (int64): ``h[HG_COUNT]``, ``h[HG_SUM]`` (ns),
``h[HG_MIN]``, ``h[HG_MAX]``, ``h[HG_OVERFLOW]``, ``h[HG_NEGATIVE]``, then the bucket
counts from ``h[HEADER]``.

Reading while the loop runs: take ``h.copy()`` and compute from the copy. The
writer updates a bucket and the header words separately, so a copy may be one
sample inconsistent; percentiles use the bucket total (not ``HG_COUNT``) so they
are always self-consistent.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.core.fields import Layout

HISTOGRAM_HEADER = Layout("HG_", (
    ("count", 1),
    ("sum", 1),
    ("min", 1),
    ("max", 1),
    ("overflow", 1),
    ("negative", 1),
), size=8)
HG_COUNT = HISTOGRAM_HEADER.COUNT
HG_SUM = HISTOGRAM_HEADER.SUM
HG_MIN = HISTOGRAM_HEADER.MIN
HG_MAX = HISTOGRAM_HEADER.MAX
HG_OVERFLOW = HISTOGRAM_HEADER.OVERFLOW
HG_NEGATIVE = HISTOGRAM_HEADER.NEGATIVE
HEADER = HISTOGRAM_HEADER.size

LINEAR_BITS = 8  # exact region [0, 256)
LINEAR = 1 << LINEAR_BITS
SUB = LINEAR // 2  # buckets per octave above the linear region
MAX_BITS = 36  # values < 2**36 ns are bucketed
MAX_TRACKABLE_NS = (1 << MAX_BITS) - 1
N_BUCKETS = LINEAR + (MAX_BITS - LINEAR_BITS) * SUB
SIZE = HEADER + N_BUCKETS
_EMPTY_MIN = np.iinfo(np.int64).max


def hist_new() -> np.ndarray:
    """A new, empty histogram array (allocate before the loop starts)."""
    h = np.zeros(SIZE, dtype=np.int64)
    h[HG_MIN] = _EMPTY_MIN
    return h


@njit(cache=True, nogil=True)
def hist_reset(h: np.ndarray) -> None:
    """Empty ``h`` in place."""
    h[:] = 0
    h[HG_MIN] = _EMPTY_MIN


@njit(cache=True, nogil=True)
def _bit_length(v: int) -> int:
    """Number of bits of ``v > 0`` (branch-light binary search, no loop over bits)."""
    n = 0
    if v >= 1 << 32:
        v >>= 32
        n += 32
    if v >= 1 << 16:
        v >>= 16
        n += 16
    if v >= 1 << 8:
        v >>= 8
        n += 8
    if v >= 1 << 4:
        v >>= 4
        n += 4
    if v >= 1 << 2:
        v >>= 2
        n += 2
    if v >= 1 << 1:
        v >>= 1
        n += 1
    return n + v


@njit(cache=True, nogil=True)
def bucket_index(v: int) -> int:
    """Bucket of a value in ns (clamped to ``[0, N_BUCKETS - 1]``)."""
    if v < LINEAR:
        return v if v > 0 else 0
    if v > MAX_TRACKABLE_NS:
        return N_BUCKETS - 1
    shift = _bit_length(v) - LINEAR_BITS  # >= 1
    return LINEAR + (shift - 1) * SUB + ((v >> shift) - SUB)


@njit(cache=True, nogil=True)
def bucket_lower_ns(b: int) -> int:
    """Smallest value (ns) that falls into bucket ``b``."""
    if b < LINEAR:
        return b
    j = b - LINEAR
    shift = j // SUB + 1
    return (j % SUB + SUB) << shift


@njit(cache=True, nogil=True)
def bucket_width_ns(b: int) -> int:
    """Width of bucket ``b`` in ns (1 in the exact region)."""
    if b < LINEAR:
        return 1
    return 1 << ((b - LINEAR) // SUB + 1)


@njit(cache=True, nogil=True)
def hist_record(h: np.ndarray, value_ns: int) -> None:
    """Add one sample (ns). Constant time, no allocation."""
    v = value_ns
    if v < 0:
        h[HG_NEGATIVE] += 1
        v = 0
    if v > MAX_TRACKABLE_NS:
        h[HG_OVERFLOW] += 1
    h[HEADER + bucket_index(v)] += 1
    h[HG_SUM] += v
    if v < h[HG_MIN]:
        h[HG_MIN] = v
    if v > h[HG_MAX]:
        h[HG_MAX] = v
    h[HG_COUNT] += 1


@njit(cache=True, nogil=True)
def hist_percentile(h: np.ndarray, q: float) -> float:
    """Value (ns) at quantile ``q`` in [0, 1] (0.999 = p99.9); NaN if empty.

    Nearest-rank: the bucket holding the ``ceil(q*n)``-th smallest sample; the
    answer is that bucket's midpoint, clamped to the exact min/max, so it is within
    half a bucket width of the true order statistic.
    """
    total = 0
    for b in range(N_BUCKETS):
        total += h[HEADER + b]
    if total == 0:
        return np.nan
    if q <= 0.0:
        return float(h[HG_MIN])
    if q >= 1.0:
        return float(h[HG_MAX])
    rank = int(np.ceil(q * total))
    if rank < 1:
        rank = 1
    acc = 0
    for b in range(N_BUCKETS):
        acc += h[HEADER + b]
        if acc >= rank:
            w = bucket_width_ns(b)
            mid = bucket_lower_ns(b) + (w - 1) / 2.0
            lo = float(h[HG_MIN])
            hi = float(h[HG_MAX])
            if mid < lo:
                mid = lo
            if mid > hi:
                mid = hi
            return mid
    return float(h[HG_MAX])


@njit(cache=True, nogil=True)
def hist_merge(dst: np.ndarray, src: np.ndarray) -> None:
    """Add the samples of ``src`` into ``dst`` (e.g. per-run into a total)."""
    for i in range(HEADER, dst.shape[0]):
        dst[i] += src[i]
    dst[HG_COUNT] += src[HG_COUNT]
    dst[HG_SUM] += src[HG_SUM]
    dst[HG_OVERFLOW] += src[HG_OVERFLOW]
    dst[HG_NEGATIVE] += src[HG_NEGATIVE]
    if src[HG_MIN] < dst[HG_MIN]:
        dst[HG_MIN] = src[HG_MIN]
    if src[HG_MAX] > dst[HG_MAX]:
        dst[HG_MAX] = src[HG_MAX]


def summary(h: np.ndarray) -> dict[str, float | int | None]:
    """p50/p99/p999/max/min/mean in µs and the sample count, from a snapshot of ``h``.

    Safe to call while the loop is writing ``h`` (it copies first). Values are
    ``None`` when the histogram is empty.
    """
    s = h.copy()
    n = int(s[HEADER:].sum())
    if n == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None, "min": None,
                "mean": None, "count": 0}
    def us(ns: float) -> float:
        return round(float(ns) / 1000.0, 3)

    return {
        "p50": us(hist_percentile(s, 0.5)),
        "p99": us(hist_percentile(s, 0.99)),
        "p999": us(hist_percentile(s, 0.999)),
        "max": us(s[HG_MAX]),
        "min": us(s[HG_MIN]),
        "mean": us(s[HG_SUM] / max(int(s[HG_COUNT]), 1)),
        "count": n,
    }

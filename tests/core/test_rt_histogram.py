"""Histogram bucketing and percentiles against numpy on synthetic data."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from hil.core import histogram as H


def _filled(values: np.ndarray) -> np.ndarray:
    h = H.hist_new()
    for v in values:
        H.hist_record(h, int(v))
    return h


def test_layout_constants() -> None:
    assert H.SIZE == H.HEADER + H.N_BUCKETS
    assert H.bucket_index(H.MAX_TRACKABLE_NS) == H.N_BUCKETS - 1
    assert H.bucket_lower_ns(H.N_BUCKETS - 1) + H.bucket_width_ns(H.N_BUCKETS - 1) == (
        H.MAX_TRACKABLE_NS + 1)


def test_buckets_tile_the_range_contiguously() -> None:
    nxt = 0
    for b in range(H.N_BUCKETS):
        assert H.bucket_lower_ns(b) == nxt
        nxt += H.bucket_width_ns(b)
    assert nxt == H.MAX_TRACKABLE_NS + 1


@given(st.integers(min_value=0, max_value=H.MAX_TRACKABLE_NS))
@settings(max_examples=500, deadline=None)
def test_value_falls_in_its_bucket_and_relative_width_is_small(v: int) -> None:
    b = H.bucket_index(v)
    lo, w = H.bucket_lower_ns(b), H.bucket_width_ns(b)
    assert lo <= v < lo + w
    assert w == 1 or w / lo <= 1 / 128


def test_resolution_at_low_values_is_better_than_0_1_us() -> None:
    for v in (0, 50, 100, 255, 1_000, 5_000, 12_800):
        assert H.bucket_width_ns(H.bucket_index(v)) <= 100


def test_empty_histogram() -> None:
    h = H.hist_new()
    assert np.isnan(H.hist_percentile(h, 0.5))
    assert H.summary(h)["count"] == 0
    assert H.summary(h)["p99"] is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_match_numpy_within_bucket_resolution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # wake-latency-like: a body around a few µs plus a long tail to ms
    x = np.concatenate([
        rng.lognormal(np.log(3_000), 0.5, 20_000),
        rng.exponential(200_000, 200),
        rng.integers(0, 256, 500),
    ]).astype(np.int64)
    h = _filled(x)
    for q in (0.5, 0.9, 0.99, 0.999):
        ref = float(np.percentile(x, q * 100, method="inverted_cdf"))
        got = H.hist_percentile(h, q)
        w = H.bucket_width_ns(H.bucket_index(int(ref)))
        assert abs(got - ref) <= w / 2 + 1e-9, (q, got, ref, w)
    assert h[H.H_COUNT] == x.size
    assert h[H.H_SUM] == x.sum()
    assert h[H.H_MIN] == x.min()
    assert h[H.H_MAX] == x.max()
    assert H.hist_percentile(h, 0.0) == x.min()
    assert H.hist_percentile(h, 1.0) == x.max()


def test_exact_region_is_exact() -> None:
    x = np.arange(256, dtype=np.int64)
    h = _filled(x)
    for q in (0.1, 0.5, 0.99):
        assert H.hist_percentile(h, q) == np.percentile(x, q * 100, method="inverted_cdf")


def test_negative_and_overflow_are_counted_and_clamped() -> None:
    h = H.hist_new()
    H.hist_record(h, -5)
    H.hist_record(h, H.MAX_TRACKABLE_NS + 10**12)
    assert h[H.H_NEGATIVE] == 1
    assert h[H.H_OVERFLOW] == 1
    assert h[H.H_MIN] == 0
    assert h[H.H_MAX] == H.MAX_TRACKABLE_NS + 10**12
    assert h[H.HEADER + 0] == 1 and h[H.HEADER + H.N_BUCKETS - 1] == 1


def test_summary_in_us_and_merge_and_reset() -> None:
    a = _filled(np.full(1000, 10_000))
    s = H.summary(a)
    assert s["count"] == 1000
    assert s["p50"] == s["p99"] == s["p999"] == s["max"] == 10.0
    b = _filled(np.full(1000, 20_000))
    H.hist_merge(a, b)
    assert a[H.H_COUNT] == 2000 and a[H.H_MAX] == 20_000 and a[H.H_MIN] == 10_000
    assert H.summary(a)["p99"] == 20.0
    H.hist_reset(a)
    assert H.summary(a)["count"] == 0
    assert np.array_equal(a, H.hist_new())


@njit(nogil=True)
def _writer(h: np.ndarray, n: int) -> None:
    for i in range(n):
        H.hist_record(h, (i * 7919) % 1_000_000)


def test_readable_from_another_thread_while_recording() -> None:
    h = H.hist_new()
    _writer(h, 1)  # compile before timing-sensitive part
    H.hist_reset(h)
    n = 3_000_000
    t = threading.Thread(target=_writer, args=(h, n))
    t.start()
    counts = []
    while t.is_alive():
        s = H.summary(h)  # plain array reads, loop keeps running (nogil)
        counts.append(s["count"])
        if s["count"]:
            assert s["p50"] <= s["p99"] <= s["p999"] <= s["max"] + 1e-9
    t.join()
    assert counts == sorted(counts)
    assert H.summary(h)["count"] == n == h[H.H_COUNT]

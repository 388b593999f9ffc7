"""Tick arithmetic is exact integer ns."""

from __future__ import annotations

import pytest

from hil.core.pacing import (
    HYBRID,
    SLEEP,
    SPIN,
    first_tick_at_or_after,
    strategy_code,
    tick_start_ns,
)


def test_tick_start_has_no_drift_over_a_long_flight() -> None:
    t0, period = 123_456_789, 100_000
    k = 10_000 * 3600 * 24  # one day at 10 kHz
    assert tick_start_ns(t0, k, period) == t0 + k * period
    # a float accumulation of 1e-4 s would have drifted; integer math does not
    acc = 0.0
    for _ in range(100_000):
        acc += 1e-4
    assert acc != 10.0
    assert tick_start_ns(0, 100_000, period) == 10_000_000_000


def test_first_tick_at_or_after() -> None:
    t0, p = 1_000, 100
    assert first_tick_at_or_after(t0, p, 0) == 0
    assert first_tick_at_or_after(t0, p, 1_000) == 0
    assert first_tick_at_or_after(t0, p, 1_001) == 1
    assert first_tick_at_or_after(t0, p, 1_100) == 1
    assert first_tick_at_or_after(t0, p, 1_101) == 2
    for now in range(900, 2_000, 7):
        k = first_tick_at_or_after(t0, p, now)
        assert tick_start_ns(t0, k, p) >= now
        assert k == 0 or tick_start_ns(t0, k - 1, p) < now


def test_strategy_codes() -> None:
    assert (strategy_code("spin"), strategy_code("hybrid"), strategy_code("sleep")) == (
        SPIN, HYBRID, SLEEP)
    with pytest.raises(ValueError, match="unknown pacing strategy"):
        strategy_code("yield")

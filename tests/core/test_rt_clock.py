"""The compiled clock reads CLOCK_MONOTONIC and sleeps never return early."""

from __future__ import annotations

import time

from numba import njit

from hil.core.clock import monotonic_ns, sleep_until_ns
from hil.core.pacing import HYBRID, SLEEP, SPIN, wait_until


def test_monotonic_is_the_same_clock_as_python() -> None:
    a = time.monotonic_ns()
    b = monotonic_ns()
    c = time.monotonic_ns()
    # same clock: b lies between two Python reads (generous slack for preemption)
    assert a - 1_000_000 <= b <= c + 1_000_000


def test_monotonic_never_goes_backwards() -> None:
    @njit(nogil=True)
    def backwards(n: int) -> int:
        prev = monotonic_ns()
        bad = 0
        for _ in range(n):
            now = monotonic_ns()
            if now < prev:
                bad += 1
            prev = now
        return bad

    assert backwards(200_000) == 0


def test_sleep_until_does_not_return_early() -> None:
    for delay_ns in (0, 50_000, 1_000_000, 3_000_000):
        deadline = monotonic_ns() + delay_ns
        assert sleep_until_ns(deadline) == 0
        assert monotonic_ns() >= deadline


def test_sleep_until_past_deadline_returns_at_once() -> None:
    t = time.monotonic()
    assert sleep_until_ns(monotonic_ns() - 10_000_000) == 0
    assert sleep_until_ns(0) == 0
    assert time.monotonic() - t < 0.5


def test_wait_until_wakes_at_or_after_deadline_for_every_strategy() -> None:
    for strategy in (SPIN, HYBRID, SLEEP):
        for delay_ns in (0, 200_000, 2_000_000):
            deadline = monotonic_ns() + delay_ns
            wake = wait_until(deadline, strategy, 100_000)
            assert wake >= deadline
            assert monotonic_ns() >= wake
            # bounded, not timed: a shared VM under four loads was seen 0.8 s late, so
            # this only catches a wait that never ends (timing is for benchmarks/)
            assert wake - deadline < 5_000_000_000

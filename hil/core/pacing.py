"""Waiting for the next tick on CLOCK_MONOTONIC, and integer tick arithmetic.

Why three strategies: on a stock (non-PREEMPT_RT) kernel, and worse on a VM, a
sleeping thread is woken tens of µs late, which is a large part of a 100 µs tick.
- ``SPIN`` busy-reads the clock until the deadline: the lowest and tightest wake
  latency, but it burns a whole core, and under ``SCHED_FIFO`` it is throttled by
  ``sched_rt_runtime_us`` (the loop then stalls for tens of ms once per second).
- ``HYBRID`` sleeps (absolute ``clock_nanosleep``) until ``deadline - margin`` and
  spins the rest, so the core is mostly free while the wake is as precise as spin
  whenever the kernel wakes the thread within ``margin``.
- ``SLEEP`` sleeps to the deadline: cheapest, and what ``cyclictest`` measures.

Every strategy returns a wake time >= the deadline (a sleep that returns early is
finished by spinning), so wake latency ``wake - scheduled`` is never negative.

Tick ``k`` is scheduled at ``t0 + k * period`` in integer ns, never by accumulating
``+= period`` in floats, so there is no drift or rounding over long flights.
"""

from __future__ import annotations

from numba import njit

from hil.core.clock import monotonic_ns, sleep_until_ns

SPIN = 0
HYBRID = 1
SLEEP = 2

STRATEGIES: dict[str, int] = {"spin": SPIN, "hybrid": HYBRID, "sleep": SLEEP}
STRATEGY_NAMES: dict[int, str] = {v: k for k, v in STRATEGIES.items()}


def strategy_code(name: str) -> int:
    """Config name (``spin``/``hybrid``/``sleep``) -> code passed to ``wait_until``."""
    try:
        return STRATEGIES[name]
    except KeyError:
        raise ValueError(f"unknown pacing strategy {name!r}; one of {sorted(STRATEGIES)}") from None


@njit(cache=True, nogil=True)
def tick_start_ns(t0_ns: int, k: int, period_ns: int) -> int:
    """Scheduled start of tick ``k``: ``t0 + k*period`` (exact integer ns)."""
    return t0_ns + k * period_ns


@njit(cache=True, nogil=True)
def first_tick_at_or_after(t0_ns: int, period_ns: int, now_ns: int) -> int:
    """Smallest ``k >= 0`` whose scheduled start is ``>= now_ns`` (ceil division)."""
    if now_ns <= t0_ns:
        return 0
    return (now_ns - t0_ns + period_ns - 1) // period_ns


@njit(cache=True, nogil=True)
def spin_until(deadline_ns: int) -> int:
    """Busy-read the clock until it reaches ``deadline_ns``; returns the wake time."""
    now = monotonic_ns()
    while now < deadline_ns:
        now = monotonic_ns()
    return now


@njit(cache=True, nogil=True)
def wait_until(deadline_ns: int, strategy: int, margin_ns: int) -> int:
    """Wait for ``deadline_ns`` with ``strategy``; returns the wake time (>= deadline).

    ``margin_ns`` is used by ``HYBRID`` only: how long before the deadline the
    sleep ends and the spin takes over (set it a bit above the sleep wake-up
    latency you see, e.g. 30-60 µs on a VM). An unknown strategy spins.
    """
    if strategy == SLEEP:
        sleep_until_ns(deadline_ns)
    elif strategy == HYBRID:
        wake_sleep = deadline_ns - margin_ns
        if wake_sleep > monotonic_ns():
            sleep_until_ns(wake_sleep)
    return spin_until(deadline_ns)

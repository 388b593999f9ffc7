"""The world-late judge (hil.rig.world_watch): every verdict and its statistics, on a
synthetic world progress counter (no process, no clock: the lag is computed from the
tick count and the wake time handed in)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.core.config import load_config
from hil.rig.world_watch import (
    RECENT_TICKS,
    VERDICT_GAP,
    VERDICT_OK,
    VERDICT_SUSTAINED,
    WW_LAG,
    WW_LAG_MAX,
    WW_RUN,
    lag_summary,
    watch_world,
    world_watch_new,
    world_watch_off,
    world_watch_rearm,
)
from hil.runtime.safety import CAUSE_NAMES, CAUSE_WORLD_LATE, SafetyConfig, detail_name

P = 100_000  # ns, the shipped 10 kHz period
DT = 1e-4
T0 = 10**12


def watch(**over: float):
    cfg = load_config(overrides=[f"safety.{k}={v}" for k, v in over.items()])
    return world_watch_new(np.zeros(1, np.int64), SafetyConfig.from_config(cfg), DT)


BASE = 1000  # the tests' tick 0 is the world's tick 1000: far from its start


def wake_of(k: int) -> int:
    return T0 + (BASE + k) * P


def run(ww, k0: int, k1: int, lag_ns: int) -> int:
    """Ticks k0..k1-1 with the world ``lag_ns`` behind: its counter shows the ticks it
    has executed by each wake. Returns the last verdict."""
    v = 0
    for k in range(k0, k1):
        now = wake_of(k)
        # world tick n is due at T0 + n*P + P/2: by ``now - lag`` it has run the ticks due
        ww.ticks[0] = max(0, (now - lag_ns - T0 - P // 2) // P + 1)
        v = watch_world(ww, T0, P, k, now)
    return v


def test_a_world_on_time_has_no_lag_and_no_verdict():
    ww = watch()
    assert run(ww, 0, 5000, 0) == VERDICT_OK
    assert ww.state[WW_LAG] == 0 and ww.state[WW_LAG_MAX] == 0


def test_the_lag_is_how_far_the_world_is_behind_now():
    ww = watch()
    run(ww, 0, 10, 3_000_000)
    assert ww.state[WW_LAG] == pytest.approx(3_000_000, abs=P)


def test_a_stopped_world_is_seen_while_it_is_stopped():
    """The counter does not move: the lag grows with the wall clock, past the gap bound
    at the first wake more than 20 ms after the world's last tick was due."""
    ww = watch()
    run(ww, 0, 100, 0)
    ww.ticks[0] = BASE + 100  # it ran its ticks up to our 99 and then stopped
    verdicts = [watch_world(ww, T0, P, k, wake_of(k)) for k in range(100, 400)]
    first = verdicts.index(VERDICT_GAP)
    lag_at_first = wake_of(100 + first) - (T0 + (BASE + 100) * P + P // 2)
    assert 20e6 < lag_at_first <= 20e6 + P


def test_a_gap_under_the_bound_and_shorter_than_the_window_passes():
    """A 15 ms stall: above the sustained 6 ms for 9 ms only, under the 20 ms gap."""
    ww = watch()
    run(ww, 0, 100, 0)
    ww.ticks[0] = BASE + 100
    v = [watch_world(ww, T0, P, k, wake_of(k)) for k in range(100, 250)]  # 15 ms stopped
    assert set(v) == {VERDICT_OK}
    assert run(ww, 250, 300, 0) == VERDICT_OK  # caught up
    assert ww.state[WW_RUN] == 0 and ww.state[WW_LAG_MAX] > 14e6


def test_a_sustained_lag_cuts_off_after_its_window_and_a_break_restarts_it():
    ww = watch()
    assert run(ww, 0, 999, 8_000_000) == VERDICT_OK  # 8 ms behind for 99.9 ms
    assert run(ww, 999, 1000, 0) == VERDICT_OK  # one tick on time: the run breaks
    assert run(ww, 1000, 1999, 8_000_000) == VERDICT_OK
    assert run(ww, 1999, 2001, 8_000_000) == VERDICT_SUSTAINED  # 100 ms without a break


def test_a_lag_at_the_sustained_bound_is_not_above_it():
    ww = watch()
    assert run(ww, 0, 5000, 6_000_000 - P) == VERDICT_OK


def test_the_first_verdict_stays_until_rearmed():
    ww = watch()
    run(ww, 0, 10, 25_000_000)
    assert run(ww, 10, 2000, 8_000_000) == VERDICT_GAP  # not replaced by the later one
    world_watch_rearm(ww.state)
    assert ww.state[WW_LAG_MAX] == 0
    assert run(ww, 2000, 2100, 0) == VERDICT_OK


def test_bounds_off_never_judge():
    for ww in (world_watch_off(),
               watch(world_late_max_s=0, world_late_sustained_for_s=0)):
        ww.ticks[0] = 0
        v = [watch_world(ww, T0, P, k, wake_of(k)) for k in range(0, 5000, 7)]
        assert set(v) == {VERDICT_OK}


def test_recent_is_the_newest_tenth_of_a_second():
    ww = watch()
    run(ww, 0, 10, 4_000_000)
    s = lag_summary(ww.state, DT)
    assert s["recent_max_ms"] == pytest.approx(4.0, abs=0.1)
    run(ww, 10, 10 + 3 * RECENT_TICKS, 0)
    s = lag_summary(ww.state, DT)
    assert s["recent_max_ms"] == 0.0 and s["max_ms"] == pytest.approx(4.0, abs=0.1)
    assert s["limits"] == {"max_lag_ms": 20.0, "sustained_ms": 6.0,
                           "sustained_for_ms": pytest.approx(100.0)}


def test_the_cause_reads_as_what_it_measured():
    assert CAUSE_NAMES[CAUSE_WORLD_LATE] == "world-late"
    assert detail_name(CAUSE_WORLD_LATE, 23_456) == "23.5 ms behind the wall clock"

"""Overrun accounting and every overload-policy transition, on synthetic timestamps."""

from __future__ import annotations

import pytest

from hil.rt import overload as O

P = 100_000  # 10 kHz period, ns


def tick(s, k: int, late_by: int, t0: int = 1_000_000, wake: int = 2_000) -> int:
    """Run tick k (scheduled t0 + k*P) that ends ``late_by`` ns after its deadline."""
    sched = t0 + k * P
    end = sched + P + late_by
    return O.overload_update(s, sched, sched + wake, end, P)


def test_on_time_ticks_continue_and_count() -> None:
    s = O.overload_new("skip", max_consecutive=3, rate_window=100, rate_limit=0.05)
    for k in range(50):
        assert tick(s, k, late_by=-10_000) == O.CONTINUE
        assert s[O.OV_ADVANCE] == 1
    summ = O.overload_summary(s)
    assert summ["ticks"] == 50 and summ["overruns"] == 0 and summ["skipped"] == 0
    assert summ["overrun_fraction"] == 0.0 and summ["cutoff"] == "none"
    assert summ["max_tet_us"] == pytest.approx((P - 10_000 - 2_000) / 1e3)


def test_ending_exactly_at_the_deadline_is_not_an_overrun() -> None:
    s = O.overload_new("skip")
    assert tick(s, 0, late_by=0) == O.CONTINUE
    assert s[O.OV_OVERRUNS] == 0
    assert tick(s, 1, late_by=1) == O.SKIP
    assert s[O.OV_OVERRUNS] == 1


@pytest.mark.parametrize(
    ("late_by", "skipped"),
    [(1, 1), (P - 1, 1), (P, 1), (P + 1, 2), (10 * P, 10), (10 * P + 5, 11)],
)
def test_skip_arithmetic_lands_on_the_first_boundary_at_or_after_the_end(
    late_by: int, skipped: int
) -> None:
    s = O.overload_new("skip")
    k, t0 = 7, 1_000_000
    assert tick(s, k, late_by, t0=t0) == O.SKIP
    assert s[O.OV_SKIPPED] == skipped
    adv = s[O.OV_ADVANCE]
    assert adv == 1 + skipped
    end = t0 + k * P + P + late_by
    nxt = t0 + (k + adv) * P
    assert nxt >= end > nxt - P  # first boundary at or after the end
    assert O.missed_boundaries(t0 + k * P, end, P) == skipped


def test_count_policy_never_skips() -> None:
    s = O.overload_new("count")
    assert tick(s, 0, late_by=5 * P) == O.CONTINUE
    assert s[O.OV_ADVANCE] == 1 and s[O.OV_SKIPPED] == 0 and s[O.OV_OVERRUNS] == 1


def test_consecutive_counter_resets_on_an_on_time_tick() -> None:
    s = O.overload_new("count", max_consecutive=0)
    for k in range(4):
        tick(s, k, late_by=10)
    assert s[O.OV_CONSEC] == 4
    tick(s, 4, late_by=-10)
    assert s[O.OV_CONSEC] == 0 and s[O.OV_MAX_CONSEC_SEEN] == 4 and s[O.OV_OVERRUNS] == 4


@pytest.mark.parametrize("policy", ["count", "skip"])
def test_cutoff_after_n_consecutive_overruns_latches(policy: str) -> None:
    s = O.overload_new(policy, max_consecutive=3)
    k = 0
    for expect_cut in (False, False, True):
        a = tick(s, k, late_by=10)
        assert (a == O.CUTOFF) == expect_cut
        k += s[O.OV_ADVANCE]
    summ = O.overload_summary(s)
    assert summ["cutoff"] == "consecutive_overruns" and summ["cutoff_tick"] == 3
    # latched: even an on-time tick returns CUTOFF and is not counted
    assert tick(s, k, late_by=-50_000) == O.CUTOFF
    assert s[O.OV_TICKS] == 3
    O.overload_reset(s)  # explicit re-arm keeps the parameters
    assert tick(s, 0, late_by=-50_000) == O.CONTINUE
    assert s[O.OV_MAX_CONSEC] == 3


def test_two_overruns_separated_by_an_on_time_tick_do_not_cut_off() -> None:
    s = O.overload_new("skip", max_consecutive=2)
    assert tick(s, 0, 10) == O.SKIP
    assert tick(s, 2, -10) == O.CONTINUE
    assert tick(s, 3, 10) == O.SKIP
    assert O.overload_summary(s)["cutoff"] == "none"


def test_rate_cutoff_over_a_sliding_window() -> None:
    # window 100 ticks, limit 5 % -> cut off at the 6th missed deadline in 100 ticks
    s = O.overload_new("count", max_consecutive=0, rate_window=100, rate_limit=0.05)
    assert s[O.OV_RATE_MAX] == 5
    k = 0
    for i in range(5):  # 5 isolated overruns, 10 ticks apart: at the limit, not above
        assert tick(s, k, 10) == O.CONTINUE, i
        k += 1
        for _ in range(9):
            assert tick(s, k, -10) == O.CONTINUE
            k += 1
    assert s[O.OV_WIN_COUNT] == 5
    assert tick(s, k, 10) == O.CUTOFF
    assert O.overload_summary(s)["cutoff"] == "overrun_rate"


def test_rate_window_forgets_old_overruns() -> None:
    s = O.overload_new("count", rate_window=10, rate_limit=0.2)  # > 2 in 10 ticks
    k = 0
    for _ in range(50):  # one overrun every 5 ticks = 2 per window: never above
        assert tick(s, k, 10) == O.CONTINUE
        k += 1
        for _ in range(4):
            assert tick(s, k, -10) == O.CONTINUE
            k += 1
        assert s[O.OV_WIN_COUNT] <= 2
    assert O.overload_summary(s)["cutoff"] == "none"


def test_skipped_ticks_count_as_missed_deadlines_in_the_rate_window() -> None:
    s = O.overload_new("skip", rate_window=1000, rate_limit=0.01)  # > 10 in 1000
    assert tick(s, 0, late_by=5 * P + 1) == O.SKIP  # 1 overrun + 6 skipped = 7
    assert s[O.OV_WIN_COUNT] == 7
    k = int(s[O.OV_ADVANCE])
    assert tick(s, k, late_by=3 * P + 1) == O.CUTOFF  # 7 + 1 + 4 = 12 > 10
    summ = O.overload_summary(s)
    assert summ["cutoff"] == "overrun_rate"
    assert summ["overruns"] == 2 and summ["skipped"] == 10
    assert summ["overrun_fraction"] == pytest.approx(12 / 12)


def test_a_stall_longer_than_the_window_saturates_it() -> None:
    s = O.overload_new("skip", rate_window=10, rate_limit=1.0)  # never above 10/10
    assert tick(s, 0, late_by=1_000 * P) == O.SKIP
    assert s[O.OV_WIN_COUNT] == 10 and s[O.OV_SKIPPED] == 1_000


def test_overrun_fraction_counts_missed_deadlines_per_scheduled_tick() -> None:
    s = O.overload_new("skip")
    k = 0
    for i in range(1000):
        tick(s, k, late_by=P + 1 if i == 500 else -1)  # one overrun skipping 2 ticks
        k += s[O.OV_ADVANCE]
    summ = O.overload_summary(s)
    assert summ["ticks"] == 1000 and summ["overruns"] == 1 and summ["skipped"] == 2
    assert summ["overrun_fraction"] == pytest.approx(3 / 1002)
    assert k == 1002


def test_invalid_parameters_are_rejected() -> None:
    with pytest.raises(ValueError, match="unknown overload policy"):
        O.overload_new("drop")
    with pytest.raises(ValueError):
        O.overload_new("skip", rate_window=10, rate_limit=1.5)
    with pytest.raises(ValueError):
        O.overload_new("skip", max_consecutive=-1)

"""Overrun accounting and every transition of the overload rule, on synthetic timestamps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core import overload as O

P = 100_000  # 10 kHz period, ns


def tick(s, k: int, late_by: int, t0: int = 1_000_000, wake: int = 2_000) -> int:
    """Run tick k (scheduled t0 + k*P) that ends ``late_by`` ns after its deadline."""
    sched = t0 + k * P
    end = sched + P + late_by
    return O.overload_update(s, sched, sched + wake, end, P)


def test_on_time_ticks_continue_and_count() -> None:
    s = O.overload_new("skip", max_hold_ns=3 * P, window=100, error_max=0.05)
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
    s = O.overload_new("count")
    for k in range(4):
        tick(s, k, late_by=10)
    assert s[O.OV_CONSEC] == 4
    tick(s, 4, late_by=-10)
    assert s[O.OV_CONSEC] == 0 and s[O.OV_MAX_CONSEC_SEEN] == 4 and s[O.OV_OVERRUNS] == 4


@pytest.mark.parametrize(("late_by", "cut"), [(9 * P, False), (9 * P + 1, True)])
def test_hold_rule_cuts_off_one_stall_longer_than_the_limit(late_by: int, cut: bool) -> None:
    # limit 10 periods; tick 0 writes at its deadline, tick 1 at 2P + late_by: a gap of
    # P + late_by between the two DAC writes
    s = O.overload_new("skip", max_hold_ns=10 * P)
    assert tick(s, 0, late_by=0) == O.CONTINUE
    a = tick(s, 1, late_by=late_by)
    assert (a == O.CUTOFF) == cut
    summ = O.overload_summary(s)
    assert summ["cutoff"] == ("max_hold" if cut else "none")
    assert summ["max_hold_ms"] == pytest.approx((P + late_by) / 1e6)
    assert summ["limits"]["max_hold_ms"] == pytest.approx(1.0)


@pytest.mark.parametrize("policy", ["count", "skip"])
def test_a_latched_cutoff_stays_latched_and_counts_nothing(policy: str) -> None:
    s = O.overload_new(policy, max_hold_ns=3 * P)
    tick(s, 0, late_by=0)
    assert tick(s, 1, late_by=3 * P) == O.CUTOFF
    summ = O.overload_summary(s)
    assert summ["cutoff"] == "max_hold" and summ["cutoff_tick"] == 2
    assert tick(s, 9, late_by=-50_000) == O.CUTOFF  # even on time
    assert s[O.OV_TICKS] == 2


def test_rearm_clears_the_judgement_and_keeps_the_counts() -> None:
    s = O.overload_new("skip", max_hold_ns=2 * P, window=100, error_max=0.5)
    tick(s, 0, 0)
    assert tick(s, 1, 2 * P) == O.CUTOFF
    O.overload_rearm(s)
    summ = O.overload_summary(s)
    assert summ["cutoff"] == "none" and summ["overruns"] == 1 and summ["rearms"] == 1
    assert s[O.OV_WIN_SUM] == 0
    assert tick(s, 5, -10) == O.CONTINUE  # judged afresh: no gap from before the re-arm
    O.overload_reset(s)  # reset also forgets the counts, keeps the parameters
    assert O.overload_summary(s)["overruns"] == 0 and s[O.OV_MAX_HOLD] == 2 * P


def test_the_hold_across_a_rearm_is_reported_in_the_new_stretch_not_judged() -> None:
    """The daemon re-arms the rule when it takes a take-off's reference: a stall just
    before it (the DAC held the idle drive's last sample, the amplifier may have
    tripped) belongs to the flight's figures, but it is not the flight's to cut off."""
    s = O.overload_new("skip", max_hold_ns=2 * P)
    tick(s, 0, 0)
    O.overload_rearm(s)
    assert tick(s, 6, -10) == O.CONTINUE  # 6 periods after the last write: not judged
    assert O.overload_summary(s)["max_hold_ms"] == pytest.approx(6 * P / 1e6, rel=1e-3)
    assert tick(s, 7, -10) == O.CONTINUE  # from here holds are judged as ever
    assert tick(s, 10, -10) == O.CUTOFF  # a 3-period hold inside the stretch is judged


def test_two_late_ticks_separated_by_an_on_time_tick_are_two_short_holds() -> None:
    s = O.overload_new("skip", max_hold_ns=2 * P)
    assert tick(s, 0, 10) == O.SKIP
    assert tick(s, 2, -10) == O.CONTINUE  # gap 2P - 20
    assert tick(s, 3, 10) == O.SKIP  # gap P + 20
    assert O.overload_summary(s)["cutoff"] == "none"


def test_lag_is_charged_per_period_midpoint_before_the_write() -> None:
    s = O.overload_new("count", window=1000, error_max=1.0)
    tick(s, 0, -P + 3_000)  # on time: written 3 us into its period
    tick(s, 1, -P + 3_000)
    assert s[O.OV_WIN_SUM] == 0
    tick(s, 2, -P // 2 + 1_000)  # woke late, written after its own midpoint: lag 1
    assert s[O.OV_WIN_SUM] == 1
    tick(s, 3, 10)  # ended just after its deadline: period 3 still showed sample 2
    assert s[O.OV_WIN_SUM] == 2
    tick(s, 4, -P + 3_000)  # count policy: caught up before period 4's midpoint
    assert s[O.OV_WIN_SUM] == 2
    s2 = O.overload_new("skip", window=1000, error_max=1.0)
    tick(s2, 0, -P + 3_000)
    tick(s2, 1, late_by=4 * P + 1)  # written 5P + 1 after its start: periods 1..5 lag 1..5
    assert s2[O.OV_WIN_SUM] == 15 and s2[O.OV_ADVANCE] == 6
    tick(s2, 7, -P + 3_000)  # the skipped period 6 still showed sample 1: lag 5
    assert s2[O.OV_WIN_SUM] == 20 and O.overload_summary(s2)["max_lag_ticks"] == 5


def test_isolated_lags_within_the_limit_never_cut_off_and_the_window_forgets() -> None:
    step = 2 * math.pi / 83
    s = O.overload_new("count", window=100, error_max=0.05, phase_step=step)
    lim = int(s[O.OV_SUM_MAX])
    assert lim == math.floor(0.05 * 100 / step)  # 65 lagged periods per 100
    k = 0
    for _ in range(50):  # every other tick written after its midpoint: 50 per window
        assert tick(s, k, -P // 2 + 1_000) == O.CONTINUE
        assert tick(s, k + 1, -P + 3_000) == O.CONTINUE
        k += 2
    assert s[O.OV_WIN_SUM] == 50 <= lim
    for _ in range(200):  # the window slides: on-time ticks push the lags out
        tick(s, k, -P + 3_000)
        k += 1
    assert s[O.OV_WIN_SUM] == 0
    cut = False
    for _ in range(40):  # stalls of 3 periods (lag 1+2+3, then 3 for the skipped one)
        cut = cut or tick(s, k, 2 * P + 1) == O.CUTOFF
        k += int(s[O.OV_ADVANCE])
        cut = cut or tick(s, k, -P + 3_000) == O.CUTOFF
        k += 1
    assert cut and O.overload_summary(s)["cutoff"] == "waveform_error"


def test_a_stall_longer_than_the_window_keeps_only_its_newest_lags() -> None:
    s = O.overload_new("skip", window=10, error_max=1.0)
    tick(s, 0, -P + 3_000)
    assert tick(s, 1, late_by=1_000 * P) == O.CUTOFF  # lags up to 1001 >> limit
    assert s[O.OV_SKIPPED] == 1_000
    assert s[O.OV_WIN_SUM] == sum(range(992, 1002))


def test_xpc_count_rule_halts_after_n_overruns_since_armed() -> None:
    s = O.overload_new("skip", max_count=3)
    k = 0
    for i in range(3):
        a = tick(s, k, 10)
        k += s[O.OV_ADVANCE]
        tick(s, k, -10)
        k += 1
        assert (a == O.CUTOFF) == (i == 2)
    assert O.overload_summary(s)["cutoff"] == "overrun_count"


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_waveform_error_metric_matches_a_lagged_sinusoid(seed: int) -> None:
    """The metric against the real thing: a wingbeat-rate sinusoid sampled at 10 kHz,
    with random stalls of 1-8 periods (skip policy), output as the DAC would output it
    at each period's midpoint; the windowed fundamental's error is compared with what
    the rule computed from the same tick timings."""
    rng = np.random.default_rng(seed)
    n_per, window = 83, 1000
    step = 2 * math.pi / n_per
    s = O.overload_new("skip", window=window + 50, error_max=1.0, phase_step=step)
    phase0 = rng.uniform(0, 2 * math.pi)
    t0 = 1_000_000
    writes = []  # (write time, sample index)
    k = 0
    while k < window:
        late = (int(rng.integers(0, 8)) * P + 1) if rng.random() < 0.03 else -P + 3_000
        end = t0 + k * P + P + late
        writes.append((end, k))
        O.overload_update(s, t0 + k * P, t0 + k * P, end, P)
        k += int(s[O.OV_ADVANCE])
    out = np.empty(window)
    j, cur = 0, -1
    for b in range(window):
        mid = t0 + b * P + P // 2
        while j < len(writes) and writes[j][0] <= mid:
            cur = writes[j][1]
            j += 1
        out[b] = math.sin(step * cur + phase0)
    t = np.arange(window)
    true = np.sin(step * t + phase0)
    basis = np.exp(-1j * (step * t + phase0))
    err = abs(2 / window * np.sum((out - true) * basis))
    metric = step * float(s[O.OV_WIN_SUM]) / window
    assert s[O.OV_SKIPPED] > 30
    assert 0.6 * metric < err < 1.4 * metric, (err, metric)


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


def test_defaults_from_the_shipped_config() -> None:
    from hil.core.config import load_config

    cfg = load_config()
    s = O.overload_from_config(cfg)
    lim = O.overload_summary(s)["limits"]
    assert s[O.OV_POLICY] == O.POLICY_SKIP
    assert lim["window_ms"] == pytest.approx(1e3 * cfg["executive"]["overload_window_s"])
    assert lim["max_hold_ms"] == pytest.approx(1e3 * cfg["executive"]["overload_max_hold_s"])
    assert lim["waveform_error"] == pytest.approx(cfg["executive"]["overload_waveform_error"],
                                                  rel=0.01)
    assert O.waveform_phase_step(120.0, 1e-4) == pytest.approx(2 * math.pi / 83)


def test_invalid_parameters_are_rejected() -> None:
    with pytest.raises(ValueError, match="unknown overload policy"):
        O.overload_new("drop")
    with pytest.raises(ValueError):
        O.overload_new("skip", window=10, error_max=1.5)
    with pytest.raises(ValueError):
        O.overload_new("skip", max_hold_ns=-1)
    with pytest.raises(ValueError, match="window"):
        O.overload_new("skip", window=O.MAX_WINDOW + 1)
    with pytest.raises(ValueError):
        O.overload_new("skip", window=10, error_max=0.1, phase_step=0.0)


def test_a_late_first_tick_is_a_hold_from_t0() -> None:
    """Before the first write the DAC holds the sample written before t0, and the world
    (a real amplifier's watchdog too) counts from t0: a first tick that ends 6 ms after
    t0 held it 6 ms, and the 4 ms hold rule says so (it used to go unmeasured, so a
    machine that stalled the loop's start tripped the amplifier with no stall shown)."""
    t0 = 1_000_000
    s = O.overload_new("skip", max_hold_ns=40 * P)
    O.overload_start(s, t0, P)
    assert tick(s, 0, late_by=6_000_000 - P, t0=t0) == O.CUTOFF
    summ = O.overload_summary(s)
    assert summ["cutoff"] == "max_hold" and summ["max_hold_ms"] == pytest.approx(6.0)
    unstarted = O.overload_new("skip", max_hold_ns=40 * P)
    assert tick(unstarted, 0, late_by=6_000_000 - P, t0=t0) != O.CUTOFF  # the old blind spot


@pytest.mark.parametrize("lates", [[-10_000] * 300, [-10_000, 30_000, 250_000, -5_000] * 60,
                                   [3 * P] + [-10_000] * 200])
def test_starting_from_t0_accounts_the_lag_exactly_as_an_unstarted_rule(lates) -> None:
    """The start changes the hold alone: every lag and window figure matches."""
    t0 = 7 * P + 1_000_000
    a = O.overload_new("skip", window=100, error_max=0.5)
    b = O.overload_new("skip", window=100, error_max=0.5)
    O.overload_start(b, t0, P)
    k = 0
    for late in lates:
        ra, rb = tick(a, k, late, t0=t0), tick(b, k, late, t0=t0)
        assert ra == rb
        k += int(a[O.OV_ADVANCE])
    same = [i for i in range(a.shape[0]) if i not in (O.OV_MAX_HOLD_SEEN, O.OV_HOLD_NS)]
    assert np.array_equal(a[same], b[same])
    assert b[O.OV_MAX_HOLD_SEEN] >= a[O.OV_MAX_HOLD_SEEN]


def test_a_device_that_keeps_the_waveform_is_judged_by_its_pause_tolerance() -> None:
    """A sample-per-tick DAC keeps the half-wingbeat hold and the waveform-error limit;
    a backend whose device makes the waveform itself (the CAN board, NI write-ahead)
    is judged by how long it rides through, and late ticks shift no waveform."""
    from hil.core.config import load_config

    cfg = load_config()
    per_tick = O.overload_summary(O.overload_from_config(cfg))["limits"]
    assert per_tick["max_hold_ms"] == pytest.approx(4.0) and per_tick["waveform_error"]
    device = O.overload_summary(O.overload_from_config(cfg, 0.015))["limits"]
    assert device["max_hold_ms"] == pytest.approx(15.0) and not device["waveform_error"]
    s = O.overload_from_config(cfg, 0.015)
    tick(s, 0, 0)
    assert tick(s, 100, -10) == O.CONTINUE  # a 10 ms hold: ridden through
    assert tick(s, 300, -10) == O.CUTOFF  # a 20 ms one: past the device's tolerance

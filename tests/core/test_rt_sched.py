"""Scheduling set-up reports what it did, fails gracefully, and restores."""

from __future__ import annotations

import gc
import os
from pathlib import Path

from hil.core.sched import RealtimeSetup, read_rt_throttling, throttle_warning


def test_affinity_to_a_nonexistent_cpu_is_reported_not_raised() -> None:
    before = os.sched_getaffinity(0)
    setup = RealtimeSetup(cpus=[4095])
    rep = setup.apply()
    assert rep["affinity"]["applied"] is False
    assert "Error" in rep["affinity"]["error"]
    assert any("affinity not applied" in w for w in rep["warnings"])
    setup.restore()
    assert os.sched_getaffinity(0) == before


def test_affinity_applies_and_restores() -> None:
    before = os.sched_getaffinity(0)
    cpu = min(before)
    with RealtimeSetup(cpus=[cpu]) as rep:
        assert rep["affinity"]["applied"] is True
        assert os.sched_getaffinity(0) == {cpu}
    assert os.sched_getaffinity(0) == before


def test_fifo_priority_out_of_range_is_reported() -> None:
    before = os.sched_getscheduler(0)
    rep = RealtimeSetup(fifo_priority=1000).apply()
    assert rep["fifo"]["applied"] is False and "priority must be in" in rep["fifo"]["error"]
    assert os.sched_getscheduler(0) == before


def test_fifo_applies_or_reports_and_always_restores() -> None:
    # no spinning here: set FIFO, check, restore at once
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    setup = RealtimeSetup(fifo_priority=10, strategy="sleep")
    try:
        rep = setup.apply()
        if rep["fifo"]["applied"]:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        else:
            assert rep["fifo"]["error"]
    finally:
        setup.restore()
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_gc_freeze_and_restore() -> None:
    assert gc.isenabled()
    setup = RealtimeSetup(freeze_gc=True)
    rep = setup.apply()
    try:
        assert rep["gc"]["applied"] and not gc.isenabled()
        assert gc.get_freeze_count() > 0
    finally:
        out = setup.restore()
    assert out == {"gc": "restored"}
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert setup.restore() == {}  # idempotent


def test_mlockall_reports_either_way() -> None:
    setup = RealtimeSetup(lock_memory=True)
    try:
        rep = setup.apply()
        assert isinstance(rep["mlockall"]["applied"], bool)
        if not rep["mlockall"]["applied"]:
            assert rep["mlockall"]["error"]
    finally:
        setup.restore()


def test_read_rt_throttling_from_files(tmp_path: Path) -> None:
    rt, per = tmp_path / "rt", tmp_path / "per"
    rt.write_text("950000\n")
    per.write_text("1000000\n")
    t = read_rt_throttling(rt, per)
    assert t["throttled"] is True and t["rt_share"] == 0.95
    rt.write_text("-1\n")
    assert read_rt_throttling(rt, per)["throttled"] is False
    missing = read_rt_throttling(tmp_path / "nope", per)
    assert missing["throttled"] is None and "error" in missing


def test_throttle_warning_only_for_spinning_under_fifo() -> None:
    thr = {"runtime_us": 950000, "period_us": 1000000, "throttled": True, "rt_share": 0.95}
    assert "spin pacing under SCHED_FIFO" in throttle_warning(thr, True, "spin")
    assert throttle_warning(thr, False, "spin") is None
    assert throttle_warning(thr, True, "sleep") is None
    assert throttle_warning(thr, True, "hybrid", margin_ns=20_000, period_ns=100_000) is None
    assert throttle_warning(thr, True, "hybrid", margin_ns=90_000, period_ns=100_000)
    off = {"runtime_us": -1, "period_us": 1000000, "throttled": False}
    assert throttle_warning(off, True, "spin") is None


def test_warning_in_apply_report_when_spin_and_fifo(tmp_path: Path) -> None:
    setup = RealtimeSetup(fifo_priority=10, strategy="spin")
    try:
        rep = setup.apply()  # nothing spins here; only the report is checked
    finally:
        setup.restore()
    thr = rep["rt_throttling"]
    if rep["fifo"]["applied"] and thr["throttled"]:
        assert any("SCHED_FIFO" in w for w in rep["warnings"])


def test_timer_slack_applies_and_restores() -> None:
    from hil.core.sched import get_timer_slack_ns

    before = get_timer_slack_ns()
    with RealtimeSetup(timer_slack_ns=1) as rep:
        assert rep["timer_slack"]["applied"] is True
        assert get_timer_slack_ns() == 1
    assert get_timer_slack_ns() == before


def test_invalid_timer_slack_is_reported() -> None:
    rep = RealtimeSetup(timer_slack_ns=0).apply()
    assert rep["timer_slack"]["applied"] is False and "ValueError" in rep["timer_slack"]["error"]

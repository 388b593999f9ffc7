"""The take-off judge (hil.daemon.takeoff_watch): every state and transition."""

from __future__ import annotations

import pytest

from hil.daemon.takeoff_watch import LIFTOFF_M, MARGIN_S, REACHED_M, TakeoffWatch

DT = 1e-4


def watch() -> TakeoffWatch:
    # the daemon's take-off to 10 cm: 0.6 s of bias, 1.0 s of climb
    return TakeoffWatch(0.10, 0.0, k0=1000, dt=DT, before_s=0.6, climb_s=1.0)


def tick(t: float) -> int:
    return 1000 + round(t / DT)


def test_climbing_then_reached_within_a_centimetre():
    w = watch()
    assert w.update(tick(0.5), 0.0) is None and w.state == "climbing"
    assert w.update(tick(0.8), 0.02) is None and w.lifted_s == pytest.approx(0.8)
    assert w.update(tick(1.6), 0.10 - REACHED_M + 1e-4) == "reached"
    assert w.reached_s == pytest.approx(1.6) and w.why is None


def test_not_off_the_pad_after_the_settling_and_the_margin():
    w = watch()
    assert w.update(tick(0.6 + MARGIN_S - 0.01), LIFTOFF_M / 2) is None
    assert w.update(tick(0.6 + MARGIN_S + 0.01), LIFTOFF_M / 2) == "failed"
    assert w.why.startswith("not off the pad 1.61 s after the command")


def test_off_the_pad_but_short_of_the_height_by_the_planned_end_and_the_margin():
    w = watch()
    w.update(tick(1.0), 0.03)  # lifted
    assert w.update(tick(2.59), 0.059) is None
    assert w.update(tick(2.61), 0.059) == "failed"
    assert "not within 1 cm of 0.100 m 2.61 s after the command" in w.why
    assert "z 0.059 m" in w.why


def test_a_verdict_is_given_once_and_stays():
    w = watch()
    w.update(tick(1.0), 0.03)
    assert w.update(tick(3.0), 0.05) == "failed"
    assert w.update(tick(3.1), 0.10) is None and w.state == "failed"
    r = watch()
    assert r.update(tick(1.6), 0.10) == "reached"
    assert r.update(tick(9.0), 0.0) is None and r.state == "reached"


def test_ended_before_a_verdict_gives_none():
    w = watch()
    w.update(tick(0.3), 0.0)
    w.end()
    assert w.state == "ended" and w.update(tick(5.0), 0.0) is None
    r = watch()
    r.update(tick(1.6), 0.10)
    r.end()  # a verdict stays after the flight moves on
    assert r.state == "reached"


def test_as_dict_names_the_plan_and_the_outcome():
    w = watch()
    w.update(tick(2.0), 0.0)
    d = w.as_dict()
    assert d["state"] == "failed" and d["lifted_s"] is None
    assert d["liftoff_by_s"] == pytest.approx(1.6) and d["reach_by_s"] == pytest.approx(2.6)

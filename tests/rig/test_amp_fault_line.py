"""The amplifier's trip reaches the runtime and cuts off in the first tick it runs."""

from __future__ import annotations

from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight

DT = load_config()["sim"]["dt_s"]


# The overload rule cuts a 6 ms stall off first, by design (its 4 ms hold limit is under
# the amplifier's 5 ms watchdog). Its limits are raised here so that what is tested is
# the amplifier's own line: the case of a starvation the rule does not judge (the
# daemon idling between flights, where late ticks drive nothing).
QUIET_RULE = ["executive.overload_max_hold_s=0.010", "executive.overload_waveform_error=1.0"]


def test_a_stall_that_trips_the_amplifier_cuts_off_as_soon_as_the_runtime_runs():
    """The starved amplifier trips at 5 ms of a 6 ms stall, and the first tick after
    the stall cuts off for driver-error (it used to fly on into dead outputs until the
    tracking check fired, 0.4-0.7 s later)."""
    cfg = load_config(overrides=QUIET_RULE)
    res = fly(cfg, load_flight("hover"), None, duration_s=1.0, injections=["stall@0.5:ticks=60"])
    c = res.summary["cutoff"]
    assert c is not None and c["cause"] == "driver-error", c
    # the first tick the runtime runs after the stall (0.5 s + 60 ticks)
    assert abs(c["t_s"] - (0.5 + 60 * DT)) <= 2 * DT, c
    assert res.summary["world_outputs_safe"]["outputs_safe"], res.summary["world_outputs_safe"]


def test_a_short_stall_does_not_trip_it():
    cfg = load_config(overrides=QUIET_RULE)
    res = fly(cfg, load_flight("hover"), None, duration_s=1.0, injections=["stall@0.5:ticks=30"])
    assert res.summary["cutoff"] is None, res.summary["cutoff"]

"""The amplifier's fault line: a watchdog trip reaches the runtime through the DAC
ring's driver-health word and cuts off in the tick it is seen; the driver's
clear_fault (an operator's reset) clears the board's latch."""

from __future__ import annotations

import numpy as np

from drivers.dac import ring as R
from firmware_sim.amplifier import (
    AS_REPORTED,
    AS_TRIPPED,
    amp_fault_line,
    amp_step,
    amplifier_params_from_config,
    init_amplifier_state,
)
from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight

CFG = load_config()
DT = CFG["sim"]["dt_s"]


def test_trip_raises_the_bit_once_and_a_cleared_bit_resets_the_latch():
    p, s = amplifier_params_from_config(CFG), init_amplifier_state(3)
    ring = R.new_ring(3, 16, [0, 0, 0])
    codes, out = np.array([30000, 30000, 30000], np.int64), np.zeros(3)
    amp_step(p, s, codes, 1, out)
    wd = round(CFG["amplifier"]["watchdog_timeout_s"] / DT)
    for k in range(wd + 3):  # starved: no fresh update
        amp_step(p, s, codes, 0, out)
        amp_fault_line(s, ring)
        if k < wd - 1:
            assert ring[R.H_DRIVER_ERROR] == 0, k  # not before the watchdog time
    assert s[AS_TRIPPED] == 1 and ring[R.H_DRIVER_ERROR] == R.ERR_AMP_TRIPPED
    ring[R.H_DRIVER_ERROR] |= 1 << 2  # another fault bit of the backend's: kept
    amp_fault_line(s, ring)
    assert ring[R.H_DRIVER_ERROR] == R.ERR_AMP_TRIPPED | (1 << 2)
    ring[R.H_DRIVER_ERROR] = 0  # the driver's clear_fault
    amp_fault_line(s, ring)
    assert s[AS_TRIPPED] == 0 and s[AS_REPORTED] == 0 and ring[R.H_DRIVER_ERROR] == 0
    amp_step(p, s, codes, 1, out)  # fed again: no new trip
    amp_fault_line(s, ring)
    assert ring[R.H_DRIVER_ERROR] == 0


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

"""The amplifier's fault line: a watchdog trip raises a bit in the DAC ring's
driver-health word once; the driver's clear_fault (an operator's reset) clears the
board's latch. (The runtime's side: tests/rig/test_amp_fault_line.py.)"""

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

"""The amplifier board's compiled state and synthesis: what its firmware computes.

The board's parameters (``BP_*``) and state (``B_*``) are flat float64 arrays; a valid
setpoint is applied by :func:`board_apply`, samples are made by :func:`board_synth` (the
waveform function the runtime's drive calls too), ARM by :func:`board_arm`. The
real-time mailbox (``MB_*``) is how the board's Python side (its bus and state machine,
``firmware_sim.can_board``) talks to its compiled clock thread (``firmware_sim.board_clock``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac import ring
from drivers.dac import waveform as WF
from drivers.dac.waveform import synth_sample
from hil.core.fields import Layout

# ---- board parameters (float64): the waveform's block (drivers.dac.waveform) first ----
BOARD_PARAMS = Layout("BP_", (
    *WF.WAVEFORM_TABLE,  # nper, vb, slew_tick, gain, dac_lo, dac_hi, code_max
    ("bias_slew_tick", 1),
    ("wd_ticks", 1),
    ("interp", 1),
))
BP_NPER = BOARD_PARAMS.NPER
BP_VB = BOARD_PARAMS.VB
BP_SLEW_TICK = BOARD_PARAMS.SLEW_TICK
BP_GAIN = BOARD_PARAMS.GAIN
BP_DAC_LO = BOARD_PARAMS.DAC_LO
BP_DAC_HI = BOARD_PARAMS.DAC_HI
BP_CODE_MAX = BOARD_PARAMS.CODE_MAX
BP_BIAS_SLEW_TICK = BOARD_PARAMS.BIAS_SLEW_TICK
BP_WD_TICKS = BOARD_PARAMS.WD_TICKS
BP_INTERP = BOARD_PARAMS.INTERP
BP_LEN = BOARD_PARAMS.size

# ---- board state (float64) ------------------------------------------------------------
BOARD_STATE = Layout("B_", (
    ("k", 1, "samples synthesised so far (the board's clock)"),
    ("armed", 1),
    ("since", 1, "samples since the last valid setpoint"),
    ("tripped", 1, "watchdog tripped (latched until CLEAR_FAULT)"),
    ("cur", 5, "V_amp, u_roll, u_pitch, u_yaw, bias (interpolated setpoint)"),
    ("tgt", 5, "the latest valid setpoint"),
    ("step", 5, "per-sample interpolation step"),
    ("remain", 1, "interpolation samples left"),
    ("vl", 1, "last left / right signal volts (slew limit)"),
    ("vr", 1),
    ("bias", 1, "bias volts actually output (slew-limited toward B_CUR + 4)"),
))
B_K = BOARD_STATE.K
B_ARMED = BOARD_STATE.ARMED
B_SINCE = BOARD_STATE.SINCE
B_TRIPPED = BOARD_STATE.TRIPPED
B_CUR = BOARD_STATE.CUR
B_TGT = BOARD_STATE.TGT
B_STEP = BOARD_STATE.STEP
B_REMAIN = BOARD_STATE.REMAIN
B_VL = BOARD_STATE.VL
B_VR = BOARD_STATE.VR
B_BIAS = BOARD_STATE.BIAS
B_LEN = BOARD_STATE.size


@njit(cache=True)
def board_apply(bs: np.ndarray, values: np.ndarray, interp: int) -> None:
    """A valid setpoint: ramp to ``values`` over ``interp`` samples, feed the watchdog."""
    for i in range(5):
        bs[B_TGT + i] = values[i]
        bs[B_STEP + i] = (values[i] - bs[B_CUR + i]) / interp
    bs[B_REMAIN] = interp
    bs[B_SINCE] = 0.0


@njit(cache=True)
def board_synth(bp: np.ndarray, bs: np.ndarray, n: int, out: np.ndarray,
                codes: np.ndarray) -> int:
    """Synthesise ``n`` samples into ring ``out``; returns 1 if the watchdog tripped.

    Each sample is ``drivers.dac.waveform.synth_sample`` -- the runtime's drive calls the
    same function -- at the board's own phase ``k mod N`` with the interpolated setpoint
    and the slew-limited bias; the clamp flags it returns have no one to go to here.
    """
    tripped = 0
    nper = np.int64(bp[WF.WF_NPER])
    db = bp[BP_BIAS_SLEW_TICK]
    for _ in range(n):
        k = np.int64(bs[B_K])
        bs[B_K] += 1.0
        if bs[B_ARMED] == 0.0:
            continue
        bs[B_SINCE] += 1.0
        if bs[B_SINCE] > bp[BP_WD_TICKS]:
            bs[B_TRIPPED] = 1.0
            bs[B_ARMED] = 0.0
            ring.write_safe(out, k)
            tripped = 1
            continue
        # setpoint interpolation
        if bs[B_REMAIN] > 0.0:
            bs[B_REMAIN] -= 1.0
            for i in range(5):
                if bs[B_REMAIN] > 0.0:
                    bs[B_CUR + i] += bs[B_STEP + i]
                else:
                    bs[B_CUR + i] = bs[B_TGT + i]
        b = bs[B_BIAS]
        bt = bs[B_CUR + 4]
        if bt > b + db:
            b += db
        elif bt < b - db:
            b -= db
        else:
            b = bt
        bs[B_BIAS] = b
        _, vl, vr, cb, cl, cr = synth_sample(bp, k % nper, b, bs[B_CUR], bs[B_CUR + 1],
                                             bs[B_CUR + 2], bs[B_CUR + 3], bs[B_VL], bs[B_VR])
        bs[B_VL] = vl
        bs[B_VR] = vr
        codes[WF.CH_BIAS] = cb
        codes[WF.CH_LEFT] = cl
        codes[WF.CH_RIGHT] = cr
        ring.dac_write(out, codes, k)
    return tripped


# ---- real-time mailbox (float64): Python (bus side) -> the compiled paced loop ---------
MAILBOX = Layout("MB_", (
    ("seq", 1, "seqlock: odd while the bus side writes the setpoint"),
    ("values", 5, "the latest valid setpoint"),
    ("cmd", 1, "command word: 1 arm, 2 disarm (the loop performs it and clears it)"),
    ("stop", 1),
    ("trips", 1, "loop: watchdog trips seen"),
    ("k", 1, "loop: samples synthesised"),
    ("skipped", 1, "loop: samples a late wake made late (caught up, as the firmware's "
                   "own clock made them)"),
    ("max_skip", 1, "loop: the most samples one late wake caught up (the thread's stall)"),
    ("arrived", 1, "CLOCK_MONOTONIC ns the bus side handed the latest setpoint over"),
    ("air", 1, "simulation: 1 = the next ARM starts airborne on MB_AIR_VALUES"),
    ("air_values", 5, "the prerolled setpoint an airborne ARM starts on (quantised)"),
    ("t0", 1, "the flight's t0, CLOCK_MONOTONIC ns: a clock started without one waits "
              "for it"),
), size=32)
MB_SEQ = MAILBOX.SEQ
MB_VALUES = MAILBOX.VALUES
MB_CMD = MAILBOX.CMD
MB_STOP = MAILBOX.STOP
MB_TRIPS = MAILBOX.TRIPS
MB_K = MAILBOX.K
MB_SKIPPED = MAILBOX.SKIPPED
MB_MAX_SKIP = MAILBOX.MAX_SKIP
MB_ARRIVED = MAILBOX.ARRIVED
MB_AIR = MAILBOX.AIR
MB_AIR_VALUES = MAILBOX.AIR_VALUES
MB_T0 = MAILBOX.T0
MB_N = MAILBOX.size
CMD_NONE, CMD_ARM_RT, CMD_DISARM_RT = 0, 1, 2


@njit(cache=True)
def board_arm(bs: np.ndarray, out: np.ndarray) -> None:
    """ARM (the state half of ``CanBoard._arm``), done by whoever writes the ring."""
    bs[B_ARMED] = 1.0
    bs[B_SINCE] = 0.0
    bs[B_REMAIN] = 0.0
    for i in range(5):
        bs[B_CUR + i] = 0.0
        bs[B_TGT + i] = 0.0
    bs[B_BIAS] = 0.0
    bs[B_VL] = 0.0
    bs[B_VR] = 0.0
    out[ring.H_ARMED] = 1


@njit(cache=True, nogil=True)
def board_airborne(bp: np.ndarray, bs: np.ndarray, mb: np.ndarray) -> None:
    """Simulation only, just after ARM: bias already at V_b (as lockstep presets the
    drive's), and with ``MB_AIR`` the setpoint ``MB_AIR_VALUES`` already reached, so a
    flight that starts in the air does not first ramp its amplitude up from zero."""
    vb = bp[WF.WF_VB]
    bs[B_BIAS] = vb
    bs[B_CUR + 4] = vb
    bs[B_TGT + 4] = vb
    bs[B_VL] = 0.5 * vb
    bs[B_VR] = 0.5 * vb
    if mb[MB_AIR] != 0.0:
        for i in range(5):
            bs[B_CUR + i] = mb[MB_AIR_VALUES + i]
            bs[B_TGT + i] = mb[MB_AIR_VALUES + i]
        bs[B_REMAIN] = 0.0
        bs[B_SINCE] = 0.0
        bs[B_BIAS] = bs[B_CUR + 4]

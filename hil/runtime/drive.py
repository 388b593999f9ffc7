"""Drive synthesis: commanded wrench -> flapping waveform volts -> DAC codes, every tick.

The controller's output ``w = (T_c, tau_x, tau_y, tau_z)`` (T_c in m/s^2, torques in
N m) leaves the runtime as what the hardware takes: the bias and the two signal
voltages of docs/drive_signals.md, quantized to DAC codes through the amplifier gain.

Per tick (:func:`drive_tick`, compiled, no allocation):

1. input clamps: T_c to [0, T_max], torques to +-authority, non-finite -> zero;
2. nominal inverse map ``Gamma = c_T V^2``, ``tau_x = c_r V^2 u_roll``,
   ``tau_y = c_p m Gamma u_pitch``, ``tau_z = c_y V^2 u_yaw`` (Gamma in the
   denominators floored at ``gamma_floor``), ratio clamps;
3. the new (V_amp, u_roll, u_pitch, u_yaw) take effect at the next wingbeat boundary
   (``update = wingbeat``; the sinusoids are zero there, so amplitude changes make no
   step) or are smoothed first-order (``update = smooth``);
4. the waveform at phase ``2 pi (k mod N) / N`` with N whole ticks per wingbeat (the
   phase comes from the integer tick count, f = 1/(N dt) ~ 120 Hz), scaled by the
   bias level ``b / V_b`` so signals stay inside [0, bias] while the bias ramps up
   on arm and down on disarm or cut-off;
5. per-tick slew limit, rail clamp [0, bias], then DAC codes.

Steps 4 and 5 are the waveform itself, ``drivers.dac.waveform.synth_sample``: the one
function that makes drive samples, which the CAN amplifier board's simulation
(``firmware_sim.can_board``) calls too. The parameter array starts with its block
(``P_NPER`` .. ``P_CODE_MAX`` are ``WF_*``), and the state array with the words a
parameter backend is sent (``S_VAMP`` .. ``S_UY``, ``S_TGT_*``, ``S_BIAS``).

The returned flag word says which clamp acted (``SAT_*`` bits); the controller must
not adapt while it is non-zero. The waveform's constants (:class:`DriveParams`, packed
as the ``P_*`` array) and the channel order are the drive signals' contract with the
amplifier and the world, so they live below both, in ``drivers.dac.drive_signal``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.dac import waveform as WF
from drivers.dac.drive_signal import (
    CH_BIAS,
    CH_LEFT,
    CH_RIGHT,
    P_BIAS_DOWN_TICK,
    P_BIAS_UP_TICK,
    P_C_P,
    P_C_R,
    P_C_T,
    P_C_Y,
    P_GAMMA_FLOOR,
    P_MASS,
    P_NPER,
    P_SMOOTH,
    P_T_MAX,
    P_TAU_MAX_X,
    P_TAU_MAX_Y,
    P_TAU_MAX_Z,
    P_UP_MAX,
    P_UR_MAX,
    P_UY_MAX,
    P_VAMP_MAX,
    P_VB,
)
from drivers.dac.waveform import synth_sample
from hil.core.fields import Layout

# ---- wrench / waveform parameter indices -------------------------------------------
WRENCH = Layout("W_", (
    ("t", 1, "collective thrust T_c"),
    ("tx", 1, "torque about body x"),
    ("ty", 1, "torque about body y"),
    ("tz", 1, "torque about body z"),
))
W_T = WRENCH.T
W_TX = WRENCH.TX
W_TY = WRENCH.TY
W_TZ = WRENCH.TZ

# ---- saturation flags ------------------------------------------------------------------
SAT_THRUST_HI = 1 << 0  # T_c above T_max
SAT_THRUST_LO = 1 << 1  # T_c below 0
SAT_TAU_X = 1 << 2  # torque beyond authority
SAT_TAU_Y = 1 << 3
SAT_TAU_Z = 1 << 4
SAT_U_ROLL = 1 << 5  # waveform ratio clamps
SAT_U_PITCH = 1 << 6
SAT_U_YAW = 1 << 7
SAT_GAMMA_FLOOR = 1 << 8  # T_c below gamma_floor with torque asked: torques scaled down
SAT_RAIL = WF.WF_RAIL  # (1 << 9) a signal clipped to [0, bias]
SAT_SLEW = WF.WF_SLEW  # (1 << 10) a channel slew-limited this tick
SAT_BIAS = 1 << 11  # bias not at full (ramping or off): drive is not what was asked
SAT_NONFINITE = 1 << 12  # non-finite command replaced by zero
SAT_DAC = WF.WF_DAC  # (1 << 13) a code clipped to the DAC range
SAT_ANY = (1 << 14) - 1  # any of them: the controller must not adapt this tick

# ---- state array ----------------------------------------------------------------------------
DRIVE_STATE = Layout("S_", (
    ("vamp", 1, "active waveform parameters"),
    ("ur", 1),
    ("up", 1),
    ("uy", 1),
    ("tgt_vamp", 1, "targets from the latest command"),
    ("tgt_ur", 1),
    ("tgt_up", 1),
    ("tgt_uy", 1),
    ("bias", 1, "bias level, volts"),
    ("v_bias", 1, "last output volts per channel (amplifier output)"),
    ("v_left", 1),
    ("v_right", 1),
))
S_VAMP = DRIVE_STATE.VAMP
S_UR = DRIVE_STATE.UR
S_UP = DRIVE_STATE.UP
S_UY = DRIVE_STATE.UY
S_TGT_VAMP = DRIVE_STATE.TGT_VAMP
S_TGT_UR = DRIVE_STATE.TGT_UR
S_TGT_UP = DRIVE_STATE.TGT_UP
S_TGT_UY = DRIVE_STATE.TGT_UY
S_BIAS = DRIVE_STATE.BIAS
S_V_BIAS = DRIVE_STATE.V_BIAS
S_V_LEFT = DRIVE_STATE.V_LEFT
S_V_RIGHT = DRIVE_STATE.V_RIGHT
S_LEN = DRIVE_STATE.size
assert (S_VAMP, S_TGT_VAMP, S_BIAS) == (WF.WS_ACTIVE, WF.WS_TARGET, WF.WS_BIAS), \
    "the drive state starts with the waveform state's words (drivers.dac.waveform)"


def init_drive_state() -> np.ndarray:
    """Drive state at power-up: bias off, all outputs 0 V, no flapping."""
    return np.zeros(S_LEN)


@njit(cache=True)
def drive_tick(
    p: np.ndarray,
    s: np.ndarray,
    w: np.ndarray,
    k: int,
    armed: int,
    volts: np.ndarray,
    codes: np.ndarray,
) -> int:
    """One tick: wrench ``w`` at tick ``k`` -> ``volts[3]`` (amplifier out) and ``codes[3]``.

    ``armed`` = 1 ramps the bias up and drives; 0 ramps it down (disarm / cut-off).
    Returns the ``SAT_*`` flag word.
    """
    flags = 0
    T = w[W_T]
    tx = w[W_TX]
    ty = w[W_TY]
    tz = w[W_TZ]
    if not (np.isfinite(T) and np.isfinite(tx) and np.isfinite(ty) and np.isfinite(tz)):
        flags |= SAT_NONFINITE
        T = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
    # 1. input clamps
    if T > p[P_T_MAX]:
        T = p[P_T_MAX]
        flags |= SAT_THRUST_HI
    elif T < 0.0:
        T = 0.0
        flags |= SAT_THRUST_LO
    m = p[P_TAU_MAX_X]
    if tx > m or tx < -m:
        tx = m if tx > 0 else -m
        flags |= SAT_TAU_X
    m = p[P_TAU_MAX_Y]
    if ty > m or ty < -m:
        ty = m if ty > 0 else -m
        flags |= SAT_TAU_Y
    m = p[P_TAU_MAX_Z]
    if tz > m or tz < -m:
        tz = m if tz > 0 else -m
        flags |= SAT_TAU_Z
    # 2. nominal inverse map
    c_T = p[P_C_T]
    vamp = math.sqrt(T / c_T)
    if vamp > p[P_VAMP_MAX]:
        vamp = p[P_VAMP_MAX]
    gd = T
    if gd < p[P_GAMMA_FLOOR]:
        gd = p[P_GAMMA_FLOOR]
        if tx != 0.0 or ty != 0.0 or tz != 0.0:
            flags |= SAT_GAMMA_FLOOR
    v2 = gd / c_T  # V_amp^2 used in the torque inversions
    ur = tx / (p[P_C_R] * v2)
    up = ty / (p[P_C_P] * p[P_MASS] * gd)
    uy = tz / (p[P_C_Y] * v2)
    m = p[P_UR_MAX]
    if ur > m or ur < -m:
        ur = m if ur > 0 else -m
        flags |= SAT_U_ROLL
    m = p[P_UP_MAX]
    if up > m or up < -m:
        up = m if up > 0 else -m
        flags |= SAT_U_PITCH
    m = p[P_UY_MAX]
    if uy > m or uy < -m:
        uy = m if uy > 0 else -m
        flags |= SAT_U_YAW
    s[S_TGT_VAMP] = vamp
    s[S_TGT_UR] = ur
    s[S_TGT_UP] = up
    s[S_TGT_UY] = uy
    # 3. take effect at the wingbeat boundary, or smoothed
    n = np.int64(p[P_NPER])
    i = k % n
    a = p[P_SMOOTH]
    if a == 0.0:
        if i == 0:
            s[S_VAMP] = vamp
            s[S_UR] = ur
            s[S_UP] = up
            s[S_UY] = uy
    else:
        s[S_VAMP] += a * (vamp - s[S_VAMP])
        s[S_UR] += a * (ur - s[S_UR])
        s[S_UP] += a * (up - s[S_UP])
        s[S_UY] += a * (uy - s[S_UY])
    # bias ramp
    vb = p[P_VB]
    b = s[S_BIAS]
    if armed != 0:
        b += p[P_BIAS_UP_TICK]
        if b > vb:
            b = vb
    else:
        b -= p[P_BIAS_DOWN_TICK]
        if b < 0.0:
            b = 0.0
    s[S_BIAS] = b
    if b < vb:
        flags |= SAT_BIAS
    # 4.-5. the waveform at phase i scaled by the bias level, slew limit, rails [0, bias],
    # DAC codes: the one waveform (drivers.dac.waveform), the CAN board's too
    f, vl, vr, cb, cl, cr = synth_sample(p, i, b, s[S_VAMP], s[S_UR], s[S_UP], s[S_UY],
                                         s[S_V_LEFT], s[S_V_RIGHT])
    s[S_V_BIAS] = b
    s[S_V_LEFT] = vl
    s[S_V_RIGHT] = vr
    volts[CH_BIAS] = b
    volts[CH_LEFT] = vl
    volts[CH_RIGHT] = vr
    codes[CH_BIAS] = cb
    codes[CH_LEFT] = cl
    codes[CH_RIGHT] = cr
    return flags | f

"""The robot's actuators: amplifier output volts -> the wrench the wings produce.

The world knows nothing of the controller's command. From the bias, left and right
voltages sampled every dt it keeps a sliding DFT over exactly one wingbeat (N samples,
the drive's period) at DC, f and 2f -- O(1) per sample, re-summed exactly once per
wingbeat so rounding cannot drift -- and recovers, per channel, the mean offset, the
stroke amplitude A and the second-harmonic ratio h (the component of 2f in phase with
the square of the fundamental, so the result does not depend on where the world's
window starts). Then::

    V_amp = (A_L + A_R)/2          u_roll = (A_L - A_R)/(A_L + A_R)
    u_pitch = (DC_L + DC_R)/2 - DC_bias/2      u_yaw = (h_L - h_R)/2

and the robot's TRUE actuator map (the nominal form, coefficients a few percent off)::

    T = c_T V^2,  tau_x = c_r V^2 u_roll,  tau_y = c_p m T u_pitch,  tau_z = c_y V^2 u_yaw

The bimorphs are not driven without their bias: below ``bias_gate_frac`` of the full
bias (mean over the window) the wrench is zero. The output ``(T, tau_x, tau_y, tau_z)``
is the plant's actuator input (the plant adds thrust lag, offsets, misalignment).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.core import rng
from hil.core.config import RigConfig, require, section
from hil.core.fields import Layout

ACTUATOR_PARAMS = Layout("AC_", (
    ("n", 1, "samples per wingbeat"),
    ("c_t", 1, "true coefficients"),
    ("c_r", 1),
    ("c_p", 1),
    ("c_y", 1),
    ("mass", 1),
    ("bias_gate", 1, "volts"),
))
AC_N = ACTUATOR_PARAMS.N
AC_C_T = ACTUATOR_PARAMS.C_T
AC_C_R = ACTUATOR_PARAMS.C_R
AC_C_P = ACTUATOR_PARAMS.C_P
AC_C_Y = ACTUATOR_PARAMS.C_Y
AC_MASS = ACTUATOR_PARAMS.MASS
AC_BIAS_GATE = ACTUATOR_PARAMS.BIAS_GATE
AC_LEN = ACTUATOR_PARAMS.size

# state: running sums, then the window of the last N samples per channel
ACTUATOR_STATE = Layout("AX_", (
    ("sum", 11, "sums: bias DC; left DC, C1, S1, C2, S2; right DC, C1, S1, C2, S2"),
))
AX_SUM = ACTUATOR_STATE.SUM
AX_WIN = ACTUATOR_STATE.size  # then the window: 3 * N samples (bias, left, right)

# recovered waveform parameters (the ``rec`` output)
RAW_COMMAND = Layout("R_", (
    ("vamp", 1),
    ("u_roll", 1),
    ("u_pitch", 1),
    ("u_yaw", 1),
    ("bias", 1),
))
R_VAMP = RAW_COMMAND.VAMP
R_U_ROLL = RAW_COMMAND.U_ROLL
R_U_PITCH = RAW_COMMAND.U_PITCH
R_U_YAW = RAW_COMMAND.U_YAW
R_BIAS = RAW_COMMAND.BIAS
R_LEN = RAW_COMMAND.size

ACTUATOR_STREAM = 7  # rng stream of the per-robot actuator-map factors


def draw_factors(seed: int, spread: float) -> np.ndarray:
    """Per-robot multipliers of (c_T, c_r, c_p, c_y), uniform in 1 +- spread."""
    st = rng.new_stream(seed, ACTUATOR_STREAM)
    return np.array([1.0 + spread * (2.0 * rng.uniform(st) - 1.0) for _ in range(4)])


def actuation_params(
    coeffs: tuple[float, float, float, float],
    mass_kg: float,
    period_ticks: int,
    bias_V: float,
    *,
    bias_gate_frac: float,
    factors=None,
    seed: int | None = None,
    spread: float | None = None,
) -> np.ndarray:
    """Parameter array: nominal ``coeffs`` (c_T, c_r, c_p, c_y) times the robot's factors.

    ``factors`` explicit, else drawn from ``seed`` (uniform 1 +- ``spread``), else 1.
    """
    if factors is None and seed is not None:
        if spread is None:
            raise ValueError("actuation_params: a seed needs the spread to draw factors with")
        factors = draw_factors(seed, spread)
    elif factors is None:
        factors = np.ones(4)
    f = np.asarray(factors, dtype=np.float64)
    n = int(period_ticks)
    p = np.zeros(AC_LEN + 4 * n)
    p[AC_N] = n
    p[AC_C_T : AC_C_Y + 1] = np.asarray(coeffs, dtype=np.float64) * f
    p[AC_MASS] = mass_kg
    p[AC_BIAS_GATE] = bias_gate_frac * bias_V
    phi = 2.0 * np.pi * np.arange(n) / n
    p[AC_LEN : AC_LEN + n] = np.cos(phi)
    p[AC_LEN + n : AC_LEN + 2 * n] = np.sin(phi)
    p[AC_LEN + 2 * n : AC_LEN + 3 * n] = np.cos(2 * phi)
    p[AC_LEN + 3 * n : AC_LEN + 4 * n] = np.sin(2 * phi)
    return p


@dataclass(frozen=True)
class ActuationConfig:
    """The robot's true actuator map settings (``[actuation]``, and where factors come from)."""

    spread_frac: float
    factors: tuple[float, float, float, float]
    bias_gate_frac: float
    unknowns_from: str  # robot.unknowns_from: "config" uses ``factors``, "seed" draws them
    robot_seed: int

    @classmethod
    def from_config(cls, cfg: RigConfig) -> ActuationConfig:
        """From a full loaded config; a missing key is a ``ConfigError`` naming it."""
        a = section(cfg, "actuation")
        f = [float(x) for x in a["factors"]]
        return cls(
            spread_frac=float(a["spread_frac"]),
            factors=(f[0], f[1], f[2], f[3]),
            bias_gate_frac=float(a["bias_gate_frac"]),
            unknowns_from=str(require(cfg, "robot.unknowns_from")),
            robot_seed=int(require(cfg, "sim.robot_seed")),
        )


def actuation_params_from_config(cfg: RigConfig, seed: int | None = None) -> np.ndarray:
    """From a full config: nominal map of ``DriveParams``, factors per ``robot.unknowns_from``."""
    from drivers.dac.drive_signal import DriveParams

    d = DriveParams.from_config(cfg)
    a = ActuationConfig.from_config(cfg)
    if a.unknowns_from == "config":
        factors, seed = list(a.factors), None
    else:
        factors = None
        seed = a.robot_seed if seed is None else seed
    return actuation_params(
        (d.c_T, d.c_r, d.c_p, d.c_y), d.mass_kg, d.period_ticks, d.bias_V,
        factors=factors, seed=seed, spread=a.spread_frac, bias_gate_frac=a.bias_gate_frac,
    )  # fmt: skip


def init_actuation_state(p: np.ndarray) -> np.ndarray:
    """All-zero window: the world starts with every channel at 0 V."""
    return np.zeros(AX_WIN + 3 * int(p[AC_N]))


@njit(cache=True)
def actuation_step(
    p: np.ndarray, s: np.ndarray, volts: np.ndarray, m: int, wrench: np.ndarray, rec: np.ndarray
) -> None:
    """Take sample ``m`` of the (bias, left, right) ``volts``; write ``wrench[4]``, ``rec[5]``."""
    n = np.int64(p[AC_N])
    i = m % n
    tb = AC_LEN
    c1 = p[tb + i]
    s1 = p[tb + n + i]
    c2 = p[tb + 2 * n + i]
    s2 = p[tb + 3 * n + i]
    # sliding update: the sample leaving the window had the same phase index i
    xb = volts[0]
    d = xb - s[AX_WIN + i]
    s[AX_WIN + i] = xb
    s[AX_SUM] += d
    for ch in range(2):
        x = volts[1 + ch]
        j = AX_WIN + (1 + ch) * n + i
        d = x - s[j]
        s[j] = x
        b = AX_SUM + 1 + 5 * ch
        s[b] += d
        s[b + 1] += d * c1
        s[b + 2] += d * s1
        s[b + 3] += d * c2
        s[b + 4] += d * s2
    if i == n - 1:
        # the window now holds one whole wingbeat: re-sum exactly (no rounding drift)
        acc = 0.0
        for q in range(n):
            acc += s[AX_WIN + q]
        s[AX_SUM] = acc
        for ch in range(2):
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            a3 = 0.0
            a4 = 0.0
            w0 = AX_WIN + (1 + ch) * n
            for q in range(n):
                x = s[w0 + q]
                a0 += x
                a1 += x * p[tb + q]
                a2 += x * p[tb + n + q]
                a3 += x * p[tb + 2 * n + q]
                a4 += x * p[tb + 3 * n + q]
            b = AX_SUM + 1 + 5 * ch
            s[b] = a0
            s[b + 1] = a1
            s[b + 2] = a2
            s[b + 3] = a3
            s[b + 4] = a4
    # recover per-channel offset, amplitude and in-phase second-harmonic ratio
    inv = 1.0 / n
    dc_b = s[AX_SUM] * inv
    amp_l = 0.0
    amp_r = 0.0
    h_l = 0.0
    h_r = 0.0
    dc_l = 0.0
    dc_r = 0.0
    for ch in range(2):
        b = AX_SUM + 1 + 5 * ch
        dc = s[b] * inv
        zr = s[b + 2]  # Z1 = S1 + j C1 = (N/2) A e^{j theta}
        zi = s[b + 1]
        mag2 = zr * zr + zi * zi
        amp = 2.0 * inv * math.sqrt(mag2)
        h = 0.0
        if mag2 > 1e-18:
            # Re(Z2 conj(Z1)^2) / |Z1|^3 with Z2 = S2 + j C2
            wr = zr * zr - zi * zi  # conj(Z1)^2 = wr - j wi
            wi = 2.0 * zr * zi
            h = (s[b + 4] * wr + s[b + 3] * wi) / (mag2 * math.sqrt(mag2))
        if ch == 0:
            amp_l = amp
            h_l = h
            dc_l = dc
        else:
            amp_r = amp
            h_r = h
            dc_r = dc
    vamp = 0.5 * (amp_l + amp_r)
    ur = (amp_l - amp_r) / (amp_l + amp_r) if amp_l + amp_r > 1e-9 else 0.0
    up = 0.5 * (dc_l + dc_r) - 0.5 * dc_b
    uy = 0.5 * (h_l - h_r)
    rec[R_VAMP] = vamp
    rec[R_U_ROLL] = ur
    rec[R_U_PITCH] = up
    rec[R_U_YAW] = uy
    rec[R_BIAS] = dc_b
    if dc_b < p[AC_BIAS_GATE]:
        wrench[0] = 0.0
        wrench[1] = 0.0
        wrench[2] = 0.0
        wrench[3] = 0.0
        return
    v2 = vamp * vamp
    T = p[AC_C_T] * v2
    wrench[0] = T
    wrench[1] = p[AC_C_R] * v2 * ur
    wrench[2] = p[AC_C_P] * p[AC_MASS] * T * up
    wrench[3] = p[AC_C_Y] * v2 * uy

"""Latency compensation: the state the controller's command will meet, not the one it saw.

The estimate at tick k describes the robot some time ago (transport, half a camera
frame, the estimator's group delay: ``d_in``), and the command issued now acts some
time later (drive recovery: ``d_out``). The laws of docs/controller.md act as if both
were zero; at the paper's 12 ms rig that phase loss tips the robot. This predictor
hands the laws the estimate carried forward over ``D = d_in + d_out`` with the
controller's own model and the commands already sent, in O(1) per tick:

- attitude: ``J w' = tau_c + tau_o_hat`` over the window of the last ``N_rot`` torque
  commands (running sums; the gyroscopic term is second order at these rates):
  ``w_p = w_hat + dt/J (sum tau_c + N tau_o_hat)``, and the body-frame rotation
  ``theta = N dt w_hat + dt^2/J sum_j (N - j)(tau_c_j + tau_o_hat)`` (oldest j = 0),
  so ``R_p = R_hat exp([theta]x)``;
- thrust: ``Gamma' = gamma (T_c - T_o_hat - Gamma)`` over the last ``N_tr`` thrust
  commands (an exponentially weighted running sum), from the measured ``Gamma_hat``;
- translation: ``a_p = Gamma_p (z_p + eps_x x_p - eps_y y_p) + g`` at the end of the
  window and, with the acceleration taken as changing linearly from ``a_hat``,
  ``v_p = v_hat + D (a_hat + a_p) / 2``, ``r_p = r_hat + v_hat D + D^2 (2 a_hat + a_p) / 6``.

Position and attitude have their own ``d_in`` (the position filter's group delay is
larger). Every new estimate pulls the prediction back to the measurement, since the
model only supplies the change over the window. Disabled (``[predictor] enabled =
false``) the tick never calls it and the laws see the estimate, bit for bit as before.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hil.core.config import ConfigError, RigConfig, section
from hil.core.fields import Layout
from hil.core.rotation import rotate_body
from hil.runtime.estimator import (
    ES_ACC,
    ES_OMEGA,
    ES_OMEGA_DOT,
    ES_POS,
    ES_R,
    ES_VEL,
)

PREDICTOR_PARAMS = Layout("LP_", (
    ("on", 1, "1: the laws act on the prediction"),
    ("n_rot", 1, "attitude window, ticks (d_in attitude + d_out)"),
    ("n_tr", 1, "translation window, ticks (d_in position + d_out)"),
    ("n_out", 1, "d_out in ticks: the reference is evaluated that far ahead"),
    ("dt", 1, "tick, s"),
    ("j", 3, "the controller's inertia, kg m^2"),
    ("gamma", 1, "the controller's thrust lag, 1/s"),
    ("g", 1, "gravity, m/s^2"),
))
LP_ON = PREDICTOR_PARAMS.ON
LP_N_ROT = PREDICTOR_PARAMS.N_ROT
LP_N_TR = PREDICTOR_PARAMS.N_TR
LP_N_OUT = PREDICTOR_PARAMS.N_OUT
LP_DT = PREDICTOR_PARAMS.DT
LP_J = PREDICTOR_PARAMS.J
LP_GAMMA = PREDICTOR_PARAMS.GAMMA
LP_G = PREDICTOR_PARAMS.G
LP_N = PREDICTOR_PARAMS.size

MAX_WINDOW_TICKS = 1000  # 100 ms at 10 kHz: a delay longer than this is not compensable

PREDICTOR_STATE = Layout("LS_", (
    ("head", 1, "ring slot of the next command"),
    ("count", 1, "commands pushed (the window fills from the start of the flight)"),
    ("sum_tau", 3, "sum of the attitude window's torques"),
    ("wsum_tau", 3, "sum_j (N - j) tau_j over the attitude window (oldest j = 0)"),
    ("esum_t", 1, "sum_j w^(N-1-j) T_j over the translation window, w = exp(-gamma dt)"),
))
LS_HEAD = PREDICTOR_STATE.HEAD
LS_COUNT = PREDICTOR_STATE.COUNT
LS_SUM_TAU = PREDICTOR_STATE.SUM_TAU
LS_WSUM_TAU = PREDICTOR_STATE.WSUM_TAU
LS_ESUM_T = PREDICTOR_STATE.ESUM_T
LS_N = PREDICTOR_STATE.size
HIST_N = 4  # ring columns: T_c, tau_c (3)


def filter_group_delay_s(cutoff_hz: float) -> float:
    """Low-frequency group delay of the estimator's 3rd-order Butterworth, 2/w_c (its
    derivative outputs share it: s H(s) adds phase, not delay)."""
    return 2.0 / (2.0 * math.pi * cutoff_hz)


def delays_s(cfg: RigConfig) -> dict[str, float]:
    """The loop's delays the predictor spans, s: ``d_in`` per channel group (transport,
    half the jitter, half a camera frame, the filter's group delay) and ``d_out`` (the
    drive's command-to-thrust delay; none with the ideal wrench actuators)."""
    p, v, e = section(cfg, "predictor"), cfg["vicon"], cfg["estimator"]
    transport = float(v["latency_s"]) + 0.5 * float(v["jitter_s"]) + 0.5 / float(v["rate_hz"])
    volts = cfg["sim"]["actuators"] != "wrench"
    return {"d_in_pos": transport + filter_group_delay_s(e["pos_cutoff_hz"]),
            "d_in_rot": transport + filter_group_delay_s(e["rot_cutoff_hz"]),
            "d_out": float(p["output_delay_s"]) if volts else 0.0}


def predictor_params(cfg: RigConfig, dt: float) -> np.ndarray:
    """Pack ``[predictor]`` (and the controller's model) for the tick."""
    p, r = section(cfg, "predictor"), cfg["robot"]
    d = delays_s(cfg)
    s_rot, s_pos = float(p["attitude_delay_scale"]), float(p["position_delay_scale"])
    pp = np.zeros(LP_N)
    pp[LP_ON] = 1.0 if p["enabled"] else 0.0
    pp[LP_N_ROT] = max(0, round(s_rot * (d["d_in_rot"] + d["d_out"]) / dt))
    pp[LP_N_TR] = max(0, round(s_pos * (d["d_in_pos"] + d["d_out"]) / dt))
    if p["enabled"] and max(pp[LP_N_ROT], pp[LP_N_TR]) > MAX_WINDOW_TICKS:
        longest_ms = max(pp[LP_N_ROT], pp[LP_N_TR]) * dt * 1e3
        raise ConfigError("predictor.enabled", f"the loop's delay ({longest_ms:.0f} ms) is "
                          f"longer than the {MAX_WINDOW_TICKS}-tick window the predictor "
                          "can span")
    pp[LP_N_ROT] = min(pp[LP_N_ROT], MAX_WINDOW_TICKS)
    pp[LP_N_TR] = min(pp[LP_N_TR], MAX_WINDOW_TICKS)
    pp[LP_N_OUT] = round(d["d_out"] / dt)
    pp[LP_DT] = dt
    pp[LP_J:LP_J + 3] = r["inertia_kg_m2"]
    pp[LP_GAMMA] = r["thrust_lag_per_s"]
    pp[LP_G] = r["gravity_m_s2"]
    return pp


def predictor_state() -> np.ndarray:
    return np.zeros(LS_N)


def predictor_history() -> np.ndarray:
    """The command ring, float64[MAX_WINDOW_TICKS, HIST_N] (fixed size: never sized from
    a config value)."""
    return np.zeros((MAX_WINDOW_TICKS, HIST_N))


@njit(cache=True)
def predictor_seed(pp: np.ndarray, ps: np.ndarray, hist: np.ndarray, t_c: float) -> None:
    """Fill the window as if ``t_c`` (and zero torque) had been commanded forever: a
    flight that starts trimmed at hover predicts no change at its first tick."""
    for i in range(hist.shape[0]):
        hist[i, 0] = t_c
        for c in range(3):
            hist[i, 1 + c] = 0.0
    ps[:] = 0.0
    ps[LS_COUNT] = hist.shape[0]
    _resum(pp, ps, hist)


@njit(cache=True)
def _slot(ps: np.ndarray, back: int) -> int:
    """Ring slot of the command ``back`` pushes ago (1 = the latest)."""
    n = MAX_WINDOW_TICKS
    return (int(ps[LS_HEAD]) - back + n) % n


@njit(cache=True)
def predictor_push(pp: np.ndarray, ps: np.ndarray, hist: np.ndarray, wrench: np.ndarray) -> None:
    """Record this tick's command and slide both windows by one (O(1))."""
    n_rot = int(pp[LP_N_ROT])
    n_tr = int(pp[LP_N_TR])
    w = math.exp(-pp[LP_GAMMA] * pp[LP_DT])
    old_rot = _slot(ps, n_rot)  # leaves the attitude window
    old_tr = _slot(ps, n_tr)  # leaves the translation window
    if n_rot > 0:  # an empty window (no delay to span) keeps its sums at zero
        for c in range(3):
            leaving = hist[old_rot, 1 + c]
            s = ps[LS_SUM_TAU + c]
            # every term's weight (N - j) grows by one as its j drops; the leaver had N
            ps[LS_WSUM_TAU + c] += s - (n_rot + 1) * leaving + wrench[1 + c]
            ps[LS_SUM_TAU + c] = s - leaving + wrench[1 + c]
    if n_tr > 0:
        ps[LS_ESUM_T] = w * ps[LS_ESUM_T] + wrench[0] - w ** n_tr * hist[old_tr, 0]
    h = int(ps[LS_HEAD])
    hist[h, 0] = wrench[0]
    for c in range(3):
        hist[h, 1 + c] = wrench[1 + c]
    ps[LS_HEAD] = (h + 1) % MAX_WINDOW_TICKS
    ps[LS_COUNT] += 1
    if ps[LS_HEAD] == 0:
        _resum(pp, ps, hist)  # rounding never accumulates past one lap of the ring


@njit(cache=True)
def _resum(pp: np.ndarray, ps: np.ndarray, hist: np.ndarray) -> None:
    n_rot = int(pp[LP_N_ROT])
    n_tr = int(pp[LP_N_TR])
    w = math.exp(-pp[LP_GAMMA] * pp[LP_DT])
    for c in range(3):
        ps[LS_SUM_TAU + c] = 0.0
        ps[LS_WSUM_TAU + c] = 0.0
    ps[LS_ESUM_T] = 0.0
    for back in range(1, n_rot + 1):  # back = N - j for the window's j
        i = _slot(ps, back)
        for c in range(3):
            ps[LS_SUM_TAU + c] += hist[i, 1 + c]
            ps[LS_WSUM_TAU + c] += back * hist[i, 1 + c]
    for back in range(1, n_tr + 1):
        ps[LS_ESUM_T] += w ** (back - 1) * hist[_slot(ps, back), 0]


@njit(cache=True)
def _turn(pp: np.ndarray, ps: np.ndarray, est: np.ndarray, tau_o_hat: np.ndarray, c: int,
          out: np.ndarray) -> float:
    """Axis ``c`` over the attitude window: writes the predicted rate into ``out``,
    returns the body-frame rotation angle about that axis."""
    dt = pp[LP_DT]
    n_rot = int(pp[LP_N_ROT])
    jc = pp[LP_J + c]
    w0 = est[ES_OMEGA + c]
    out[ES_OMEGA + c] = w0 + dt / jc * (ps[LS_SUM_TAU + c] + n_rot * tau_o_hat[c])
    wsum = ps[LS_WSUM_TAU + c] + 0.5 * n_rot * (n_rot + 1) * tau_o_hat[c]
    return n_rot * dt * w0 + dt * dt / jc * wsum


@njit(cache=True)
def predict_state(pp: np.ndarray, ps: np.ndarray, hist: np.ndarray, est: np.ndarray,
                  t_o_hat: float, ex: float, ey: float, tau_o_hat: np.ndarray,
                  out: np.ndarray) -> None:
    """``out`` = the estimate carried over the loop's delay (same ES_* layout)."""
    dt = pp[LP_DT]
    n_rot = int(pp[LP_N_ROT])
    n_tr = int(pp[LP_N_TR])
    for i in range(out.shape[0]):
        out[i] = est[i]
    # attitude
    tx = _turn(pp, ps, est, tau_o_hat, 0, out)
    ty = _turn(pp, ps, est, tau_o_hat, 1, out)
    tz = _turn(pp, ps, est, tau_o_hat, 2, out)
    rotate_body(est[ES_R:ES_R + 9], tx, ty, tz, out[ES_R:ES_R + 9])
    # the robot feels the latest torque at the end of the window (the gyroscopic term
    # is second order): the model's yaw acceleration, not the filter's noisy one
    if n_rot > 0:
        latest = _slot(ps, 1)
        out[ES_OMEGA_DOT + 2] = (hist[latest, 3] + tau_o_hat[2]) / pp[LP_J + 2]
    # thrust over the translation window, from the measured Gamma
    g = pp[LP_G]
    a0x, a0y, a0z = est[ES_ACC], est[ES_ACC + 1], est[ES_ACC + 2]
    gam0 = math.sqrt(a0x * a0x + a0y * a0y + (a0z + g) ** 2)
    w = math.exp(-pp[LP_GAMMA] * dt)
    wn = w ** n_tr
    gam = gam0 * wn + (1.0 - w) * ps[LS_ESUM_T] - (1.0 - wn) * t_o_hat
    r = out[ES_R:ES_R + 9]
    r0 = est[ES_R:ES_R + 9]
    d = n_tr * dt
    for i in range(3):
        # the model's change only: a bias of the model (eps not yet adapted) cancels
        zdir = r[3 * i + 2] + ex * r[3 * i] - ey * r[3 * i + 1]
        zdir0 = r0[3 * i + 2] + ex * r0[3 * i] - ey * r0[3 * i + 1]
        a0 = est[ES_ACC + i]
        a_p = a0 + (gam * zdir - gam0 * zdir0)  # exactly a0 over an empty window
        v0 = est[ES_VEL + i]
        out[ES_ACC + i] = a_p
        out[ES_VEL + i] = v0 + 0.5 * d * (a0 + a_p)
        out[ES_POS + i] = est[ES_POS + i] + v0 * d + d * d * (2.0 * a0 + a_p) / 6.0

"""Composite adaptation: the predictor (eqs. 21-23) and the adaptive laws (24-28).

Unknowns a = (T_o, eps_x, eps_y) and tau_o. The predictor filters the
translational dynamics twice with f = gamma/(s + gamma) so that every term is
measurable: f^2(r'' - T_f z - g) ~= W a, with W = [-f^2(z), f^2(T_f x), -f^2(T_f y)]
and f^2(r'') = gamma^2 s^2/(s+gamma)^2 r computed from the position (proper, no
differentiation). The prediction error eps = W a_hat - f^2(r'' - T_f z - g) = W a~
drives the estimates together with the tracking errors:

    tau_o_hat' = +Psi S_tau
    a_hat'     = -Upsilon (Y_Gamma^T S_Gamma + Y_tau^T S_tau)
                 - Upsilon (Delta + Sigma) (W^T W)^-1 W^T eps

Sigma: the paper's eq. 27 cancels the product-of-errors term gamma T~_o (-R31 eps~_x +
R32 eps~_y). A direct derivation finds that term multiplied by S_Gamma, which a
constant Sigma cannot cancel; it is second order in the parameter errors. We
default to Sigma = 0 (``adaptation.use_sigma = false``); with it on, the entries are
placed so that a~^T Sigma a~ equals the paper's term (Sigma_01 = Sigma_10 = -gamma R31/2,
Sigma_02 = Sigma_20 = gamma R32/2). The sign tests pass either way.

After each step the estimates are projected onto their physical bounds, and the
caller stops adaptation while the drive is saturated or cut off.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.runtime.control.layout import (
    CP_BOUND_EPS,
    CP_BOUND_T_O,
    CP_BOUND_TAU,
    CP_DELTA,
    CP_DT,
    CP_G,
    CP_GAMMA_LAG,
    CP_PSI,
    CP_UPSILON,
    CP_USE_SIGMA,
    CP_WTW_MIN_DET,
    CS_A_HAT,
    CS_PRED_READY,
    CS_Q_R,
    CS_Q_TZ,
    CS_Q_X,
    CS_Q_Y,
    CS_Q_Z,
    CS_TAU_HAT,
    CS_TF,
    CW_ADOT,
    CW_EPS,
    CW_PRED,
    CW_TDOT,
    CW_WMAT,
    CW_YG,
    CW_YT,
)
from hil.runtime.estimator import ES_ACC, ES_POS, ES_R, ES_VEL

# the composite term waits this many filter time constants 1/gamma after a (re)start
PREDICTOR_SETTLE = 4.0


@njit(cache=True)
def _lowpass2(cs: np.ndarray, base: int, i: int, u: float, alpha: float) -> float:
    """Two cascaded first-order lags f(f(u)) on channel i; returns f^2(u)."""
    q1 = cs[base + i] + alpha * (u - cs[base + i])
    q2 = cs[base + 3 + i] + alpha * (q1 - cs[base + 3 + i])
    cs[base + i] = q1
    cs[base + 3 + i] = q2
    return q2


@njit(cache=True)
def predictor_update(cp: np.ndarray, cs: np.ndarray, est: np.ndarray, t_c_prev: float,
                     work: np.ndarray) -> None:
    """[21]-[23] Advance the predictor filters; write W (row-major) and eps into ``work``."""
    gamma_lag = cp[CP_GAMMA_LAG]
    g = cp[CP_G]
    alpha = -np.expm1(-gamma_lag * cp[CP_DT])
    rot = est[ES_R:ES_R + 9]
    if cs[CS_PRED_READY] == 0.0:
        # Start every filter on its steady-state track of the current signal, so no
        # start-up transient fools the estimates: for f(f(r)) of r + v t + a t^2/2 that is
        # q1 = r - v/g + a/g^2, q2 = r - 2 v/g + 3 a/g^2, giving f^2(r'') = a at once.
        cs[CS_TF] = t_c_prev
        ig = 1.0 / gamma_lag
        for i in range(3):
            r, v, a = est[ES_POS + i], est[ES_VEL + i], est[ES_ACC + i]
            cs[CS_Q_R + i] = r - v * ig + a * ig * ig
            cs[CS_Q_R + 3 + i] = r - 2.0 * v * ig + 3.0 * a * ig * ig
            for base, val in ((CS_Q_Z, rot[3 * i + 2]), (CS_Q_X, t_c_prev * rot[3 * i]),
                              (CS_Q_Y, t_c_prev * rot[3 * i + 1]),
                              (CS_Q_TZ, t_c_prev * rot[3 * i + 2])):
                cs[base + i] = val
                cs[base + 3 + i] = val
    cs[CS_PRED_READY] += 1.0
    tf = cs[CS_TF] + alpha * (t_c_prev - cs[CS_TF])
    cs[CS_TF] = tf
    wm = work[CW_WMAT:CW_WMAT + 9]
    eps = work[CW_EPS:CW_EPS + 3]
    a_hat = cs[CS_A_HAT:CS_A_HAT + 3]
    for i in range(3):
        f2_r = _lowpass2(cs, CS_Q_R, i, est[ES_POS + i], alpha)
        # f^2(r'') = gamma^2 (r - 2 f(r) + f^2(r))
        f2_acc = gamma_lag * gamma_lag * (est[ES_POS + i] - 2.0 * cs[CS_Q_R + i] + f2_r)
        f2_z = _lowpass2(cs, CS_Q_Z, i, rot[3 * i + 2], alpha)
        f2_tx = _lowpass2(cs, CS_Q_X, i, tf * rot[3 * i], alpha)
        f2_ty = _lowpass2(cs, CS_Q_Y, i, tf * rot[3 * i + 1], alpha)
        f2_tz = _lowpass2(cs, CS_Q_TZ, i, tf * rot[3 * i + 2], alpha)
        y = f2_acc - f2_tz + (g if i == 2 else 0.0)
        wm[3 * i] = -f2_z
        wm[3 * i + 1] = f2_tx
        wm[3 * i + 2] = -f2_ty
        eps[i] = wm[3 * i] * a_hat[0] + wm[3 * i + 1] * a_hat[1] + wm[3 * i + 2] * a_hat[2] - y


@njit(cache=True)
def composite_term(wm: np.ndarray, eps: np.ndarray, min_det: float, out: np.ndarray) -> bool:
    """(W^T W)^-1 W^T eps (= a~ when W is well conditioned); False if skipped."""
    m0 = m1 = m2 = m3 = m4 = m5 = 0.0  # symmetric W^T W: 00 01 02 11 12 22
    v0 = 0.0
    v1 = 0.0
    v2 = 0.0
    for i in range(3):
        a, b, c = wm[3 * i], wm[3 * i + 1], wm[3 * i + 2]
        m0 += a * a
        m1 += a * b
        m2 += a * c
        m3 += b * b
        m4 += b * c
        m5 += c * c
        v0 += a * eps[i]
        v1 += b * eps[i]
        v2 += c * eps[i]
    c00 = m3 * m5 - m4 * m4
    c01 = m2 * m4 - m1 * m5
    c02 = m1 * m4 - m2 * m3
    det = m0 * c00 + m1 * c01 + m2 * c02
    if not det > min_det:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return False
    c11 = m0 * m5 - m2 * m2
    c12 = m1 * m2 - m0 * m4
    c22 = m0 * m3 - m1 * m1
    out[0] = (c00 * v0 + c01 * v1 + c02 * v2) / det
    out[1] = (c01 * v0 + c11 * v1 + c12 * v2) / det
    out[2] = (c02 * v0 + c12 * v1 + c22 * v2) / det
    return True


@njit(cache=True)
def adapt_rates(cp: np.ndarray, cs: np.ndarray, s_gamma: float, s_tau: np.ndarray,
                rot: np.ndarray, work: np.ndarray) -> None:
    """[26] a_hat' and tau_o_hat' from the regressors and the predictor (into ``work``)."""
    yg = work[CW_YG:CW_YG + 3]
    yt = work[CW_YT:CW_YT + 9]
    pred = work[CW_PRED:CW_PRED + 3]
    settled = cs[CS_PRED_READY] * cp[CP_DT] * cp[CP_GAMMA_LAG] >= PREDICTOR_SETTLE
    if settled:
        composite_term(work[CW_WMAT:CW_WMAT + 9], work[CW_EPS:CW_EPS + 3], cp[CP_WTW_MIN_DET], pred)
    else:
        pred[0] = 0.0
        pred[1] = 0.0
        pred[2] = 0.0
    a_dot = work[CW_ADOT:CW_ADOT + 3]
    t_dot = work[CW_TDOT:CW_TDOT + 3]
    sig01 = 0.0
    sig02 = 0.0
    if cp[CP_USE_SIGMA] > 0.0:
        sig01 = -0.5 * cp[CP_GAMMA_LAG] * rot[6]
        sig02 = 0.5 * cp[CP_GAMMA_LAG] * rot[7]
    comp0 = cp[CP_DELTA] * pred[0] + sig01 * pred[1] + sig02 * pred[2]
    comp1 = sig01 * pred[0] + cp[CP_DELTA + 1] * pred[1]
    comp2 = sig02 * pred[0] + cp[CP_DELTA + 2] * pred[2]
    for i in range(3):
        track = yg[i] * s_gamma + yt[i] * s_tau[0] + yt[3 + i] * s_tau[1] + yt[6 + i] * s_tau[2]
        comp = comp0 if i == 0 else (comp1 if i == 1 else comp2)
        a_dot[i] = -cp[CP_UPSILON + i] * (track + comp)
        t_dot[i] = cp[CP_PSI + i] * s_tau[i]


@njit(cache=True)
def _project(v: float, bound: float) -> float:
    if v > bound:
        return bound
    if v < -bound:
        return -bound
    return v


@njit(cache=True)
def integrate_estimates(cp: np.ndarray, cs: np.ndarray, a_dot: np.ndarray,
                        t_dot: np.ndarray) -> None:
    """Euler step of the estimates, projected onto their physical bounds."""
    dt = cp[CP_DT]
    cs[CS_A_HAT] = _project(cs[CS_A_HAT] + dt * a_dot[0], cp[CP_BOUND_T_O])
    cs[CS_A_HAT + 1] = _project(cs[CS_A_HAT + 1] + dt * a_dot[1], cp[CP_BOUND_EPS])
    cs[CS_A_HAT + 2] = _project(cs[CS_A_HAT + 2] + dt * a_dot[2], cp[CP_BOUND_EPS])
    for i in range(3):
        cs[CS_TAU_HAT + i] = _project(cs[CS_TAU_HAT + i] + dt * t_dot[i], cp[CP_BOUND_TAU + i])

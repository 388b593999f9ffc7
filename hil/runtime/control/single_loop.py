"""The single-loop adaptive flight controller (Chirarattananon, Ma, Wood, ICRA 2014).

Each function is one equation of docs/controller.md (paper numbers in brackets); the
signs are the ones derived there and proven by tests/test_controller_signs.py.
Conventions: R = [x y z] body axes as columns (row-major storage, R_ij = R[3i+j]
with 1-based names below), omega in the body frame, g = (0, 0, -g), the torque
offset enters the plant as +tau_o and is cancelled by tau_c = -tau_o_hat.

Two deliberate, documented departures from the printed paper:
- eq. 14 uses the exact inverse 1/(R33 + eps_x R31 - eps_y R32) of which the
  paper's bracket is the first-order expansion (identical to first order; exact
  makes the ideal-loop identity exact);
- the lateral law keeps the Gamma' term of d/dt(r_r/Gamma) (the paper drops it by
  assuming constant thrust); Gamma' = gamma (T_c - T_o_hat - Gamma) is known from
  the altitude law, so this costs nothing and removes a transient error.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.runtime.control.adaptation import adapt_rates, integrate_estimates, predictor_update
from hil.runtime.control.layout import (
    CD_ADAPTING,
    CD_GAMMA,
    CD_S_GAMMA,
    CD_S_TAU,
    CD_SAT,
    CP_ADAPT_ON,
    CP_G,
    CP_GAMMA_FLOOR,
    CP_GAMMA_LAG,
    CP_J,
    CP_K_GAMMA,
    CP_K_TAU,
    CP_L1,
    CP_L2,
    CP_L3,
    CP_LAMBDA1,
    CP_LAMBDA2,
    CP_MIN_AIRBORNE_TICKS,
    CP_THRUST_MAX,
    CP_TORQUE_MAX,
    CS_A_HAT,
    CS_AIRBORNE_TICKS,
    CS_LAST_TC,
    CS_TAU_HAT,
    CSAT_THRUST,
    CSAT_TORQUE,
    CW_ADOT,
    CW_B,
    CW_BDOT,
    CW_DRR3,
    CW_R3HAT,
    CW_RR3,
    CW_TDOT,
    CW_YG,
    CW_YT,
)
from hil.runtime.estimator import ES_ACC, ES_OMEGA, ES_OMEGA_DOT, ES_POS, ES_R, ES_VEL

LEVEL_GAIN = 20.0  # 1/s: attitude-hold stiffness on the ground / below the Gamma floor



@njit(cache=True)
def measured_thrust(acc: np.ndarray, g: float) -> float:
    """Gamma = |r'' - g| with g = (0, 0, -g)."""
    return np.sqrt(acc[0] ** 2 + acc[1] ** 2 + (acc[2] + g) ** 2)


@njit(cache=True)
def altitude_surface(est: np.ndarray, ref: np.ndarray, lam1: float, lam2: float):
    """[6] S_Gamma = Z'' - Z''_r, and d/dt Z''_r = Z_d''' - L1 (Z'' - Z_d'') - L2 (Z' - Z_d')."""
    ez = est[ES_POS + 2] - ref[0, 2]
    ezd = est[ES_VEL + 2] - ref[1, 2]
    ezdd = est[ES_ACC + 2] - ref[2, 2]
    zr_dd = ref[2, 2] - lam1 * ezd - lam2 * ez
    s_gamma = est[ES_ACC + 2] - zr_dd
    dzr_dd = ref[3, 2] - lam1 * ezdd - lam2 * ezd
    return s_gamma, dzr_dd


@njit(cache=True)
def altitude_mu(rot: np.ndarray, w: np.ndarray, gam: float, ex: float, ey: float,
                dzr_dd: float) -> float:
    """mu of eq. 14: the known part of S_Gamma' not carried by the thrust lag."""
    r31, r32, r33 = rot[6], rot[7], rot[8]
    return (gam * ex * (-r33 * w[1] + r32 * w[2]) + gam * ey * (-r33 * w[0] + r31 * w[2])
            + gam * (r31 * w[1] - r32 * w[0]) - dzr_dd)


@njit(cache=True)
def thrust_projection(rot: np.ndarray, ex: float, ey: float) -> float:
    """c = R33 + eps_x R31 - eps_y R32: the vertical share of the thrust direction."""
    return rot[8] + ex * rot[6] - ey * rot[7]


@njit(cache=True)
def altitude_law(t_o_hat: float, gam: float, c_hat: float, mu: float, s_gamma: float,
                 k_gamma: float, gamma_lag: float) -> float:
    """[14] T_c = T_o_hat + Gamma - (mu + K_Gamma S_Gamma) / (gamma c_hat)."""
    if c_hat < 0.2:  # beyond ~78 deg of tilt the vertical channel has no authority
        c_hat = 0.2
    return t_o_hat + gam - (mu + k_gamma * s_gamma) / (gamma_lag * c_hat)


@njit(cache=True)
def lateral_reference(est: np.ndarray, ref: np.ndarray, l1: float, l2: float, l3: float,
                      out: np.ndarray) -> None:
    """[8] r_r^(3) = r_d''' - l1 (r'' - r_d'') - l2 (r' - r_d') - l3 (r - r_d)."""
    for i in range(3):
        out[i] = (ref[3, i] - l1 * (est[ES_ACC + i] - ref[2, i])
                  - l2 * (est[ES_VEL + i] - ref[1, i]) - l3 * (est[ES_POS + i] - ref[0, i]))


@njit(cache=True)
def axis_rates(rot: np.ndarray, w: np.ndarray, i: int) -> float:
    """Component i (world) of (x', y', z') stacked: index 0..2 x', 3..5 y', 6..8 z'."""
    axis = i // 3
    c = i % 3
    xh = rot[3 * c + 0]
    yh = rot[3 * c + 1]
    zh = rot[3 * c + 2]
    if axis == 0:
        return w[2] * yh - w[1] * zh  # x' = wz y - wy z
    if axis == 1:
        return w[0] * zh - w[2] * xh  # y' = wx z - wz x
    return w[1] * xh - w[0] * yh  # z' = wy x - wx y


@njit(cache=True)
def jerk_estimate(rot: np.ndarray, w: np.ndarray, gam: float, ex: float, ey: float,
                  out: np.ndarray) -> None:
    """[16] r_hat^(3) = Gamma (z' + eps_x x' - eps_y y')."""
    for c in range(3):
        out[c] = gam * (axis_rates(rot, w, 6 + c) + ex * axis_rates(rot, w, c)
                        - ey * axis_rates(rot, w, 3 + c))


@njit(cache=True)
def lateral_reference_rate(est: np.ndarray, ref: np.ndarray, r3hat: np.ndarray, l1: float,
                           l2: float, l3: float, out: np.ndarray) -> None:
    """[18] d/dt r_r^(3) = r_d'''' - l1 (r_hat''' - r_d''') - l2 (r'' - r_d'') - l3 (r' - r_d')."""
    for i in range(3):
        out[i] = (ref[4, i] - l1 * (r3hat[i] - ref[3, i]) - l2 * (est[ES_ACC + i] - ref[2, i])
                  - l3 * (est[ES_VEL + i] - ref[1, i]))


@njit(cache=True)
def lateral_surface(rot: np.ndarray, w: np.ndarray, rr3: np.ndarray, gam_l: float, ex: float,
                    ey: float, b: np.ndarray, s_tau: np.ndarray) -> None:
    """[17] S_tau = omega + b, b = (-eps_x wz + r_r.y/G, eps_y wz - r_r.x/G, 0)."""
    rr_x = rr3[0] * rot[0] + rr3[1] * rot[3] + rr3[2] * rot[6]
    rr_y = rr3[0] * rot[1] + rr3[1] * rot[4] + rr3[2] * rot[7]
    b[0] = -ex * w[2] + rr_y / gam_l
    b[1] = ey * w[2] - rr_x / gam_l
    b[2] = 0.0
    for i in range(3):
        s_tau[i] = w[i] + b[i]


@njit(cache=True)
def lateral_surface_rate(rot: np.ndarray, w: np.ndarray, wz_dot: float, rr3: np.ndarray,
                         drr3: np.ndarray, gam_l: float, gam_dot: float, ex: float, ey: float,
                         dex: float, dey: float, out: np.ndarray) -> None:
    """d/dt b (estimated): the feed-forward the torque law cancels (docs/controller.md)."""
    rr_x = rr3[0] * rot[0] + rr3[1] * rot[3] + rr3[2] * rot[6]
    rr_y = rr3[0] * rot[1] + rr3[1] * rot[4] + rr3[2] * rot[7]
    d_rr_x = drr3[0] * rot[0] + drr3[1] * rot[3] + drr3[2] * rot[6]
    d_rr_y = drr3[0] * rot[1] + drr3[1] * rot[4] + drr3[2] * rot[7]
    rr_dx = 0.0
    rr_dy = 0.0
    for c in range(3):
        rr_dx += rr3[c] * axis_rates(rot, w, c)
        rr_dy += rr3[c] * axis_rates(rot, w, 3 + c)
    inv = 1.0 / gam_l
    out[0] = -dex * w[2] - ex * wz_dot + inv * (d_rr_y + rr_dy) - gam_dot * inv * inv * rr_y
    out[1] = dey * w[2] + ey * wz_dot - inv * (d_rr_x + rr_dx) + gam_dot * inv * inv * rr_x
    out[2] = 0.0


@njit(cache=True)
def torque_law(tau_hat: np.ndarray, b: np.ndarray, jv: np.ndarray, w: np.ndarray,
               bdot: np.ndarray, k_tau: np.ndarray, s_tau: np.ndarray, out: np.ndarray) -> None:
    """tau_c = -tau_o_hat - b x J omega - J b' - K_tau S_tau."""
    hx, hy, hz = jv[0] * w[0], jv[1] * w[1], jv[2] * w[2]
    cx = b[1] * hz - b[2] * hy
    cy = b[2] * hx - b[0] * hz
    cz = b[0] * hy - b[1] * hx
    out[0] = -tau_hat[0] - cx - jv[0] * bdot[0] - k_tau[0] * s_tau[0]
    out[1] = -tau_hat[1] - cy - jv[1] * bdot[1] - k_tau[1] * s_tau[1]
    out[2] = -tau_hat[2] - cz - jv[2] * bdot[2] - k_tau[2] * s_tau[2]


@njit(cache=True)
def altitude_regressor(rot: np.ndarray, w: np.ndarray, gam: float, c_hat: float, mu: float,
                       k_gamma: float, s_gamma: float, gamma_lag: float,
                       out: np.ndarray) -> None:
    """[15] Y_Gamma with S_Gamma' = -K S_Gamma + Y_Gamma a_tilde (+ 2nd order).

    Derived from the plant: the exact-inverse law leaves
    gamma c_hat T~_o + Gamma eps~ terms of mu, and (eps~_x R31 - eps~_y R32)(mu + K S)/c_hat.
    """
    r31, r32, r33 = rot[6], rot[7], rot[8]
    if c_hat < 0.2:
        c_hat = 0.2
    m = (mu + k_gamma * s_gamma) / c_hat
    out[0] = gamma_lag * c_hat
    out[1] = -gam * (-r33 * w[1] + r32 * w[2]) + r31 * m
    out[2] = -gam * (-r33 * w[0] + r31 * w[2]) - r32 * m


@njit(cache=True)
def lateral_regressor(jv: np.ndarray, rot: np.ndarray, w: np.ndarray, rr3: np.ndarray,
                      gam_l: float, l1: float, gamma_lag: float, out: np.ndarray) -> None:
    """[20] Y_tau (3 x 3, row-major) with J S_tau' = -K S - S x J w - tau~_o + Y_tau a~.

    The paper's entries (x, eps_x) = l1 Jx wz and (y, eps_y) = -l1 Jy wz come from
    r_hat''' - r''' = Gamma (eps~_x x' - eps~_y y'). Because our law also feeds forward
    Gamma' = gamma (T_c - T_o_hat - Gamma), whose error is gamma T~_o, column T_o gets
    (x) -gamma Jx (r_r.y)/Gamma^2 and (y) +gamma Jy (r_r.x)/Gamma^2.
    """
    rr_x = rr3[0] * rot[0] + rr3[1] * rot[3] + rr3[2] * rot[6]
    rr_y = rr3[0] * rot[1] + rr3[1] * rot[4] + rr3[2] * rot[7]
    for i in range(9):
        out[i] = 0.0
    inv2 = 1.0 / (gam_l * gam_l)
    out[0] = -gamma_lag * jv[0] * rr_y * inv2
    out[1] = l1 * jv[0] * w[2]
    out[3] = gamma_lag * jv[1] * rr_x * inv2
    out[5] = -l1 * jv[1] * w[2]


@njit(cache=True)
def level_hold(rot: np.ndarray, w: np.ndarray, tau_hat: np.ndarray, k_tau: np.ndarray,
               out: np.ndarray) -> None:
    """Below the Gamma floor (ground, take-off): keep the body level, no lateral law."""
    out[0] = -tau_hat[0] - k_tau[0] * (w[0] + LEVEL_GAIN * rot[7])
    out[1] = -tau_hat[1] - k_tau[1] * (w[1] - LEVEL_GAIN * rot[6])
    out[2] = -tau_hat[2] - k_tau[2] * w[2]


@njit(cache=True)
def clamp(v: float, lo: float, hi: float) -> float:
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True)
def altitude_step(cp: np.ndarray, est: np.ndarray, ref: np.ndarray, rot: np.ndarray,
                  w: np.ndarray, gam: float, t_o_hat: float, ex: float, ey: float):
    """The altitude half of a tick, shared by both controllers: [6] and [14], clamped.

    Returns (T_c, saturation bits, S_Gamma, mu, c_hat).
    """
    s_gamma, dzr_dd = altitude_surface(est, ref, cp[CP_LAMBDA1], cp[CP_LAMBDA2])
    mu = altitude_mu(rot, w, gam, ex, ey, dzr_dd)
    c_hat = thrust_projection(rot, ex, ey)
    t_raw = altitude_law(t_o_hat, gam, c_hat, mu, s_gamma, cp[CP_K_GAMMA], cp[CP_GAMMA_LAG])
    t_c = clamp(t_raw, 0.0, cp[CP_THRUST_MAX])
    return t_c, (CSAT_THRUST if t_c != t_raw else 0), s_gamma, mu, c_hat


@njit(cache=True)
def single_loop_step(cp: np.ndarray, cs: np.ndarray, est: np.ndarray, ref: np.ndarray,
                     allow_adapt: bool, drive_sat: int, work: np.ndarray, out: np.ndarray,
                     diag: np.ndarray) -> int:
    """One tick of the single-loop controller: writes the wrench ``out[4]``.

    Returns saturation flags. Adaptation runs only when allowed by the caller
    (armed, no cut-off), airborne long enough, and nothing saturated.
    """
    g = cp[CP_G]
    gamma_lag = cp[CP_GAMMA_LAG]
    jv = cp[CP_J:CP_J + 3]
    k_tau = cp[CP_K_TAU:CP_K_TAU + 3]
    rot = est[ES_R:ES_R + 9]
    w = est[ES_OMEGA:ES_OMEGA + 3]
    a_hat = cs[CS_A_HAT:CS_A_HAT + 3]
    tau_hat = cs[CS_TAU_HAT:CS_TAU_HAT + 3]
    t_o_hat, ex, ey = a_hat[0], a_hat[1], a_hat[2]

    gam = measured_thrust(est[ES_ACC:ES_ACC + 3], g)
    floor = cp[CP_GAMMA_FLOOR]
    airborne = gam >= floor
    gam_l = gam if airborne else floor

    # altitude [6], [14]
    t_c, sat, s_gamma, mu, c_hat = altitude_step(cp, est, ref, rot, w, gam, t_o_hat, ex, ey)

    # predictor [21]-[23] on the thrust actually commanded last tick
    predictor_update(cp, cs, est, cs[CS_LAST_TC], work)

    # lateral [8], [16], [18], [17]
    rr3 = work[CW_RR3:CW_RR3 + 3]
    r3hat = work[CW_R3HAT:CW_R3HAT + 3]
    drr3 = work[CW_DRR3:CW_DRR3 + 3]
    b = work[CW_B:CW_B + 3]
    bdot = work[CW_BDOT:CW_BDOT + 3]
    s_tau = diag[CD_S_TAU:CD_S_TAU + 3]
    lateral_reference(est, ref, cp[CP_L1], cp[CP_L2], cp[CP_L3], rr3)
    jerk_estimate(rot, w, gam, ex, ey, r3hat)
    lateral_reference_rate(est, ref, r3hat, cp[CP_L1], cp[CP_L2], cp[CP_L3], drr3)
    lateral_surface(rot, w, rr3, gam_l, ex, ey, b, s_tau)

    # adaptation [24]-[28]
    if airborne:
        cs[CS_AIRBORNE_TICKS] += 1.0
    else:
        cs[CS_AIRBORNE_TICKS] = 0.0
    adapting = (cp[CP_ADAPT_ON] > 0.0 and allow_adapt and airborne and drive_sat == 0
                and sat == 0 and cs[CS_AIRBORNE_TICKS] >= cp[CP_MIN_AIRBORNE_TICKS])
    a_dot = work[CW_ADOT:CW_ADOT + 3]
    t_dot = work[CW_TDOT:CW_TDOT + 3]
    if adapting:
        altitude_regressor(rot, w, gam, c_hat, mu, cp[CP_K_GAMMA], s_gamma, gamma_lag,
                           work[CW_YG:CW_YG + 3])
        lateral_regressor(jv, rot, w, rr3, gam_l, cp[CP_L1], gamma_lag,
                          work[CW_YT:CW_YT + 9])
        adapt_rates(cp, cs, s_gamma, s_tau, rot, work)
    else:
        for i in range(3):
            a_dot[i] = 0.0
            t_dot[i] = 0.0

    # torque law
    tau = out[1:4]
    if airborne:
        gam_dot = gamma_lag * (t_c - t_o_hat - gam)
        lateral_surface_rate(rot, w, est[ES_OMEGA_DOT + 2], rr3, drr3, gam_l, gam_dot, ex, ey,
                             a_dot[1], a_dot[2], bdot)
        torque_law(tau_hat, b, jv, w, bdot, k_tau, s_tau, tau)
    else:
        level_hold(rot, w, tau_hat, k_tau, tau)
    for i in range(3):
        tmax = cp[CP_TORQUE_MAX + i]
        v = clamp(tau[i], -tmax, tmax)
        if v != tau[i]:
            sat |= CSAT_TORQUE
        tau[i] = v
    out[0] = t_c

    if adapting:
        integrate_estimates(cp, cs, a_dot, t_dot)
    cs[CS_LAST_TC] = t_c

    diag[CD_S_GAMMA] = s_gamma
    diag[CD_GAMMA] = gam
    diag[CD_ADAPTING] = 1.0 if adapting else 0.0
    diag[CD_SAT] = sat
    return sat

"""The cascaded baseline controller (the paper's Fig. 3, its ref. [10]: Ma et al. 2013).

It exists so the single-loop controller can be compared against the design it
replaced, on identical trajectories, noise and seeds. The structure is the classic
one, and the point of the comparison is exactly its assumption:

  lateral:  a_d = r_d'' - Kd (r' - r_d') - Kp (r - r_d)            (PD + feed-forward)
            z_d = (a_dx, a_dy, g + Z_d'') / |.|, tilt clamped to tilt_max
            -> an attitude *setpoint*; the lateral loop assumes the attitude follows
               it like a fast first-order lag (rate K_att), so no jerk / snap
               feed-forward reaches the torques (the single loop's r^(3), r^(4)).
  attitude: e   = t x z_d in the body frame, t the (misaligned) thrust direction,
                  yaw component dropped (yaw is only rate-damped)
            w_d = K_att e                      (the assumed first-order attitude loop)
            S   = w - w_d                      (S_z = w_z: yaw rate to zero)
            tau = -tau_o_hat - K_tau S  =  -tau_o_hat + K_tau K_att e - K_tau w
  altitude: exactly the single-loop law (eq. 14), imported, not copied.

Adaptation, kept so the comparison isolates the structure rather than the trim:
the same composite law as the single loop with the lateral regressor Y_tau set to
zero (it belongs to the single-loop surface, whose b contains r_r^(3)/Gamma).
With S = w - w_d, J S' ~= -K_tau S - tau~_o (neglecting w_d'), so V = 1/2 S^T J S +
1/2 tau~^T Psi^-1 tau~ gives the same tau_o_hat' = +Psi S as the single loop; at rest
S = -K_att e, so this is an integral on the attitude error (plus a rate term),
which is what a hand-trimmed cascaded robot approximates. T_o and eps come from
the altitude regressor and the predictor, identical to the single loop; eps_hat
enters here through the thrust direction t = z + eps_x x - eps_y y that the
attitude loop aligns with z_d.

Below the Gamma floor (ground, take-off) the setpoint is level (z_d = e_z).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.core.fields import Layout
from hil.runtime.control.adaptation import adapt_rates, integrate_estimates, predictor_update
from hil.runtime.control.layout import (
    CD_ADAPTING,
    CD_GAMMA,
    CD_S_GAMMA,
    CD_S_TAU,
    CD_SAT,
    CP_ADAPT_ON,
    CP_CAS_KATT,
    CP_CAS_KD,
    CP_CAS_KP,
    CP_CAS_TILT_MAX,
    CP_G,
    CP_GAMMA_FLOOR,
    CP_GAMMA_LAG,
    CP_K_GAMMA,
    CP_K_TAU,
    CP_MIN_AIRBORNE_TICKS,
    CP_TORQUE_MAX,
    CS_A_HAT,
    CS_AIRBORNE_TICKS,
    CS_LAST_TC,
    CS_TAU_HAT,
    CSAT_TORQUE,
    CW_ADOT,
    CW_TDOT,
    CW_YG,
    CW_YT,
)
from hil.runtime.control.single_loop import (
    altitude_regressor,
    altitude_step,
    clamp,
    measured_thrust,
)
from hil.runtime.estimator import ES_ACC, ES_OMEGA, ES_POS, ES_R, ES_VEL

# The gains are ``[controller.cascaded]`` in configs/default.toml. Chosen on the shipped
# hover and traj_1s/traj_2s with the default 4 ms latency, noise and drag, and kept only if
# they also fly without drag and at 8 ms latency: Kp, Kd put a critically damped double
# pole at 10 rad/s; K_att = 15 1/s on the attitude error; K_att = 20 tracked better with
# drag but lost its damping without it (the drag's rotational damping was holding it up).

# Scratch slots. The single-loop lateral slots (CW_RR3 .. CW_BDOT, below CW_YG) are free here
# because only one controller runs per tick; the adaptation slots keep their meaning.
CASCADED_WORK = Layout("CW_CAS_", (
    ("acc_d", 3, "desired acceleration a_d (world)"),
    ("zd", 3, "desired thrust direction z_d (world, unit)"),
    ("err", 3, "attitude error e (body)"),
))
CW_CAS_ACC_D = CASCADED_WORK.ACC_D
CW_CAS_ZD = CASCADED_WORK.ZD
CW_CAS_ERR = CASCADED_WORK.ERR
assert CASCADED_WORK.size <= CW_YG, "the cascaded slots must stay inside the lateral ones"


@njit(cache=True)
def desired_acceleration(est: np.ndarray, ref: np.ndarray, kp: float, kd: float,
                         out: np.ndarray) -> None:
    """Lateral PD + feed-forward: a_d = r_d'' - Kd (r' - r_d') - Kp (r - r_d) (x, y).

    z carries only the feed-forward Z_d'': the altitude law owns the vertical error,
    and feeding its PD into the direction too would couple z noise into the tilt.
    """
    for i in range(2):
        out[i] = (ref[2, i] - kd * (est[ES_VEL + i] - ref[1, i])
                  - kp * (est[ES_POS + i] - ref[0, i]))
    out[2] = ref[2, 2]


@njit(cache=True)
def thrust_direction_setpoint(acc_d: np.ndarray, g: float, tilt_max: float,
                              out: np.ndarray) -> None:
    """z_d = (a_d - g_vec)/|.|, its tilt from vertical clamped to ``tilt_max``.

    The clamp scales the horizontal part only, so a large position error asks for
    the steepest allowed tilt in the right direction instead of an unflyable one.
    """
    hx = acc_d[0]
    hy = acc_d[1]
    v = acc_d[2] + g
    if v < 0.1 * g:  # never ask for a downward-pointing thrust axis
        v = 0.1 * g
    h = np.sqrt(hx * hx + hy * hy)
    hmax = v * np.tan(tilt_max)
    if h > hmax:
        s = hmax / h
        hx *= s
        hy *= s
    n = np.sqrt(hx * hx + hy * hy + v * v)
    out[0] = hx / n
    out[1] = hy / n
    out[2] = v / n


@njit(cache=True)
def attitude_error(rot: np.ndarray, ex: float, ey: float, z_d: np.ndarray,
                   out: np.ndarray) -> None:
    """e = t x z_d in the body frame, t = (eps_x, -eps_y, 1)/|.| the thrust axis.

    Rotating the body about +e turns the thrust axis towards z_d, so a positive
    component asks for a positive rate. The yaw component is dropped: yaw is
    unobservable in the thrust direction and only damped.
    """
    # z_d in body coordinates: R^T z_d (R row-major, columns are the body axes)
    zb0 = rot[0] * z_d[0] + rot[3] * z_d[1] + rot[6] * z_d[2]
    zb1 = rot[1] * z_d[0] + rot[4] * z_d[1] + rot[7] * z_d[2]
    zb2 = rot[2] * z_d[0] + rot[5] * z_d[1] + rot[8] * z_d[2]
    n = np.sqrt(ex * ex + ey * ey + 1.0)
    t0 = ex / n
    t1 = -ey / n
    t2 = 1.0 / n
    out[0] = t1 * zb2 - t2 * zb1
    out[1] = t2 * zb0 - t0 * zb2
    out[2] = 0.0


@njit(cache=True)
def attitude_torque(tau_hat: np.ndarray, w: np.ndarray, err: np.ndarray, k_att: float,
                    k_tau: np.ndarray, s_att: np.ndarray, out: np.ndarray) -> None:
    """S = w - K_att e (S_z = w_z); tau = -tau_o_hat - K_tau S."""
    for i in range(3):
        s_att[i] = w[i] - k_att * err[i]
        out[i] = -tau_hat[i] - k_tau[i] * s_att[i]


@njit(cache=True)
def cascaded_step(cp: np.ndarray, cs: np.ndarray, est: np.ndarray, ref: np.ndarray,
                  allow_adapt: bool, drive_sat: int, work: np.ndarray, out: np.ndarray,
                  diag: np.ndarray) -> int:
    """One tick of the cascaded baseline: writes the wrench ``out[4]`` (T_c, tau_c).

    Same interface, diagnostics and saturation flags as ``single_loop_step`` so the
    kernel can dispatch on ``cp[CP_KIND]``; CD_S_TAU holds the attitude surface S.
    """
    g = cp[CP_G]
    gamma_lag = cp[CP_GAMMA_LAG]
    k_tau = cp[CP_K_TAU:CP_K_TAU + 3]
    rot = est[ES_R:ES_R + 9]
    w = est[ES_OMEGA:ES_OMEGA + 3]
    a_hat = cs[CS_A_HAT:CS_A_HAT + 3]
    tau_hat = cs[CS_TAU_HAT:CS_TAU_HAT + 3]
    t_o_hat, ex, ey = a_hat[0], a_hat[1], a_hat[2]

    gam = measured_thrust(est[ES_ACC:ES_ACC + 3], g)
    airborne = gam >= cp[CP_GAMMA_FLOOR]

    # altitude: the single-loop law [6], [14]
    t_c, sat, s_gamma, mu, c_hat = altitude_step(cp, est, ref, rot, w, gam, t_o_hat, ex, ey)

    # predictor [21]-[23] on the thrust actually commanded last tick
    predictor_update(cp, cs, est, cs[CS_LAST_TC], work)

    # lateral -> attitude setpoint (level below the Gamma floor)
    acc_d = work[CW_CAS_ACC_D:CW_CAS_ACC_D + 3]
    z_d = work[CW_CAS_ZD:CW_CAS_ZD + 3]
    err = work[CW_CAS_ERR:CW_CAS_ERR + 3]
    if airborne:
        desired_acceleration(est, ref, cp[CP_CAS_KP], cp[CP_CAS_KD], acc_d)
        thrust_direction_setpoint(acc_d, g, cp[CP_CAS_TILT_MAX], z_d)
    else:
        z_d[0] = 0.0
        z_d[1] = 0.0
        z_d[2] = 1.0
    attitude_error(rot, ex, ey, z_d, err)

    # attitude loop
    s_att = diag[CD_S_TAU:CD_S_TAU + 3]
    tau = out[1:4]
    attitude_torque(tau_hat, w, err, cp[CP_CAS_KATT], k_tau, s_att, tau)
    for i in range(3):
        tmax = cp[CP_TORQUE_MAX + i]
        v = clamp(tau[i], -tmax, tmax)
        if v != tau[i]:
            sat |= CSAT_TORQUE
        tau[i] = v
    out[0] = t_c

    # adaptation: single-loop composite law with Y_tau = 0, tau_o_hat' = Psi S
    if airborne:
        cs[CS_AIRBORNE_TICKS] += 1.0
    else:
        cs[CS_AIRBORNE_TICKS] = 0.0
    adapting = (cp[CP_ADAPT_ON] > 0.0 and allow_adapt and airborne and drive_sat == 0
                and sat == 0 and cs[CS_AIRBORNE_TICKS] >= cp[CP_MIN_AIRBORNE_TICKS])
    if adapting:
        altitude_regressor(rot, w, gam, c_hat, mu, cp[CP_K_GAMMA], s_gamma, gamma_lag,
                           work[CW_YG:CW_YG + 3])
        for i in range(9):
            work[CW_YT + i] = 0.0
        adapt_rates(cp, cs, s_gamma, s_att, rot, work)
        integrate_estimates(cp, cs, work[CW_ADOT:CW_ADOT + 3], work[CW_TDOT:CW_TDOT + 3])
    else:
        for i in range(3):
            work[CW_ADOT + i] = 0.0
            work[CW_TDOT + i] = 0.0
    cs[CS_LAST_TC] = t_c

    diag[CD_S_GAMMA] = s_gamma
    diag[CD_GAMMA] = gam
    diag[CD_ADAPTING] = 1.0 if adapting else 0.0
    diag[CD_SAT] = sat
    return sat

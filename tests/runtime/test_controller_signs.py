"""The three tests of docs/controller.md that settle the signs the seed's text garbles.

1. Regressor identity: on the noise-free plant, finite differences of S_Gamma and
   J S_tau match -K S + Y a~ (+ the stated second-order term), and fail with the
   regressor's sign flipped.
2. Lyapunov: in the ideal closed loop, V = 1/2 S_G^2 + 1/2 S^T J S + 1/2 a~^T U^-1 a~
   + 1/2 t~^T P^-1 t~ does not increase beyond integration error; with the torque
   adaptation's sign flipped it does.
3. Convergence: in the full simulated rig (noise, latency, drag), the estimates
   converge to the true offsets during hover, sign included.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.plant import PX_GAMMA, PX_N, PX_OMEGA, PX_R, plant_step
from hil.runtime.control.adaptation import predictor_update
from hil.runtime.control.layout import (
    CP_GAMMA_LAG,
    CP_J,
    CP_K_GAMMA,
    CP_K_TAU,
    CP_L1,
    CP_L2,
    CP_L3,
    CP_LAMBDA1,
    CP_LAMBDA2,
    CP_PSI,
    CP_UPSILON,
    CS_A_HAT,
    CS_LAST_TC,
    CS_TAU_HAT,
    W_N,
    controller_state,
)
from hil.runtime.control.single_loop import (
    altitude_mu,
    altitude_regressor,
    altitude_surface,
    lateral_reference,
    lateral_regressor,
    lateral_surface,
    measured_thrust,
    single_loop_step,
    thrust_projection,
)
from hil.runtime.estimator import ES_ACC, ES_OMEGA, ES_R
from hil.runtime.trajectory import eval_reference
from tests.support.configs import seeded_config
from tests.support.ideal_loop import (
    DT,
    ideal_config,
    ideal_plant_params,
    random_state,
    true_estimate,
    work_arrays,
)

G = 9.81


def _random_reference(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    coef = np.zeros((1, 3, 10))
    coef[0, :, 0] = [0.0, 0.0, 0.1]
    # moderate feed-forward at t = 0: velocity, acceleration, jerk, snap
    coef[0, :, 1:5] = rng.normal(0, 1.0, (3, 4)) * [0.05, 0.1, 0.1, 0.05]
    return coef, np.array([0.0, 2.0])


def _surfaces(cp, pp, x, u, t, coef, knots, ex, ey):
    """S_Gamma and S_tau at plant state x (estimates fixed), from the true state."""
    est = true_estimate(pp, x, u, t)
    ref = np.zeros((5, 3))
    eval_reference(coef, knots, t, ref)
    s_g, _ = altitude_surface(est, ref, cp[CP_LAMBDA1], cp[CP_LAMBDA2])
    rr3 = np.zeros(3)
    lateral_reference(est, ref, cp[CP_L1], cp[CP_L2], cp[CP_L3], rr3)
    gam = measured_thrust(est[ES_ACC:ES_ACC + 3], G)
    b, s_tau = np.zeros(3), np.zeros(3)
    lateral_surface(est[ES_R:ES_R + 9], est[ES_OMEGA:ES_OMEGA + 3], rr3, gam, ex, ey, b, s_tau)
    return s_g, s_tau, est, ref, rr3, gam


def _control(cp, cs, pp, x, t, coef, knots):
    """Controller output at state x; omega' inside the estimate made consistent with it."""
    work, u, diag = np.zeros(W_N), np.zeros(4), np.zeros(5 + 5)
    u_prev = np.array([x[PX_GAMMA], 0.0, 0.0, 0.0])
    for _ in range(4):  # omega_z' depends on the torque we are computing: fixed point
        est = true_estimate(pp, x, u_prev, t)
        ref = np.zeros((5, 3))
        eval_reference(coef, knots, t, ref)
        sat = single_loop_step(cp, cs.copy(), est, ref, False, 0, work, u, diag)
        u_prev = u.copy()
    return u, sat


def _fd(pp, x, u, t, h, coef, knots, ex, ey, cp):
    """Central finite differences of S_Gamma and J S_tau along the plant's motion."""
    work = np.zeros((5, PX_N))
    xp, xm = x.copy(), x.copy()
    plant_step(pp, xp, u, t, h, work)
    plant_step(pp, xm, u, t, -h, work)
    sp, tp, *_ = _surfaces(cp, pp, xp, u, t + h, coef, knots, ex, ey)
    sm, tm, *_ = _surfaces(cp, pp, xm, u, t - h, coef, knots, ex, ey)
    jv = cp[CP_J:CP_J + 3]
    return (sp - sm) / (2 * h), jv * (tp - tm) / (2 * h)


@pytest.mark.parametrize("case", range(6))
def test_regressor_identity(case):
    """Analytic S_Gamma' and J S_tau' equal finite differences of the noise-free plant."""
    rng = np.random.default_rng(100 + case)
    cfg = ideal_config(enabled=False)
    cp, *_ = work_arrays(cfg)
    # truth: eps = 0 so the measured thrust equals Gamma exactly; offsets nonzero
    t_o = 0.4
    tau_o = tuple(rng.normal(0, 1e-7, 3))
    pp = ideal_plant_params(cfg, t_o, (0.0, 0.0), tau_o)
    # estimates: errors a~ = (T~_o, eps~_x, eps~_y), tau~_o
    a_t = np.array([rng.normal(0, 0.1), rng.normal(0, 0.01), rng.normal(0, 0.01)])
    tau_t = rng.normal(0, 5e-8, 3)
    est0 = {"thrust_offset_m_s2": t_o + a_t[0], "eps_x_rad": a_t[1], "eps_y_rad": a_t[2],
            "torque_offset_N_m": list(np.array(tau_o) + tau_t)}
    cs = controller_state(est0)
    ex, ey = a_t[1], a_t[2]
    t = 0.5  # inside the reference segment, so t +- h sees the same polynomial
    for _ in range(50):  # the identity holds only where nothing saturates: draw such a state
        coef, knots = _random_reference(rng)
        x = random_state(rng, gamma=G + rng.normal(0, 0.5), tilt=0.05)
        x[0:3] = 0.3 * x[0:3] + [0.0, 0.0, 0.07]
        x[3:6] *= 0.3
        x[PX_OMEGA:PX_OMEGA + 3] *= 0.3
        u, sat = _control(cp, cs, pp, x, t, coef, knots)
        if sat == 0:
            break
    assert sat == 0, "no unsaturated test state found"

    s_g, s_tau, est, ref, rr3, gam = _surfaces(cp, pp, x, u, t, coef, knots, ex, ey)
    rot = est[ES_R:ES_R + 9]
    w = est[ES_OMEGA:ES_OMEGA + 3]
    jv = cp[CP_J:CP_J + 3]
    # regressors at this state
    _, dzr = altitude_surface(est, ref, cp[CP_LAMBDA1], cp[CP_LAMBDA2])
    c_hat = thrust_projection(rot, ex, ey)
    mu = altitude_mu(rot, w, gam, ex, ey, dzr)
    y_g = np.zeros(3)
    altitude_regressor(rot, w, gam, c_hat, mu, cp[CP_K_GAMMA], s_g, cp[CP_GAMMA_LAG], y_g)
    y_t = np.zeros(9)
    lateral_regressor(jv, rot, w, rr3, gam, cp[CP_L1], cp[CP_GAMMA_LAG], y_t)
    y_t = y_t.reshape(3, 3)

    fd_g, fd_t = _fd(pp, x, u, t, 2e-6, coef, knots, ex, ey, cp)

    second = cp[CP_GAMMA_LAG] * a_t[0] * (-rot[6] * a_t[1] + rot[7] * a_t[2])
    pred_g = -cp[CP_K_GAMMA] * s_g + y_g @ a_t + second
    k_tau = cp[CP_K_TAU:CP_K_TAU + 3]
    pred_t = -k_tau * s_tau - np.cross(s_tau, jv * w) - tau_t + y_t @ a_t

    scale_g = abs(cp[CP_K_GAMMA] * s_g) + abs(y_g @ a_t) + 1e-3
    assert fd_g == pytest.approx(pred_g, abs=1e-4 * scale_g)
    scale_t = np.abs(k_tau * s_tau).max() + np.abs(tau_t).max()
    assert np.allclose(fd_t, pred_t, atol=1e-4 * scale_t)
    # the test can fail: with the regressors' signs flipped the identity breaks
    wrong_g = -cp[CP_K_GAMMA] * s_g - y_g @ a_t + second
    assert abs(fd_g - wrong_g) > 1e-2 * abs(y_g @ a_t)
    wrong_t = -k_tau * s_tau - np.cross(s_tau, jv * w) + tau_t + y_t @ a_t
    assert not np.allclose(fd_t, wrong_t, atol=1e-4 * scale_t)


def _lyapunov(cp, cs, pp, s_g, s_tau):
    jv = cp[CP_J:CP_J + 3]
    a_t = cs[CS_A_HAT:CS_A_HAT + 3] - np.array([pp[11], pp[6], pp[7]])
    t_t = cs[CS_TAU_HAT:CS_TAU_HAT + 3] - pp[8:11]
    ups = np.abs(cp[CP_UPSILON:CP_UPSILON + 3])
    psi = np.abs(cp[CP_PSI:CP_PSI + 3])
    return (0.5 * s_g**2 + 0.5 * np.sum(jv * s_tau**2) + 0.5 * np.sum(a_t**2 / ups)
            + 0.5 * np.sum(t_t**2 / psi))


def _ideal_run(seed: int, n_ticks: int, flip_adaptation: bool = False):
    """The controller on its own model (no drag/noise/latency), fed the true state."""
    rng = np.random.default_rng(seed)
    cfg = ideal_config(enabled=True, min_airborne_s=0.0)
    cp, work, u, diag = work_arrays(cfg)
    if flip_adaptation:
        cp[CP_UPSILON:CP_UPSILON + 3] *= -1.0
    t_o = 0.3
    tau_o = tuple(rng.normal(0, 1e-7, 3))
    pp = ideal_plant_params(cfg, t_o, (0.0, 0.0), tau_o)
    cs = controller_state({"thrust_offset_m_s2": t_o + 0.1, "eps_x_rad": 0.01,
                           "eps_y_rad": -0.01,
                           "torque_offset_N_m": list(np.array(tau_o) + rng.normal(0, 3e-8, 3))})
    x = random_state(rng, gamma=G, tilt=0.03)
    x[PX_OMEGA:PX_OMEGA + 3] *= 0.2
    x[PX_GAMMA] = G
    cs[CS_LAST_TC] = G + t_o
    coef = np.zeros((1, 3, 10))
    coef[0, :, 0] = [0.0, 0.0, 0.1]
    knots = np.array([0.0, 10.0])
    ref = np.zeros((5, 3))
    pwork = np.zeros((5, PX_N))
    v = np.zeros(n_ticks)
    u_prev = np.array([G + t_o, 0, 0, 0])
    for k in range(n_ticks):
        t = k * DT
        est = true_estimate(pp, x, u_prev, t)
        eval_reference(coef, knots, t, ref)
        sat = single_loop_step(cp, cs, est, ref, True, 0, work, u, diag)
        assert sat == 0
        s_g, s_tau, *_ = _surfaces(cp, pp, x, u, t, coef, knots, cs[CS_A_HAT + 1],
                                   cs[CS_A_HAT + 2])
        v[k] = _lyapunov(cp, cs, pp, s_g, s_tau)
        u_prev = u.copy()
        plant_step(pp, x, u, t, DT, pwork)
    return v


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lyapunov_non_increasing(seed):
    """V(t) never increases beyond integration error in the ideal closed loop."""
    v = _ideal_run(seed, 3000)
    dv = np.diff(v)
    assert v[-1] < 0.5 * v[0]
    # per-tick increase bounded by the discretisation error of one tick
    assert dv.max() <= 2e-3 * v[0] * DT * 1e3, f"V rose by {dv.max():.3e} (V0 {v[0]:.3e})"


def test_lyapunov_detects_wrong_sign():
    """The same check fails when the adaptive law for a = (T_o, eps) has the wrong sign."""
    v = _ideal_run(1, 3000, flip_adaptation=True)
    assert np.diff(v).max() > 2e-3 * v[0] * DT * 1e3 or v[-1] > v[0]


def test_predictor_error_is_w_times_parameter_error():
    """eps = W a~ (eq. 23) on the ideal plant at hover, so (W^T W)^-1 W^T eps recovers a~."""
    from hil.runtime.control.adaptation import composite_term
    from hil.runtime.control.layout import W_EPS, W_PRED, W_WMAT

    cfg = ideal_config(enabled=True)
    cp, work, u, diag = work_arrays(cfg)
    t_o = 0.5
    pp = ideal_plant_params(cfg, t_o, (0.0, 0.0), (0.0, 0.0, 0.0))
    a_hat = np.array([0.2, 0.01, -0.02])
    cs = controller_state({"thrust_offset_m_s2": a_hat[0], "eps_x_rad": a_hat[1],
                           "eps_y_rad": a_hat[2], "torque_offset_N_m": [0.0, 0.0, 0.0]})
    x = random_state(np.random.default_rng(0), gamma=G, tilt=0.1)
    x[PX_OMEGA:PX_OMEGA + 3] = 0.0
    x[PX_R:PX_R + 9] = np.eye(3).ravel()
    u_hold = np.array([G + t_o, 0.0, 0.0, 0.0])
    pwork = np.zeros((5, PX_N))
    x[3:6] = 0.0
    for k in range(2000):
        est = true_estimate(pp, x, u_hold, k * DT)
        predictor_update(cp, cs, est, G + t_o, work)
        plant_step(pp, x, u_hold, k * DT, DT, pwork)
    ok = composite_term(work[W_WMAT:W_WMAT + 9], work[W_EPS:W_EPS + 3], 1e-9,
                        work[W_PRED:W_PRED + 3])
    assert ok
    # at level hover only the T_o column is excited: that component is exact
    assert work[W_PRED] == pytest.approx(a_hat[0] - t_o, rel=1e-3)


@pytest.mark.parametrize("robot_seed", [0, 1, 2])
def test_estimates_converge_to_truth(robot_seed):
    """Full rig (noise, latency, drag, Vicon bytes): tau_o, T_o, eps converge, sign included.

    Ideal actuators, so "truth" is exactly the plant's unknowns; through the voltage
    path the estimates also absorb the robot's actuator-map error (that is their job).
    """
    from hil.rig.lockstep import fly
    from hil.runtime.flight import load_flight

    cfg = seeded_config(robot_seed + 7, robot_seed, 'sim.actuators="wrench"')
    res = fly(cfg, load_flight("hover"), None, duration_s=6.0).summary
    assert res["cutoff"] is None
    e, t = res["estimates"], res["truth"]
    tmax = cfg["robot"]["torque_max_N_m"]
    for i in range(3):
        assert np.sign(e["torque_offset_N_m"][i]) == np.sign(t["torque_offset_N_m"][i])
        # within 5 % of the authority (offsets are 10-30 % of it)
        assert abs(e["torque_offset_N_m"][i] - t["torque_offset_N_m"][i]) < 0.05 * tmax[i]
    assert np.sign(e["thrust_offset_m_s2"]) == np.sign(t["thrust_offset_m_s2"])
    assert abs(e["thrust_offset_m_s2"] - t["thrust_offset_m_s2"]) < 0.05
    for k in ("eps_x_rad", "eps_y_rad"):
        if abs(t[k]) > 0.01:
            assert np.sign(e[k]) == np.sign(t[k])
        assert abs(e[k] - t[k]) < 0.006  # 0.35 deg


def test_adaptation_stops_when_saturated_or_disallowed():
    """No estimate moves while the drive is saturated or the caller forbids adaptation."""
    cfg = ideal_config(enabled=True, min_airborne_s=0.0)
    cp, work, u, diag = work_arrays(cfg)
    pp = ideal_plant_params(cfg, 0.3, (0.0, 0.0), (1e-7, 0.0, 0.0))
    rng = np.random.default_rng(5)
    x = random_state(rng, gamma=G)
    coef, knots = _random_reference(rng)
    for allow, drive_sat in ((False, 0), (True, 1)):
        cs = controller_state(None)
        before = cs.copy()
        est = true_estimate(pp, x, np.array([G, 0, 0, 0]), 0.0)
        ref = np.zeros((5, 3))
        eval_reference(coef, knots, 0.0, ref)
        single_loop_step(cp, cs, est, ref, allow, drive_sat, work, u, diag)
        assert np.array_equal(cs[CS_A_HAT:CS_TAU_HAT + 3], before[CS_A_HAT:CS_TAU_HAT + 3])
    cs = controller_state(None)
    single_loop_step(cp, cs, est, ref, True, 0, work, u, diag)
    assert not np.array_equal(cs[CS_TAU_HAT:CS_TAU_HAT + 3], np.zeros(3))

"""Latency compensation (hil/runtime/predictor.py): the running sums and the closed
forms of the model it carries the estimate forward with. The flights it exists for are
in tests/rig/test_latency_compensation.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.config import ConfigError, load_config
from hil.runtime.estimator import ES_ACC, ES_N, ES_OMEGA, ES_POS, ES_R, ES_VEL
from hil.runtime.predictor import (
    LP_GAMMA,
    LP_N_ROT,
    LP_N_TR,
    LS_ESUM_T,
    LS_SUM_TAU,
    LS_WSUM_TAU,
    MAX_WINDOW_TICKS,
    _resum,
    delays_s,
    predict_state,
    predictor_history,
    predictor_params,
    predictor_push,
    predictor_seed,
    predictor_state,
)


def _pp(n_rot: int, n_tr: int) -> np.ndarray:
    pp = predictor_params(load_config(), 1e-4)
    pp[LP_N_ROT], pp[LP_N_TR] = n_rot, n_tr
    return pp


def _hover_estimate() -> np.ndarray:
    """Level at 10 cm, at rest (a_hat = 0: the measured thrust is g)."""
    est = np.zeros(ES_N)
    est[ES_R:ES_R + 9] = np.eye(3).ravel()
    est[ES_POS + 2] = 0.1
    return est


def test_running_sums_equal_a_recount_after_many_pushes():
    rng = np.random.default_rng(3)
    pp, ps, hist = _pp(173, 251), predictor_state(), predictor_history()
    predictor_seed(pp, ps, hist, 9.81)
    for _ in range(2 * MAX_WINDOW_TICKS + 37):  # past two laps (each lap re-counts)
        predictor_push(pp, ps, hist, rng.normal(size=4) * np.array([1.0, 1e-7, 1e-7, 1e-7]))
    running = ps.copy()
    _resum(pp, ps, hist)
    for i in (LS_SUM_TAU, LS_WSUM_TAU, LS_ESUM_T):
        n = 3 if i != LS_ESUM_T else 1
        np.testing.assert_allclose(running[i:i + n], ps[i:i + n], rtol=1e-9, atol=1e-18)


def test_constant_torque_prediction_matches_the_rigid_body_closed_form():
    pp, ps, hist = _pp(120, 0), predictor_state(), predictor_history()
    predictor_seed(pp, ps, hist, 9.81)
    jz = load_config()["robot"]["inertia_kg_m2"][2]
    tau = 1e-8  # about z only: no gyroscopic coupling, a rotation about one axis
    for _ in range(120):
        predictor_push(pp, ps, hist, np.array([9.81, 0.0, 0.0, tau]))
    est = _hover_estimate()
    est[ES_OMEGA + 2] = 0.3
    out = np.zeros(ES_N)
    predict_state(pp, ps, hist, est, 0.0, 0.0, 0.0, np.zeros(3), out)
    dt, n = 1e-4, 120
    u = tau / jz
    assert out[ES_OMEGA + 2] == pytest.approx(0.3 + n * dt * u, rel=1e-9)
    theta = n * dt * 0.3 + dt * dt * u * n * (n + 1) / 2  # the discrete sum, exactly
    r = out[ES_R:ES_R + 9].reshape(3, 3)
    assert math.atan2(r[1, 0], r[0, 0]) == pytest.approx(theta, rel=1e-9)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_thrust_lag_prediction_matches_its_discrete_solution():
    pp, ps, hist = _pp(0, 200), predictor_state(), predictor_history()
    predictor_seed(pp, ps, hist, 9.81)
    for _ in range(200):  # a thrust step the robot has not felt yet
        predictor_push(pp, ps, hist, np.array([12.0, 0.0, 0.0, 0.0]))
    est = _hover_estimate()  # a_hat = 0: Gamma_hat = g
    out = np.zeros(ES_N)
    predict_state(pp, ps, hist, est, 0.0, 0.0, 0.0, np.zeros(3), out)
    w = math.exp(-pp[LP_GAMMA] * 1e-4)
    gam = 9.81 * w**200 + 12.0 * (1 - w**200)
    assert out[ES_ACC + 2] == pytest.approx(gam - 9.81, rel=1e-9)
    d = 200 * 1e-4  # the acceleration grows over the window: v and r carried with it
    assert out[ES_VEL + 2] == pytest.approx(0.5 * d * (gam - 9.81), rel=1e-9)
    assert out[ES_POS + 2] == pytest.approx(0.1 + d * d * (gam - 9.81) / 6, rel=1e-9)


def test_empty_windows_hand_the_laws_the_estimate_itself():
    pp, ps, hist = _pp(0, 0), predictor_state(), predictor_history()
    predictor_seed(pp, ps, hist, 9.81)
    rng = np.random.default_rng(1)
    est = rng.normal(size=ES_N)
    est[ES_R:ES_R + 9] = np.eye(3).ravel()
    predictor_push(pp, ps, hist, np.array([11.0, 1e-7, -1e-7, 2e-8]))
    out = np.zeros(ES_N)
    predict_state(pp, ps, hist, est, 0.3, 0.01, -0.02, np.array([1e-7, 0.0, 0.0]), out)
    np.testing.assert_array_equal(out, est)


def test_delays_are_derived_from_the_rig_and_checked():
    cfg = load_config(overrides=["vicon.latency_s=0.008"])
    d = delays_s(cfg)
    assert d["d_in_rot"] == pytest.approx(0.008 + 0.001 + 2 / (2 * math.pi * 70.0))
    assert d["d_in_pos"] == pytest.approx(0.008 + 0.001 + 2 / (2 * math.pi * 30.0))
    assert d["d_out"] == 0.0056
    assert delays_s(load_config(overrides=["sim.actuators=wrench"]))["d_out"] == 0.0
    with pytest.raises(ConfigError, match="window"):  # 3 x 70 ms: not compensable
        predictor_params(load_config(overrides=["vicon.latency_s=0.05",
                                                "predictor.attitude_delay_scale=3"]), 1e-4)

"""The cascaded baseline: signs of the attitude and lateral laws, and closed-loop hover.

The sign tests call ``cascaded_step`` directly on hand-built estimates. The
closed-loop test flies the real lockstep kernel, which dispatches on ``cp[CP_KIND]``
(the ``dispatching`` fixture of tests/tools/conftest.py checks that it does).
"""

from __future__ import annotations

import numpy as np
import pytest

import hil.rig.lockstep
from firmware_sim.plant import unknowns_from_config
from hil.core.config import load_config
from hil.runtime.control.cascaded import CW_CAS_ZD, cascaded_step, thrust_direction_setpoint
from hil.runtime.control.layout import (
    CD_ADAPTING,
    CD_GAMMA,
    CD_N,
    CD_SAT,
    CW_N,
    controller_params,
    controller_state,
)
from hil.runtime.control.single_loop import single_loop_step
from hil.runtime.estimator import ES_N, ES_OMEGA, ES_POS, ES_R
from hil.runtime.flight import load_flight
from tests.support.configs import cascaded_config

G = 9.81


GAINS = load_config()["controller"]["cascaded"]  # the shipped [controller.cascaded]


# --- open-loop signs --------------------------------------------------------------------


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _step(pos=(0.0, 0.0, 0.1), rot=None, omega=(0.0, 0.0, 0.0), hovering=True,
          ref_pos=(0.0, 0.0, 0.1), gains=None):
    """One cascaded tick from a hand-built estimate; returns (wrench, work, diag)."""
    cfg = cascaded_config().replace({"controller.kind": "cascaded", **{
        f"controller.cascaded.{k}": v for k, v in (gains or {}).items()}})
    cp = controller_params(cfg, cfg["sim"]["dt_s"])
    cs = controller_state()
    cs[38] = G  # last thrust command: hover
    est = np.zeros(ES_N)
    est[ES_POS:ES_POS + 3] = pos
    # r'' = 0 while hovering gives Gamma = g (airborne); r'' = -g reads Gamma = 0 (ground)
    est[6 + 2] = 0.0 if hovering else -G
    est[ES_R:ES_R + 9] = (np.eye(3) if rot is None else rot).ravel()
    est[ES_OMEGA:ES_OMEGA + 3] = omega
    ref = np.zeros((5, 3))
    ref[0] = ref_pos
    work = np.zeros(CW_N)
    out = np.zeros(4)
    diag = np.zeros(CD_N)
    sat = cascaded_step(cp, cs, est, ref, True, 0, work, out, diag)
    assert sat == int(diag[CD_SAT])
    return out, work, diag


@pytest.mark.parametrize("angle", [0.05, -0.05, 0.3])
def test_tilted_body_gets_restoring_torque(angle: float) -> None:
    """A body rolled (pitched) by +a gets a torque about x (y) of the opposite sign."""
    out, _, _ = _step(rot=_rot_x(angle))
    assert np.sign(out[1]) == -np.sign(angle)
    assert abs(out[2]) < 1e-3 * abs(out[1])
    out, _, _ = _step(rot=_rot_y(angle))
    assert np.sign(out[2]) == -np.sign(angle)
    assert abs(out[1]) < 1e-3 * abs(out[2])


def test_rates_are_damped_including_yaw() -> None:
    """Level, on the set point, spinning: the torque opposes every rate (yaw rate to zero)."""
    out, _, _ = _step(omega=(1.0, -2.0, 3.0))
    assert out[1] < 0 and out[2] > 0 and out[3] < 0


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("offset", [0.01, -0.01])
def test_lateral_error_tilts_toward_set_point(axis: int, offset: float) -> None:
    """Robot displaced from the set point: z_d leans toward it and the torque turns z there.

    With dz/dt = wy x - wx y, leaning +x needs tau_y > 0 and leaning +y needs tau_x < 0.
    """
    pos = [0.0, 0.0, 0.1]
    pos[axis] = -offset  # the set point lies at +offset along ``axis``
    out, work, _ = _step(pos=tuple(pos))
    z_d = work[CW_CAS_ZD:CW_CAS_ZD + 3]
    assert np.sign(z_d[axis]) == np.sign(offset)
    assert abs(z_d[1 - axis]) < 1e-12
    # Kp * 1 cm / g ~ 0.1 rad of asked tilt
    assert np.isclose(np.arcsin(abs(z_d[axis])), np.arctan(GAINS["Kp"] * 0.01 / G))
    if axis == 0:
        assert np.sign(out[2]) == np.sign(offset)
    else:
        assert np.sign(out[1]) == -np.sign(offset)


def test_tilt_setpoint_is_clamped() -> None:
    """A 10 cm error asks for more than tilt_max; z_d stops exactly at tilt_max, same heading."""
    _, work, _ = _step(pos=(-0.1, -0.05, 0.1))
    z_d = work[CW_CAS_ZD:CW_CAS_ZD + 3]
    assert np.isclose(np.linalg.norm(z_d), 1.0)
    assert np.isclose(np.arccos(z_d[2]), GAINS["tilt_max_rad"])
    assert np.isclose(z_d[0] / z_d[1], 2.0)
    out = np.zeros(3)
    thrust_direction_setpoint(np.array([0.0, 0.0, -3 * G]), G, 0.5, out)  # free fall asked
    assert out[2] > 0.99  # never a downward thrust axis


def test_below_gamma_floor_holds_level() -> None:
    """On the ground (Gamma = 0) a lateral error is ignored; only a tilt is corrected."""
    out, work, diag = _step(pos=(-0.05, 0.0, 0.0), hovering=False)
    assert np.allclose(work[CW_CAS_ZD:CW_CAS_ZD + 3], (0.0, 0.0, 1.0))
    assert np.allclose(out[1:], 0.0)
    assert diag[CD_GAMMA] == 0.0 and diag[CD_ADAPTING] == 0.0
    out, _, _ = _step(pos=(-0.05, 0.0, 0.0), hovering=False, rot=_rot_y(0.1))
    assert out[2] < 0


def test_thrust_matches_single_loop_altitude_law() -> None:
    """Altitude is the single-loop law: same T_c on the same estimate."""
    cfg = cascaded_config()
    cp = controller_params(cfg, cfg["sim"]["dt_s"])
    est = np.zeros(ES_N)
    est[ES_POS:ES_POS + 3] = (0.0, 0.0, 0.09)
    est[3:6] = (0.01, 0.0, 0.02)
    est[6:9] = (0.1, 0.0, 0.3)
    est[ES_R:ES_R + 9] = _rot_x(0.1).ravel()
    est[ES_OMEGA:ES_OMEGA + 3] = (0.2, -0.1, 0.05)
    ref = np.zeros((5, 3))
    ref[0] = (0.0, 0.0, 0.1)
    outs = []
    for step in (cascaded_step, single_loop_step):
        cs = controller_state()
        out = np.zeros(4)
        step(cp, cs, est, ref, False, 0, np.zeros(CW_N), out, np.zeros(CD_N))
        outs.append(out[0])
    assert outs[0] == outs[1]


# --- closed loop ------------------------------------------------------------------------

HOVER_BOUND_CM = {"x": 0.3, "y": 0.3, "z": 0.1}  # measured ~0.06 / 0.03 / 0.015 (seed 1)


def test_closed_loop_hover_is_stable_and_tight(dispatching: None) -> None:
    """Cold-start 5 s hover with default latency, noise and drag: no cut-off, RMS in bounds,
    and the torque and thrust offsets learned as the single loop learns them (the
    adaptation is shared, so the comparison is not about trim)."""
    cfg = cascaded_config().replace(
        {"controller.kind": "cascaded", "sim.seed": 1, "sim.robot_seed": 1})
    res = hil.rig.lockstep.fly(cfg, load_flight("hover"))
    s = res.summary
    assert s["controller"] == "cascaded"
    assert s["cutoff"] is None
    for ax, bound in HOVER_BOUND_CM.items():
        assert s["rms_cm"][ax] < bound, (ax, s["rms_cm"])
    assert s["max_err_cm"] < 1.5
    truth = unknowns_from_config(cfg).as_dict()
    est = s["estimates"]
    assert abs(est["thrust_offset_m_s2"] - truth["thrust_offset_m_s2"]) < 0.2
    for got, true in zip(est["torque_offset_N_m"], truth["torque_offset_N_m"], strict=True):
        assert abs(got - true) < 0.2 * abs(true) + 2e-8
    # the same robot flown by the single loop: a different flight, the same offsets learned
    cfg = cfg.replace({"controller.kind": "single_loop"})
    ref = hil.rig.lockstep.fly(cfg, load_flight("hover")).summary
    assert ref["digest"] != s["digest"]
    sl = ref["estimates"]
    assert abs(est["thrust_offset_m_s2"] - sl["thrust_offset_m_s2"]) < 0.05
    for got, other in zip(est["torque_offset_N_m"], sl["torque_offset_N_m"], strict=True):
        assert abs(got - other) < 0.15 * abs(other) + 1e-8

"""Test harness: the controller on the noise-free plant, fed the true state.

"Ideal closed loop" of docs/controller.md: plant = controller's model (no drag, no
noise, no latency), the estimate built from the plant state and its exact
derivative, so the Lyapunov and regressor identities can be checked.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.plant import (
    PP_N,
    PP_T_O,
    PP_TAU_O,
    PX_GAMMA,
    PX_N,
    PX_OMEGA,
    PX_POS,
    PX_R,
    PX_VEL,
    plant_deriv,
)
from hil.core.config import load_config
from hil.runtime.control.layout import CD_N, CW_N, controller_params
from hil.runtime.estimator import ES_ACC, ES_N, ES_OMEGA, ES_OMEGA_DOT, ES_POS, ES_R, ES_VEL
from tests.support.configs import with_table

DT = 1e-4


def ideal_config(**adapt) -> dict:
    return with_table(load_config(), "adaptation", **adapt)


def ideal_plant_params(cfg: dict, t_o: float, eps: tuple[float, float],
                       tau_o: tuple[float, float, float]) -> np.ndarray:
    from firmware_sim.plant import RobotUnknowns, plant_params

    cfg = with_table(cfg, "plant", drag_N_s_m=0.0, flap_oscillation=False, ground=False)
    p = plant_params(cfg, RobotUnknowns(eps[0], eps[1], tau_o, t_o))
    assert p.shape == (PP_N,)
    return p


def true_estimate(pp: np.ndarray, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
    """The estimate an ideal estimator would give: state plus exact derivatives."""
    dx = np.zeros(PX_N)
    plant_deriv(pp, x, u, t, dx)
    est = np.zeros(ES_N)
    est[ES_POS:ES_POS + 3] = x[PX_POS:PX_POS + 3]
    est[ES_VEL:ES_VEL + 3] = x[PX_VEL:PX_VEL + 3]
    est[ES_ACC:ES_ACC + 3] = dx[PX_VEL:PX_VEL + 3]
    est[ES_R:ES_R + 9] = x[PX_R:PX_R + 9]
    est[ES_OMEGA:ES_OMEGA + 3] = x[PX_OMEGA:PX_OMEGA + 3]
    est[ES_OMEGA_DOT:ES_OMEGA_DOT + 3] = dx[PX_OMEGA:PX_OMEGA + 3]
    return est


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    a = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    b = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    c = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return a @ b @ c


def random_state(rng: np.random.Generator, gamma: float, tilt: float = 0.15) -> np.ndarray:
    x = np.zeros(PX_N)
    x[PX_POS:PX_POS + 3] = rng.normal(0, 0.01, 3) + [0, 0, 0.1]
    x[PX_VEL:PX_VEL + 3] = rng.normal(0, 0.05, 3)
    x[PX_R:PX_R + 9] = rotation(*rng.normal(0, tilt, 3)).ravel()
    x[PX_OMEGA:PX_OMEGA + 3] = rng.normal(0, 1.0, 3)
    x[PX_GAMMA] = gamma
    return x


def work_arrays(cfg: dict):
    return controller_params(cfg, DT), np.zeros(CW_N), np.zeros(4), np.zeros(CD_N)


__all__ = ["DT", "PP_T_O", "PP_TAU_O", "ideal_config", "ideal_plant_params", "true_estimate",
           "random_state", "work_arrays", "rotation"]

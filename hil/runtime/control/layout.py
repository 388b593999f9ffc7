"""Array layouts shared by the controllers, the kernel and the tests.

Compiled code passes parameters and state as flat float64 arrays; these named
indices keep that readable. ``controller_params`` packs a config into them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.core.config import ConfigError, RigConfig, check_key, section
from hil.core.fields import Layout

# --- parameters (float64[CP_N]) --------------------------------------------------
CONTROLLER_PARAMS = Layout("CP_", (
    ("g", 1, "gravity, m/s^2"),
    ("gamma_lag", 1),
    ("j", 3, "inertia diagonal, kg m^2"),
    ("lambda1", 1, "altitude"),
    ("lambda2", 1),
    ("k_gamma", 1),
    ("l1", 1, "lateral"),
    ("l2", 1),
    ("l3", 1),
    ("k_tau", 3),
    ("gamma_floor", 1),
    ("thrust_max", 1),
    ("torque_max", 3),
    ("upsilon", 3),
    ("psi", 3),
    ("delta", 3),
    ("adapt_on", 1),
    ("wtw_min_det", 1),
    ("min_airborne_ticks", 1),
    ("bound_t_o", 1),
    ("bound_eps", 1),
    ("bound_tau", 3),
    ("dt", 1),
    ("use_sigma", 1),
    ("kind", 1, "0 single loop, 1 cascaded"),
    # cascaded baseline gains (see hil/runtime/control/cascaded.py)
    ("cas_kp", 1),
    ("cas_kd", 1),
    ("cas_katt", 1),
    ("cas_tilt_max", 1),
))
CP_G = CONTROLLER_PARAMS.G
CP_GAMMA_LAG = CONTROLLER_PARAMS.GAMMA_LAG
CP_J = CONTROLLER_PARAMS.J
CP_LAMBDA1 = CONTROLLER_PARAMS.LAMBDA1
CP_LAMBDA2 = CONTROLLER_PARAMS.LAMBDA2
CP_K_GAMMA = CONTROLLER_PARAMS.K_GAMMA
CP_L1 = CONTROLLER_PARAMS.L1
CP_L2 = CONTROLLER_PARAMS.L2
CP_L3 = CONTROLLER_PARAMS.L3
CP_K_TAU = CONTROLLER_PARAMS.K_TAU
CP_GAMMA_FLOOR = CONTROLLER_PARAMS.GAMMA_FLOOR
CP_THRUST_MAX = CONTROLLER_PARAMS.THRUST_MAX
CP_TORQUE_MAX = CONTROLLER_PARAMS.TORQUE_MAX
CP_UPSILON = CONTROLLER_PARAMS.UPSILON
CP_PSI = CONTROLLER_PARAMS.PSI
CP_DELTA = CONTROLLER_PARAMS.DELTA
CP_ADAPT_ON = CONTROLLER_PARAMS.ADAPT_ON
CP_WTW_MIN_DET = CONTROLLER_PARAMS.WTW_MIN_DET
CP_MIN_AIRBORNE_TICKS = CONTROLLER_PARAMS.MIN_AIRBORNE_TICKS
CP_BOUND_T_O = CONTROLLER_PARAMS.BOUND_T_O
CP_BOUND_EPS = CONTROLLER_PARAMS.BOUND_EPS
CP_BOUND_TAU = CONTROLLER_PARAMS.BOUND_TAU
CP_DT = CONTROLLER_PARAMS.DT
CP_USE_SIGMA = CONTROLLER_PARAMS.USE_SIGMA
CP_KIND = CONTROLLER_PARAMS.KIND
CP_CAS_KP = CONTROLLER_PARAMS.CAS_KP
CP_CAS_KD = CONTROLLER_PARAMS.CAS_KD
CP_CAS_KATT = CONTROLLER_PARAMS.CAS_KATT
CP_CAS_TILT_MAX = CONTROLLER_PARAMS.CAS_TILT_MAX
CP_N = CONTROLLER_PARAMS.size

KIND_SINGLE_LOOP = 0
KIND_CASCADED = 1

# --- state (float64[CS_N]) -------------------------------------------------------
CONTROLLER_STATE = Layout("CS_", (
    ("a_hat", 3, "(T_o, eps_x, eps_y)"),
    ("tau_hat", 3),
    ("tf", 1, "f_gamma(T_c)"),
    ("q_r", 6, "2 x 3: f(r), f(f(r))"),
    ("q_z", 6, "2 x 3: f(z), f^2(z)"),
    ("q_x", 6, "2 x 3: f(Tf x), f^2(Tf x)"),
    ("q_y", 6, "2 x 3: f(Tf y), f^2(Tf y)"),
    ("q_tz", 6, "2 x 3: f(Tf z), f^2(Tf z)"),
    ("airborne_ticks", 1),
    ("last_tc", 1),
    ("pred_ready", 1),
))
CS_A_HAT = CONTROLLER_STATE.A_HAT
CS_TAU_HAT = CONTROLLER_STATE.TAU_HAT
CS_TF = CONTROLLER_STATE.TF
CS_Q_R = CONTROLLER_STATE.Q_R
CS_Q_Z = CONTROLLER_STATE.Q_Z
CS_Q_X = CONTROLLER_STATE.Q_X
CS_Q_Y = CONTROLLER_STATE.Q_Y
CS_Q_TZ = CONTROLLER_STATE.Q_TZ
CS_AIRBORNE_TICKS = CONTROLLER_STATE.AIRBORNE_TICKS
CS_LAST_TC = CONTROLLER_STATE.LAST_TC
CS_PRED_READY = CONTROLLER_STATE.PRED_READY
CS_N = CONTROLLER_STATE.size

# --- per-tick diagnostics (float64[CD_N]) ------------------------------------------
CONTROLLER_DIAG = Layout("CD_", (
    ("s_gamma", 1),
    ("s_tau", 3),
    ("gamma", 1),
    ("pred_err", 3),
    ("adapting", 1),
    ("sat", 1),
))
CD_S_GAMMA = CONTROLLER_DIAG.S_GAMMA
CD_S_TAU = CONTROLLER_DIAG.S_TAU
CD_GAMMA = CONTROLLER_DIAG.GAMMA
CD_PRED_ERR = CONTROLLER_DIAG.PRED_ERR
CD_ADAPTING = CONTROLLER_DIAG.ADAPTING
CD_SAT = CONTROLLER_DIAG.SAT
CD_N = CONTROLLER_DIAG.size

# scratch layout (float64[CW_N]) so the tick never allocates
CONTROLLER_WORK = Layout("CW_", (
    ("rr3", 3, "r_r^(3)"),
    ("r3hat", 3, "r_hat^(3)"),
    ("drr3", 3, "d/dt r_r^(3) (estimated)"),
    ("b", 3, "b of S_tau = omega + b"),
    ("bdot", 3),
    ("yg", 3, "altitude regressor"),
    ("yt", 9, "lateral regressor, 3 x 3 row-major"),
    ("adot", 3),
    ("tdot", 3),
    ("pred", 3, "(W^T W)^-1 W^T eps"),
    ("wmat", 9),
    ("eps", 3),
))
CW_RR3 = CONTROLLER_WORK.RR3
CW_R3HAT = CONTROLLER_WORK.R3HAT
CW_DRR3 = CONTROLLER_WORK.DRR3
CW_B = CONTROLLER_WORK.B
CW_BDOT = CONTROLLER_WORK.BDOT
CW_YG = CONTROLLER_WORK.YG
CW_YT = CONTROLLER_WORK.YT
CW_ADOT = CONTROLLER_WORK.ADOT
CW_TDOT = CONTROLLER_WORK.TDOT
CW_PRED = CONTROLLER_WORK.PRED
CW_WMAT = CONTROLLER_WORK.WMAT
CW_EPS = CONTROLLER_WORK.EPS
CW_N = CONTROLLER_WORK.size

# saturation flag bits (returned by the controller step)
CSAT_THRUST = 1
CSAT_TORQUE = 2


def controller_params(cfg: RigConfig, dt: float) -> np.ndarray:
    """Pack ``[robot]``, ``[controller]`` and ``[adaptation]`` for compiled code."""
    r, c, a = section(cfg, "robot"), section(cfg, "controller"), section(cfg, "adaptation")
    s = c["single_loop"]
    p = np.zeros(CP_N)
    p[CP_G] = r["gravity_m_s2"]
    p[CP_GAMMA_LAG] = r["thrust_lag_per_s"]
    p[CP_J:CP_J + 3] = r["inertia_kg_m2"]
    p[CP_LAMBDA1] = s["Lambda1"]
    p[CP_LAMBDA2] = s["Lambda2"]
    p[CP_K_GAMMA] = s["K_Gamma"]
    p[CP_L1] = s["lambda1"]
    p[CP_L2] = s["lambda2"]
    p[CP_L3] = s["lambda3"]
    p[CP_K_TAU:CP_K_TAU + 3] = s["K_tau"]
    p[CP_GAMMA_FLOOR] = c["gamma_floor_m_s2"]
    p[CP_THRUST_MAX] = r["thrust_max_m_s2"]
    p[CP_TORQUE_MAX:CP_TORQUE_MAX + 3] = r["torque_max_N_m"]
    p[CP_UPSILON:CP_UPSILON + 3] = a["Upsilon"]
    p[CP_PSI:CP_PSI + 3] = a["Psi"]
    p[CP_DELTA:CP_DELTA + 3] = a["Delta"]
    p[CP_ADAPT_ON] = 1.0 if a["enabled"] else 0.0
    p[CP_WTW_MIN_DET] = a["wtw_min_det"]
    p[CP_MIN_AIRBORNE_TICKS] = round(a["min_airborne_s"] / dt)
    p[CP_BOUND_T_O] = a["thrust_offset_bound_m_s2"]
    p[CP_BOUND_EPS] = a["eps_bound_rad"]
    p[CP_BOUND_TAU:CP_BOUND_TAU + 3] = a["torque_offset_bound_N_m"]
    p[CP_DT] = dt
    p[CP_USE_SIGMA] = 1.0 if a["use_sigma"] else 0.0
    p[CP_KIND] = KIND_CASCADED if c["kind"] == "cascaded" else KIND_SINGLE_LOOP
    cas = c["cascaded"]
    p[CP_CAS_KP] = cas["Kp"]
    p[CP_CAS_KD] = cas["Kd"]
    p[CP_CAS_KATT] = cas["K_att"]
    p[CP_CAS_TILT_MAX] = cas["tilt_max_rad"]
    return p


# estimate -> (values, the config key whose schema range bounds the same quantity)
ESTIMATE_KEYS: dict[str, tuple[int, str]] = {
    "thrust_offset_m_s2": (1, "robot.unknowns.thrust_offset_m_s2"),
    "eps_x_rad": (1, "robot.unknowns.eps_x_rad"),
    "eps_y_rad": (1, "robot.unknowns.eps_y_rad"),
    "torque_offset_N_m": (3, "robot.unknowns.torque_offset_N_m"),
}


def check_estimates(est: Any) -> dict[str, Any]:
    """Initial estimates from outside (a store, a recording), checked: a table of the
    four, each of its length and within the schema range of the ``robot.unknowns`` key
    holding the same quantity. A ConfigError names the estimate; returns plain floats."""
    if not isinstance(est, dict):
        raise ConfigError("estimates", f"expected a table of estimates, got {est!r:.80}")
    for key in est:
        if key not in ESTIMATE_KEYS:
            raise ConfigError(str(key), f"unknown key (known: {', '.join(ESTIMATE_KEYS)})")
    out: dict[str, Any] = {}
    for key, (n, rule_key) in ESTIMATE_KEYS.items():
        if key not in est:
            raise ConfigError(key, "missing")
        v = est[key]
        if n > 1 and not (isinstance(v, list) and len(v) == n):
            raise ConfigError(key, f"expected a list of {n} numbers, got {v!r:.80}")
        check_key(rule_key, v, name=key)
        out[key] = [float(x) for x in v] if n > 1 else float(v)
    return out


def controller_state(estimates: dict | None = None) -> np.ndarray:
    """Fresh controller state, starting the adaptive estimates at ``estimates``."""
    s = np.zeros(CS_N)
    if estimates:
        s[CS_A_HAT] = estimates["thrust_offset_m_s2"]
        s[CS_A_HAT + 1] = estimates["eps_x_rad"]
        s[CS_A_HAT + 2] = estimates["eps_y_rad"]
        s[CS_TAU_HAT:CS_TAU_HAT + 3] = estimates["torque_offset_N_m"]
    return s


def estimates_dict(state: np.ndarray) -> dict[str, object]:
    """The adaptive estimates in the same shape as the plant's truth."""
    return {
        "thrust_offset_m_s2": float(state[CS_A_HAT]),
        "eps_x_rad": float(state[CS_A_HAT + 1]),
        "eps_y_rad": float(state[CS_A_HAT + 2]),
        "torque_offset_N_m": [float(v) for v in state[CS_TAU_HAT:CS_TAU_HAT + 3]],
    }

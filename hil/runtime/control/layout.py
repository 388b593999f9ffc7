"""Array layouts shared by the controllers, the kernel and the tests.

Compiled code passes parameters and state as flat float64 arrays; these named
indices keep that readable. ``controller_params`` packs a config into them.
"""

from __future__ import annotations

import numpy as np

from hil.core.config import section

# --- parameters (float64[CP_N]) --------------------------------------------------
CP_G = 0
CP_GAMMA_LAG = 1
CP_J = 2  # 3
CP_LAMBDA1 = 5  # altitude
CP_LAMBDA2 = 6
CP_K_GAMMA = 7
CP_L1 = 8  # lateral
CP_L2 = 9
CP_L3 = 10
CP_K_TAU = 11  # 3
CP_GAMMA_FLOOR = 14
CP_THRUST_MAX = 15
CP_TORQUE_MAX = 16  # 3
CP_UPSILON = 19  # 3
CP_PSI = 22  # 3
CP_DELTA = 25  # 3
CP_ADAPT_ON = 28
CP_WTW_MIN_DET = 29
CP_MIN_AIRBORNE_TICKS = 30
CP_BOUND_T_O = 31
CP_BOUND_EPS = 32
CP_BOUND_TAU = 33  # 3
CP_DT = 36
CP_USE_SIGMA = 37
CP_KIND = 38  # 0 single loop, 1 cascaded
# cascaded baseline gains (see hil/runtime/control/cascaded.py)
CP_CAS_KP = 39
CP_CAS_KD = 40
CP_CAS_KATT = 41
CP_CAS_TILT_MAX = 42
CP_N = 43

KIND_SINGLE_LOOP = 0
KIND_CASCADED = 1

# --- state (float64[CS_N]) -------------------------------------------------------
CS_A_HAT = 0  # 3: (T_o, eps_x, eps_y)
CS_TAU_HAT = 3  # 3
CS_TF = 6  # f_gamma(T_c)
CS_Q_R = 7  # 2 x 3: f(r), f(f(r))
CS_Q_Z = 13  # 2 x 3: f(z), f^2(z)
CS_Q_X = 19  # 2 x 3: f(Tf x), f^2(Tf x)
CS_Q_Y = 25  # 2 x 3: f(Tf y), f^2(Tf y)
CS_Q_TZ = 31  # 2 x 3: f(Tf z), f^2(Tf z)
CS_AIRBORNE_TICKS = 37
CS_LAST_TC = 38
CS_PRED_READY = 39
CS_N = 40

# --- per-tick diagnostics (float64[CD_N]) ------------------------------------------
CD_S_GAMMA = 0
CD_S_TAU = 1  # 3
CD_GAMMA = 4
CD_PRED_ERR = 5  # 3
CD_ADAPTING = 8
CD_SAT = 9
CD_N = 10

# scratch layout (float64[W_N]) so the tick never allocates
W_RR3 = 0  # r_r^(3)
W_R3HAT = 3  # r_hat^(3)
W_DRR3 = 6  # d/dt r_r^(3) (estimated)
W_B = 9  # b of S_tau = omega + b
W_BDOT = 12
W_YG = 15  # altitude regressor, 3
W_YT = 18  # lateral regressor, 3 x 3 row-major
W_ADOT = 27  # 3
W_TDOT = 30  # 3
W_PRED = 33  # (W^T W)^-1 W^T eps, 3
W_WMAT = 36  # 9
W_EPS = 45  # 3
W_N = 48

# saturation flag bits (returned by the controller step)
SAT_THRUST = 1
SAT_TORQUE = 2


def controller_params(cfg: dict, dt: float) -> np.ndarray:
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

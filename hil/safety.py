"""Safety supervisor: latched cut-offs checked every tick before the actuator write.

A cut-off drives the outputs safe in the same tick, latches its cause and tick,
and stays latched until an explicit re-arm (``rearm``), which is refused while
the cause persists. Checks run in compiled code on the estimate and the
commanded wrench.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.estimator import ES_N, ES_OMEGA, ES_POS, ES_R

CAUSE_NONE = 0
CAUSE_STALE_POSE = 1
CAUSE_GEOFENCE = 2
CAUSE_TILT = 3
CAUSE_RATE = 4
CAUSE_NONFINITE = 5
CAUSE_ACTUATOR = 6
CAUSE_OVERLOAD = 7
CAUSE_MAX_TIME = 8
CAUSE_KILL = 9
CAUSE_DRIVER_ERROR = 10

CAUSE_NAMES = ("none", "stale-pose", "geofence", "tilt", "rate", "non-finite",
               "actuator-limit", "overload", "max-flight-time", "kill", "driver-error")

# parameters
SP_STALE_TICKS = 0
SP_BOX_LO = 1  # 3
SP_BOX_HI = 4  # 3
SP_TILT_COS = 7  # cos(max tilt)
SP_RATE_MAX = 8
SP_MAX_TICKS = 9
SP_N = 10

# state (int64)
SS_CAUSE = 0
SS_TICK = 1
SS_LAST_POSE_TICK = 2
SS_N = 3


def safety_params(cfg: dict, dt: float, max_flight_s: float) -> np.ndarray:
    """Pack ``[safety]`` (plus the flight's own maximum time) for compiled code."""
    s = cfg["safety"]
    p = np.zeros(SP_N)
    p[SP_STALE_TICKS] = round(s["stale_pose_s"] / dt)
    p[SP_BOX_LO:SP_BOX_LO + 3] = s["volume_min_m"]
    p[SP_BOX_HI:SP_BOX_HI + 3] = s["volume_max_m"]
    p[SP_TILT_COS] = np.cos(np.radians(s["tilt_max_deg"]))
    p[SP_RATE_MAX] = s["rate_max_rad_s"]
    p[SP_MAX_TICKS] = round(min(max_flight_s, s["max_flight_s"]) / dt)
    return p


def safety_state() -> np.ndarray:
    s = np.zeros(SS_N, np.int64)
    s[SS_TICK] = -1
    return s


@njit(cache=True)
def check_conditions(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
                     wrench: np.ndarray) -> int:
    """The first cut-off condition true at tick ``k`` (CAUSE_NONE if all clear)."""
    for i in range(ES_N):
        if not np.isfinite(est[i]):
            return CAUSE_NONFINITE
    for i in range(4):
        if not np.isfinite(wrench[i]):
            return CAUSE_NONFINITE
    if k - ss[SS_LAST_POSE_TICK] > sp[SP_STALE_TICKS]:
        return CAUSE_STALE_POSE
    for i in range(3):
        v = est[ES_POS + i]
        if v < sp[SP_BOX_LO + i] or v > sp[SP_BOX_HI + i]:
            return CAUSE_GEOFENCE
    if est[ES_R + 8] < sp[SP_TILT_COS]:
        return CAUSE_TILT
    for i in range(3):
        if abs(est[ES_OMEGA + i]) > sp[SP_RATE_MAX]:
            return CAUSE_RATE
    if k - k_start >= sp[SP_MAX_TICKS]:
        return CAUSE_MAX_TIME
    return CAUSE_NONE


@njit(cache=True)
def supervise(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
              wrench: np.ndarray) -> int:
    """Latch the first cause; once latched, the wrench is zeroed every tick."""
    if ss[SS_CAUSE] == CAUSE_NONE:
        cause = check_conditions(sp, ss, k, k_start, est, wrench)
        if cause != CAUSE_NONE:
            ss[SS_CAUSE] = cause
            ss[SS_TICK] = k
    if ss[SS_CAUSE] != CAUSE_NONE:
        for i in range(4):
            wrench[i] = 0.0
    return ss[SS_CAUSE]


@njit(cache=True)
def latch_external(ss: np.ndarray, cause: int, k: int) -> None:
    """Latch a cause detected outside the checks (operator kill, overload, driver error)."""
    if ss[SS_CAUSE] == CAUSE_NONE:
        ss[SS_CAUSE] = cause
        ss[SS_TICK] = k


def rearm(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
          wrench: np.ndarray) -> tuple[bool, str]:
    """Clear the latch if no cut-off condition holds now; else refuse with the reason."""
    cause = check_conditions(sp, ss, k, k_start, est, wrench)
    if cause != CAUSE_NONE:
        return False, f"refused: {CAUSE_NAMES[cause]} still true"
    ss[SS_CAUSE] = CAUSE_NONE
    ss[SS_TICK] = -1
    return True, "re-armed"

"""Bridging pose gaps: what the estimator is fed while frames are missing.

The estimator's filters take the latest pose held between frames. Through an
occlusion or a loss that held pose stands still while the robot moves: the filtered
velocity and rates decay towards zero, and when frames resume the filters see a
step the size of the whole gap's motion and answer with a derivative spike (an
estimated yaw rate of 54 rad/s after a 22 ms gap while the robot turned at 20 rad/s,
which the rate limit cut off).

Once no frame has come for ``after_ticks`` (1.5 frame periods: one frame is late), the
estimator is fed the last pose carried on with the motion estimated when the gap
began: ``p + v tau + a tau^2 / 2`` and ``R exp([w tau]x)``, ``tau`` the time since that
frame less the half frame a held pose lags on average, so the input keeps the age it
has between frames instead of freezing. Entering and leaving the bridge each step the
input by about one ordinary frame's motion. The stale-pose cut-off
still counts real frames only (``hil.runtime.safety``); a flight without gaps never
enters this path, bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.core.config import RigConfig
from hil.core.fields import Layout
from hil.core.rotation import rotate_body
from hil.runtime.estimator import ES_ACC, ES_OMEGA, ES_VEL

GAP_PARAMS = Layout("GP_", (
    ("after_ticks", 1, "bridge once no frame came for this many ticks (0: never)"),
    ("half_frame_ticks", 1, "the held pose's mean age: the bridge carries on from there"),
    ("dt", 1, "tick, s"),
))
GP_AFTER_TICKS = GAP_PARAMS.AFTER_TICKS
GP_HALF_FRAME_TICKS = GAP_PARAMS.HALF_FRAME_TICKS
GP_DT = GAP_PARAMS.DT
GP_N = GAP_PARAMS.size

GAP_STATE = Layout("GS_", (
    ("active", 1, "1 while bridging"),
    ("vel", 3, "the velocity estimated when the gap began, m/s"),
    ("acc", 3, "... the acceleration, m/s^2"),
    ("omega", 3, "... the body rates, rad/s"),
))
GS_ACTIVE = GAP_STATE.ACTIVE
GS_VEL = GAP_STATE.VEL
GS_ACC = GAP_STATE.ACC
GS_OMEGA = GAP_STATE.OMEGA
GS_N = GAP_STATE.size


def gap_params(cfg: RigConfig, dt: float) -> np.ndarray:
    """``[estimator] bridge_gaps`` and the camera's frame period."""
    e, v = cfg["estimator"], cfg["vicon"]
    gp = np.zeros(GP_N)
    frame_ticks = 1.0 / (float(v["rate_hz"]) * dt)
    if e["bridge_gaps"]:
        gp[GP_AFTER_TICKS] = max(1, round(1.5 * frame_ticks))
    gp[GP_HALF_FRAME_TICKS] = 0.5 * frame_ticks
    gp[GP_DT] = dt
    return gp


def gap_state() -> np.ndarray:
    return np.zeros(GS_N)


@njit(cache=True)
def bridge_pose(gp: np.ndarray, gs: np.ndarray, k: int, last_pose_tick: int,
                have_frame: bool, pose: np.ndarray, est: np.ndarray, out: np.ndarray) -> bool:
    """True when tick ``k`` lies in a gap: then ``out`` (float64[12]: position, R
    row-major) is the pose to feed the estimator instead of the held ``pose``. ``est``
    is last tick's estimate (its motion is taken when the gap begins). Before the first
    frame (``have_frame`` False) there is nothing to carry on."""
    after = int(gp[GP_AFTER_TICKS])
    gap = k - last_pose_tick
    if after <= 0 or not have_frame or gap <= after:
        gs[GS_ACTIVE] = 0.0
        return False
    if gs[GS_ACTIVE] == 0.0:  # the gap begins: carry on with the motion as last estimated
        gs[GS_ACTIVE] = 1.0
        for i in range(3):
            gs[GS_VEL + i] = est[ES_VEL + i]
            gs[GS_ACC + i] = est[ES_ACC + i]
            gs[GS_OMEGA + i] = est[ES_OMEGA + i]
    # the held pose lags half a frame on average between frames; carried on from there
    # the input steps once by an ordinary frame's motion and then keeps that lag
    tau = (gap - gp[GP_HALF_FRAME_TICKS]) * gp[GP_DT]
    for i in range(3):
        out[i] = pose[i] + gs[GS_VEL + i] * tau + 0.5 * gs[GS_ACC + i] * tau * tau
    rotate_body(pose[3:12], gs[GS_OMEGA] * tau, gs[GS_OMEGA + 1] * tau,
                gs[GS_OMEGA + 2] * tau, out[3:12])
    return True

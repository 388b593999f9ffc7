"""The lockstep tick kernel: world and runtime advanced together, one compiled call.

Each tick k (t = k*dt, integer tick count; no wall clock in the maths):

  world:    camera capture at its frame ticks -> latency queue -> released frame
  runtime:  estimator (held pose -> r, r', r'', R, omega) -> reference r_d..r_d^(4)
            -> controller (T_c, tau_c) -> safety supervisor -> actuators
  world:    plant integrates the delivered wrench over dt
  log:      one row per tick

All arrays are preallocated by ``hil.lockstep``; nothing here creates a Python
object, allocates, raises or logs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from firmware_sim.mocap_sampler import MS_FRAME, MS_POS, MS_R, sampler_capture, sampler_release
from firmware_sim.plant import PX_POS, PX_R, plant_step
from hil.control.layout import CD_ADAPTING, CD_GAMMA, CD_S_GAMMA, CD_S_TAU, CS_A_HAT, CS_TAU_HAT
from hil.control.single_loop import single_loop_step
from hil.estimator import ES_OMEGA, ES_POS, ES_VEL, estimator_update
from hil.flightlog import (
    L_A_HAT,
    L_ADAPTING,
    L_CUTOFF,
    L_FRAME,
    L_GAMMA,
    L_OMEGA_EST,
    L_POS,
    L_POS_EST,
    L_POSE_NEW,
    L_REF,
    L_S_GAMMA,
    L_S_TAU,
    L_SAT,
    L_T,
    L_TAU_HAT,
    L_VEL_EST,
    L_WRENCH,
    L_ZAXIS,
)
from hil.safety import SS_LAST_POSE_TICK, supervise
from hil.trajectory import eval_reference


@njit(cache=True)
def log_row(row: np.ndarray, t: float, px: np.ndarray, est: np.ndarray, ref: np.ndarray,
            wrench: np.ndarray, cs: np.ndarray, diag: np.ndarray, sat: int, pose_new: bool,
            frame: float, cause: int) -> None:
    """Fill one flight-log row (layout in hil.flightlog)."""
    row[L_T] = t
    for i in range(3):
        row[L_POS + i] = px[PX_POS + i]
        row[L_POS_EST + i] = est[ES_POS + i]
        row[L_REF + i] = ref[0, i]
        row[L_VEL_EST + i] = est[ES_VEL + i]
        row[L_OMEGA_EST + i] = est[ES_OMEGA + i]
        row[L_ZAXIS + i] = px[PX_R + 3 * i + 2]
        row[L_A_HAT + i] = cs[CS_A_HAT + i]
        row[L_TAU_HAT + i] = cs[CS_TAU_HAT + i]
        row[L_S_TAU + i] = diag[CD_S_TAU + i]
    for i in range(4):
        row[L_WRENCH + i] = wrench[i]
    row[L_S_GAMMA] = diag[CD_S_GAMMA]
    row[L_GAMMA] = diag[CD_GAMMA]
    row[L_SAT] = sat
    row[L_ADAPTING] = diag[CD_ADAPTING]
    row[L_POSE_NEW] = 1.0 if pose_new else 0.0
    row[L_FRAME] = frame
    row[L_CUTOFF] = cause


@njit(cache=True)
def run_lockstep(k0: int, n_ticks: int, dt: float,
                 pp: np.ndarray, px: np.ndarray, pwork: np.ndarray, u: np.ndarray,
                 mp: np.ndarray, mcount: np.ndarray, mqueue: np.ndarray, mrelease: np.ndarray,
                 mrng: np.ndarray, pose: np.ndarray,
                 fp: np.ndarray, fs: np.ndarray, est: np.ndarray,
                 coef: np.ndarray, knots: np.ndarray, ref: np.ndarray,
                 cp: np.ndarray, cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray,
                 diag: np.ndarray, sp: np.ndarray, ss: np.ndarray, k_start: int,
                 log: np.ndarray) -> int:
    """Run ``n_ticks`` ticks from tick ``k0``; returns ticks executed (stops after a cut-off)."""
    drive_sat = 0
    for j in range(n_ticks):
        k = k0 + j
        t = k * dt
        # world: the cameras see the plant; frames arrive after the transport latency
        sampler_capture(mp, mcount, mqueue, mrelease, k, px, mrng)
        pose_new = sampler_release(mcount, mqueue, mrelease, k, pose)
        if pose_new:
            ss[SS_LAST_POSE_TICK] = k
        # runtime
        estimator_update(fp, fs, pose[MS_POS:MS_POS + 3], pose[MS_R:MS_R + 9], est)
        eval_reference(coef, knots, t, ref)
        allow_adapt = ss[0] == 0
        sat = single_loop_step(cp, cs, est, ref, allow_adapt, drive_sat, cwork, wrench, diag)
        cause = supervise(sp, ss, k, k_start, est, wrench)
        # actuators (ideal wrench stage)
        for i in range(4):
            u[i] = wrench[i]
        log_row(log[j], t, px, est, ref, wrench, cs, diag, sat, pose_new, pose[MS_FRAME],
                cause)
        # world: physics over this tick
        plant_step(pp, px, u, t, dt, pwork)
        if cause != 0:
            return j + 1
    return n_ticks

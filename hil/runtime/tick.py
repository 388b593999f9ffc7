"""The runtime's tick: what the rig runs every 100 us, in lockstep and in real time alike.

    accepted pose (parsed Vicon datagram) -> estimator -> reference r_d..r_d^(4)
    -> controller (T_c, tau_c) -> safety supervisor -> actuators -> log row

The actuators are either the ideal wrench stage (``ACT_WRENCH``) or drive synthesis
to DAC codes written into the driver's ring (``ACT_VOLTS``). Nothing here knows the
world: the loops that run the tick (``hil.rig``) hand in the parsed pose and, to log
it, the true state when there is one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.dac.ring import dac_write, write_safe
from drivers.dac.waveform import publish_params
from drivers.mocap.vicon_wire import ACCEPTED, VS_LAST_FRAME, parse_datagram
from hil.core.fields import Layout
from hil.core.unmanaged import unmanaged_all
from hil.runtime.control.cascaded import cascaded_step
from hil.runtime.control.layout import (
    CD_ADAPTING,
    CD_GAMMA,
    CD_S_GAMMA,
    CD_S_TAU,
    CP_KIND,
    CS_A_HAT,
    CS_TAU_HAT,
    KIND_CASCADED,
)
from hil.runtime.control.single_loop import single_loop_step
from hil.runtime.drive import SAT_ANY, drive_tick
from hil.runtime.estimator import ES_OMEGA, ES_POS, ES_VEL, estimator_update
from hil.runtime.flightlog import (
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
from hil.runtime.gap_bridge import bridge_pose
from hil.runtime.predictor import LP_N_OUT, LP_ON, predict_state, predictor_push
from hil.runtime.safety import (
    SS_CAUSE,
    SS_LAST_POSE_TICK,
    check_outputs,
    check_touchdown,
    check_tracking,
    supervise,
    supervise_inputs,
)
from hil.runtime.trajectory import eval_reference

# runtime scratch/state (int64[RT_N])
RUNTIME_WORDS = Layout("RT_", (
    ("drive_sat", 1, "drive saturation flags of the previous tick (no adaptation while set)"),
    ("frame", 1, "frame number of the latest accepted pose (-1 before the first)"),
    ("dac_refused", 1, "compiled DAC writes refused (driver not armed)"),
), size=4)
RT_DRIVE_SAT = RUNTIME_WORDS.DRIVE_SAT
RT_FRAME = RUNTIME_WORDS.FRAME
RT_DAC_REFUSED = RUNTIME_WORDS.DAC_REFUSED
RT_N = RUNTIME_WORDS.size

POSE = Layout("POSE_", (("pos", 3, "parsed position, m"), ("r", 9, "rotation, row-major")))
POSE_POS = POSE.POS
POSE_R = POSE.R
POSE_N = POSE.size

# the true state ``px_log`` as the log reads it: position, then (past 3 words it skips)
# R row-major. The
# rig hands in the plant's own state vector, whose layout starts the same way
# (hil.rig.assembly checks it where the two meet); the real-time rig hands in zeros.
TRUTH = Layout("TRUTH_", (("pos", 3), ("_vel", 3, "not read here"), ("r", 9, "row-major")))
TRUTH_POS = TRUTH.POS
TRUTH_R = TRUTH.R


class Runtime(NamedTuple):
    """Every array of the runtime's tick in one argument (built by ``hil.rig.assembly``).

    Why a bundle: each compiled loop hands the tick the same ~25 arrays; named once
    here, a loop takes one argument and cannot pass them in the wrong order. The loops
    re-wrap it once with ``hil.core.unmanaged.unmanaged_all``.
    """

    dt: float  # tick period, s
    mode: int  # ACT_VOLTS (drive synthesis to DAC codes) | ACT_WRENCH (ideal actuators)
    pos_bound: float  # the parser's position bound, m
    want: np.ndarray  # the parser: our object's name
    vstate: np.ndarray  # the parser's state (drivers.mocap.vicon_wire)
    vcount: np.ndarray  # the parser's counters
    pose: np.ndarray  # the latest accepted pose (POSE_*)
    rt: np.ndarray  # RUNTIME_WORDS
    fp: np.ndarray  # estimator parameters
    fs: np.ndarray  # estimator state
    est: np.ndarray  # the estimate (ES_*)
    ref: np.ndarray  # r_d .. r_d^(4), (5, 3)
    cp: np.ndarray  # controller parameters
    cs: np.ndarray  # controller state
    cwork: np.ndarray  # controller scratch
    wrench: np.ndarray  # (T/m, tau) commanded
    diag: np.ndarray  # controller diagnostics
    sp: np.ndarray  # safety parameters
    ss: np.ndarray  # safety state
    si: np.ndarray  # safety inputs (kill word), written from outside
    dp: np.ndarray  # drive parameters
    dstate: np.ndarray  # drive state
    volts: np.ndarray  # the drive's voltages
    codes: np.ndarray  # the drive's DAC codes
    ring: np.ndarray  # the DAC driver's output ring
    pring: np.ndarray  # the driver's parameter ring (new_param_ring(0): publishes nothing)
    praw: np.ndarray  # int64[5] scratch for publishing
    lp: np.ndarray  # latency predictor parameters (hil.runtime.predictor)
    lps: np.ndarray  # its running sums
    lhist: np.ndarray  # its command ring
    est_p: np.ndarray  # the predicted estimate the laws act on (when on)
    ref_p: np.ndarray  # the reference d_out ahead, for the predicted estimate
    gp: np.ndarray  # pose-gap bridge parameters (hil.runtime.gap_bridge)
    gs: np.ndarray  # its state
    gpose: np.ndarray  # the bridged pose the estimator takes across a gap


def runtime_bundle(r: dict) -> Runtime:
    """The :class:`Runtime` of ``hil.rig.assembly.build_runtime``'s dict (plus ``si``)."""
    return Runtime(**{name: r[name] for name in Runtime._fields})


@njit(cache=True)
def ingest_datagram(R: Runtime, buf: np.ndarray, nbytes: int, source_ok: bool) -> bool:
    """Parse one datagram; True when it carried a fresh, valid pose of our object."""
    status = parse_datagram(buf, nbytes, source_ok, R.want, R.vstate, R.pos_bound, R.vcount,
                            R.pose)
    if status == ACCEPTED:
        R.rt[RT_FRAME] = R.vstate[VS_LAST_FRAME]
        return True
    return False


@njit(cache=True)
def log_row(row: np.ndarray, t: float, px: np.ndarray, est: np.ndarray, ref: np.ndarray,
            wrench: np.ndarray, cs: np.ndarray, diag: np.ndarray, sat: int, pose_new: bool,
            frame: float, cause: int) -> None:
    """Fill one flight-log row (layout in hil.runtime.flightlog); ``px``: true state if known."""
    row[L_T] = t
    for i in range(3):
        row[L_POS + i] = px[TRUTH_POS + i]
        row[L_POS_EST + i] = est[ES_POS + i]
        row[L_REF + i] = ref[0, i]
        row[L_VEL_EST + i] = est[ES_VEL + i]
        row[L_OMEGA_EST + i] = est[ES_OMEGA + i]
        row[L_ZAXIS + i] = px[TRUTH_R + 3 * i + 2]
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
def runtime_tick(R: Runtime, k: int, pose_new: bool, coef: np.ndarray, knots: np.ndarray,
                 k_start: int, px_log: np.ndarray, row: np.ndarray) -> int:
    """One tick of the rig from an (optionally) fresh pose to the actuators; returns the cause.

    ``coef``/``knots``: the reference (the daemon swaps flights); ``k_start`` the tick
    the flight started; ``px_log`` the true state to log (zeros when unknown); ``row``
    this tick's log row.

    Safety order: the kill and driver-error words first (a kill cuts off in the tick it
    is seen), the state checks after the controller, the drive's own outputs last; a
    cut-off in any of them makes this very tick write the safe codes.

    While not cut off, the drive's waveform parameters are published into the
    parameter ring ``R.pring`` every ``pring[H_PUB_EVERY]`` ticks, for a backend whose
    board synthesises the waveform itself (its drain sends them); backends that take
    samples hold ``new_param_ring(0)``, which publishes nothing.
    """
    R = unmanaged_all(R)  # the caller holds the arrays: no refcount traffic per member use
    ss, est, wrench = R.ss, R.est, R.wrench
    if pose_new:
        ss[SS_LAST_POSE_TICK] = k
    supervise_inputs(ss, k, R.si, R.ring)
    t = k * R.dt
    if bridge_pose(R.gp, R.gs, k, ss[SS_LAST_POSE_TICK], R.rt[RT_FRAME] >= 0, R.pose, est,
                   R.gpose):
        estimator_update(R.fp, R.fs, R.gpose[0:3], R.gpose[3:12], est)  # across a gap
    else:
        estimator_update(R.fp, R.fs, R.pose[0:3], R.pose[3:12], est)
    eval_reference(coef, knots, t, R.ref)
    allow_adapt = ss[SS_CAUSE] == 0
    drive_sat = int(R.rt[RT_DRIVE_SAT])
    # the laws act on the estimate, or on its prediction over the loop's delay; the
    # safety checks below always judge the estimate itself
    law_est, law_ref = est, R.ref
    predicting = R.lp[LP_ON] > 0.0
    if predicting:
        predict_state(R.lp, R.lps, R.lhist, est, R.cs[CS_A_HAT], R.cs[CS_A_HAT + 1],
                      R.cs[CS_A_HAT + 2], R.cs[CS_TAU_HAT:CS_TAU_HAT + 3], R.est_p)
        eval_reference(coef, knots, t + R.lp[LP_N_OUT] * R.dt, R.ref_p)
        law_est, law_ref = R.est_p, R.ref_p
    if R.cp[CP_KIND] == KIND_CASCADED:
        sat = cascaded_step(R.cp, R.cs, law_est, law_ref, allow_adapt, drive_sat, R.cwork,
                            wrench, R.diag)
    else:
        sat = single_loop_step(R.cp, R.cs, law_est, law_ref, allow_adapt, drive_sat, R.cwork,
                               wrench, R.diag)
    supervise(R.sp, ss, k, k_start, est, wrench)
    cause = check_tracking(R.sp, ss, k, est, R.ref)
    if cause == 0:
        cause = check_touchdown(R.sp, ss, k, est)  # a landing flight on the floor: cut
    if cause != 0:
        for i in range(4):
            wrench[i] = 0.0
    if predicting:
        predictor_push(R.lp, R.lps, R.lhist, wrench)
    if R.mode == ACT_VOLTS:
        flags = drive_tick(R.dp, R.dstate, wrench, k, 1 if cause == 0 else 0, R.volts,
                           R.codes)
        R.rt[RT_DRIVE_SAT] = flags & SAT_ANY
        cause = check_outputs(R.sp, ss, k, flags, R.volts, R.codes)
        if cause == 0:
            if dac_write(R.ring, R.codes, k) < 0:
                R.rt[RT_DAC_REFUSED] += 1
            publish_params(R.pring, R.dstate, k, R.praw)
        else:
            write_safe(R.ring, k)
    log_row(row, t, px_log, est, R.ref, wrench, R.cs, R.diag,
            sat | int(R.rt[RT_DRIVE_SAT]) << 2, pose_new, R.rt[RT_FRAME], cause)
    return cause


@njit(cache=True)
def runtime_preroll(n: int, dp: np.ndarray, dstate: np.ndarray, wrench: np.ndarray,
                    volts: np.ndarray, codes: np.ndarray) -> None:
    """Run drive synthesis at the hover command for ``n`` ticks before t = 0.

    Airborne start only (simulation): the drive's waveform state is already flapping
    at hover when the flight starts. ``n`` is a whole number of wingbeats, so the
    phase at t = 0 continues seamlessly.
    """
    for k in range(n):
        drive_tick(dp, dstate, wrench, k, 1, volts, codes)

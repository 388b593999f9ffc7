"""The daemon's stage of the rig's loop: commands at tick boundaries, idle or flying.

The daemon runs ``hil.rig.rig_loop.rig_loop``, paced, with a :class:`DaemonHost`: one
compiled ``nogil`` call for the daemon's whole life, so the loop never pauses for
Python. The host side (MAVLink endpoint, lifecycle) talks to it only through small
preallocated arrays:

- ``dctl`` int64 words: mode (idle / fly), request flags the loop acknowledges at the
  next tick boundary (swap in a new reference, swap in new parameters, re-arm);
  stopping and the loop's progress are the paced loop's own ``ctl`` words;
- pending reference (coefficients, knots, segment count) and pending parameter arrays
  the host fills *before* raising the request flag;
- ``snap``: a telemetry snapshot published every ``snap_every`` ticks under a seqlock
  (odd while writing), so a reader never sees a torn state and the loop never waits;
- the recorder's ring (``hil.core.recorder.ring_push``): one log row per flying tick.

Idle mode keeps everything alive but the controller: datagrams are received and
parsed, the estimator runs, and the drive is fed its safe (ramping-down) output every
tick so the amplifier's watchdog stays fed. Fly mode runs the full ``runtime_tick``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.ring import dac_write
from hil.core.fields import Layout
from hil.core.overload import overload_rearm
from hil.core.recorder import C_HEAD
from hil.runtime.drive import drive_tick
from hil.runtime.estimator import ES_OMEGA, ES_POS, ES_R, ES_VEL, estimator_update
from hil.runtime.safety import (
    SI_KILL,
    SS_CAUSE,
    SS_DETAIL,
    SS_LAST_POSE_TICK,
    SS_SAT_FLAGS,
    SS_SAT_RUN,
    SS_TICK,
    SS_TRACK_RUN,
    check_conditions,
)
from hil.runtime.tick import Runtime

# dctl words: the host's requests and the flight's mode (the loop's own words, stop,
# progress and datagram counts, are hil.rig.rig_loop's LOOP_CONTROL)
DAEMON_CONTROL = Layout("D_", (
    ("mode", 1, "MODE_IDLE | MODE_FLY (host writes)"),
    ("req_ref", 1, "host: 1 = copy the pending reference at the next tick"),
    ("req_params", 1, "host: 1 = copy the pending cp/sp arrays at the next tick"),
    ("req_rearm", 1, "host: 1 = try to clear the latched cut-off at the next tick"),
    ("rearm_result", 1, "loop: 1 re-armed, -1 refused (cause still true)"),
    ("acks", 1, "loop: requests served so far"),
    ("nseg", 1, "active reference segments"),
    ("pend_nseg", 1, "pending reference segments (host)"),
    ("k_start", 1, "tick the active flight started (max-flight-time, reference time 0)"),
    ("log_start", 1, "loop: the recorder ring's head when the active reference was taken, "
                     "i.e. the ring index of that reference's first row"),
    ("params_tick", 1, "loop: the tick the latest parameters were applied at"),
    ("params_row", 1, "loop: the recorder ring's head then (that tick's row)"),
), size=16)
D_MODE = DAEMON_CONTROL.MODE
D_REQ_REF = DAEMON_CONTROL.REQ_REF
D_REQ_PARAMS = DAEMON_CONTROL.REQ_PARAMS
D_REQ_REARM = DAEMON_CONTROL.REQ_REARM
D_REARM_RESULT = DAEMON_CONTROL.REARM_RESULT
D_ACKS = DAEMON_CONTROL.ACKS
D_NSEG = DAEMON_CONTROL.NSEG
D_PEND_NSEG = DAEMON_CONTROL.PEND_NSEG
D_K_START = DAEMON_CONTROL.K_START
D_LOG_START = DAEMON_CONTROL.LOG_START
D_PARAMS_TICK = DAEMON_CONTROL.PARAMS_TICK
D_PARAMS_ROW = DAEMON_CONTROL.PARAMS_ROW
D_N = DAEMON_CONTROL.size

MODE_IDLE = 0
MODE_FLY = 1

# telemetry snapshot (float64)
SNAPSHOT = Layout("SN_", (
    ("seq", 1, "seqlock: odd while being written"),
    ("k", 1),
    ("pos", 3, "estimated position"),
    ("vel", 3),
    ("r", 9),
    ("omega", 3),
    ("ref", 3),
    ("cause", 1),
    ("cut_tick", 1),
    ("last_pose", 1),
    ("mode", 1),
    ("tet_ns", 1),
    ("overruns", 1),
    ("wrench", 4),
    ("detail", 1, "the latched cut-off's detail word (hil.runtime.safety SS_DETAIL)"),
    ("sat_flags", 1, "the drive's masked saturation flags at the latest tick"),
), size=40)
SN_SEQ = SNAPSHOT.SEQ
SN_K = SNAPSHOT.K
SN_POS = SNAPSHOT.POS
SN_VEL = SNAPSHOT.VEL
SN_R = SNAPSHOT.R
SN_OMEGA = SNAPSHOT.OMEGA
SN_REF = SNAPSHOT.REF
SN_CAUSE = SNAPSHOT.CAUSE
SN_CUT_TICK = SNAPSHOT.CUT_TICK
SN_LAST_POSE = SNAPSHOT.LAST_POSE
SN_MODE = SNAPSHOT.MODE
SN_TET_NS = SNAPSHOT.TET_NS
SN_OVERRUNS = SNAPSHOT.OVERRUNS
SN_WRENCH = SNAPSHOT.WRENCH
SN_DETAIL = SNAPSHOT.DETAIL
SN_SAT_FLAGS = SNAPSHOT.SAT_FLAGS
SN_N = SNAPSHOT.size


@njit(cache=True, nogil=True)
def publish_snapshot(snap: np.ndarray, k: int, est: np.ndarray, ref: np.ndarray, ss: np.ndarray,
             mode: int, tet: int, ov_overruns: int, wrench: np.ndarray) -> None:
    snap[SN_SEQ] += 1.0  # odd: writing
    snap[SN_K] = k
    for i in range(3):
        snap[SN_POS + i] = est[ES_POS + i]
        snap[SN_VEL + i] = est[ES_VEL + i]
        snap[SN_OMEGA + i] = est[ES_OMEGA + i]
        snap[SN_REF + i] = ref[0, i]
    for i in range(9):
        snap[SN_R + i] = est[ES_R + i]
    for i in range(4):
        snap[SN_WRENCH + i] = wrench[i]
    snap[SN_CAUSE] = ss[SS_CAUSE]
    snap[SN_DETAIL] = ss[SS_DETAIL]
    snap[SN_SAT_FLAGS] = ss[SS_SAT_FLAGS]
    snap[SN_CUT_TICK] = ss[SS_TICK]
    snap[SN_LAST_POSE] = ss[SS_LAST_POSE_TICK]
    snap[SN_MODE] = mode
    snap[SN_TET_NS] = tet
    snap[SN_OVERRUNS] = ov_overruns
    snap[SN_SEQ] += 1.0  # even: consistent


class Pending(NamedTuple):
    """The active reference and what the host stages for the next tick boundary."""

    coef: np.ndarray  # active reference coefficients (room for the longest mission)
    knots: np.ndarray
    pend_coef: np.ndarray  # staged by the host before it raises D_REQ_REF
    pend_knots: np.ndarray
    pend_cp: np.ndarray  # staged controller parameters (D_REQ_PARAMS)
    pend_sp: np.ndarray  # staged safety parameters (D_REQ_PARAMS)


@njit(cache=True, nogil=True)
def serve_requests(dctl: np.ndarray, k: int, R: Runtime, pend: Pending, ov: np.ndarray,
                   log_ctr: np.ndarray) -> None:
    """The host's requests, at the tick boundary: a new reference, new parameters, a
    re-arm (refused while the cut-off's cause still holds).

    A new reference also says where its rows start in the recorder's ring
    (``D_LOG_START``, the ring's head now: this tick's row is the first pushed after
    it), so the host's new flight file starts with that flight's own first row and
    never with rows of the previous flight left in the ring."""
    ss = R.ss
    if dctl[D_REQ_REF] == 1:
        nseg = dctl[D_PEND_NSEG]
        t_now = k * R.dt
        for s in range(nseg):
            for a in range(3):
                for c in range(pend.coef.shape[2]):
                    pend.coef[s, a, c] = pend.pend_coef[s, a, c]
        for s in range(nseg + 1):
            pend.knots[s] = pend.pend_knots[s] + t_now  # the new flight's t = 0 is now
        dctl[D_NSEG] = nseg
        dctl[D_K_START] = k
        dctl[D_LOG_START] = log_ctr[C_HEAD]
        overload_rearm(ov)  # a new flight is judged on its own ticks
        dctl[D_REQ_REF] = 0
        dctl[D_ACKS] += 1
    if dctl[D_REQ_PARAMS] == 1:
        for i in range(R.cp.shape[0]):
            R.cp[i] = pend.pend_cp[i]
        for i in range(R.sp.shape[0]):
            R.sp[i] = pend.pend_sp[i]
        dctl[D_PARAMS_TICK] = k
        dctl[D_PARAMS_ROW] = log_ctr[C_HEAD]
        dctl[D_REQ_PARAMS] = 0
        dctl[D_ACKS] += 1
    if dctl[D_REQ_REARM] == 1:
        if ss[SS_CAUSE] != 0 and (R.si[SI_KILL] != 0 or check_conditions(
                R.sp, ss, k, dctl[D_K_START], R.est, R.wrench) != 0):
            dctl[D_REARM_RESULT] = -1
        else:
            ss[SS_CAUSE] = 0
            ss[SS_TICK] = -1
            ss[SS_TRACK_RUN] = 0  # runs counted while latched start afresh
            ss[SS_SAT_RUN] = 0
            overload_rearm(ov)
            dctl[D_REARM_RESULT] = 1
        dctl[D_REQ_REARM] = 0
        dctl[D_ACKS] += 1


@njit(cache=True, nogil=True)
def idle_tick(R: Runtime, k: int, pose_new: bool, zero_wrench: np.ndarray) -> None:
    """Idle: keep the estimate current and the amplifier fed with the safe drive."""
    if pose_new:
        R.ss[SS_LAST_POSE_TICK] = k
    estimator_update(R.fp, R.fs, R.pose[0:3], R.pose[3:12], R.est)
    for i in range(4):
        R.wrench[i] = 0.0
    drive_tick(R.dp, R.dstate, zero_wrench, k, 0, R.volts, R.codes)
    dac_write(R.ring, R.codes, k)


class DaemonHost(NamedTuple):
    """The daemon's stage of the rig's loop (``hil.rig.rig_loop``): its control
    words, the telemetry snapshot, the staged reference and parameters, the flight
    recorder's ring, and the safe drive's zero wrench for idle ticks."""

    dctl: np.ndarray  # D_* words
    snap: np.ndarray  # SN_* telemetry, seqlocked
    snap_every: int  # publish the snapshot every this many ticks
    pend: Pending
    log_ring: np.ndarray  # hil.core.recorder ring: one log row per flying tick
    log_ctr: np.ndarray  # its counters
    zero_wrench: np.ndarray


def read_snapshot(snap: np.ndarray, tries: int = 50) -> np.ndarray | None:
    """A consistent copy of the snapshot (seqlock), or None if it kept changing."""
    for _ in range(tries):
        s1 = snap[SN_SEQ]
        if int(s1) % 2 == 1:
            continue
        out = snap.copy()
        if snap[SN_SEQ] == s1 and out[SN_SEQ] == s1:
            return out
    return None

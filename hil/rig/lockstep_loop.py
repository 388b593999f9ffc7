"""The tick kernel: the runtime's tick and the world's tick, and lockstep composing them.

``runtime_tick`` is what the rig runs every 100 us, in lockstep and in real time alike:

    accepted pose (parsed Vicon datagram) -> estimator -> reference r_d..r_d^(4)
    -> controller (T_c, tau_c) -> safety supervisor -> actuators -> log row

The actuators are either the ideal wrench stage (``MODE_WRENCH``) or drive synthesis
to DAC codes written into the driver's ring (``MODE_VOLTS``).

``world_tick`` is what physics does: the amplifier and the robot's actuators turn the
DAC codes into a wrench (or take the wrench directly), the plant integrates over dt,
and the Vicon emulator captures the pose and queues Tracker datagrams.

``run_lockstep`` interleaves them in one compiled call: every pose the runtime sees has
been encoded to datagram bytes by the emulator and parsed back by the receiver's
parser, so each simulated flight exercises the wire format. t = k*dt from an integer
tick count; nothing here reads the wall clock, creates a Python object or allocates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac.can_protocol import publish_setpoint
from drivers.dac.ring import (
    READ_DISARMED,
    READ_EMPTY,
    dac_write,
    ring_peek_tick,
    ring_read,
    write_safe,
)
from drivers.mocap.vicon_wire import ACCEPTED, ST_LAST_FRAME, parse_datagram
from firmware_sim.actuation import actuation_step
from firmware_sim.amplifier import amp_step
from firmware_sim.faults import (
    F_SIGKILL,
    FS_ONSET,
    N_FAULTS,
    apply_disturbance,
    apply_driver_fault,
    apply_plant_faults,
    apply_pose_faults,
    camera_running,
    flood_count,
    flood_datagram,
    malformed_count,
    malformed_datagram,
    overload_on_time,
    runtime_alive,
    safe_monitor_update,
    stall_at,
    stall_overload,
)
from firmware_sim.plant import PX_POS, PX_R, plant_step
from firmware_sim.vicon_emulator import (
    _EPS_T,
    capture,
    next_frame_time,
    next_release_time,
    release,
)
from hil.core.overload import CUTOFF as OV_CUTOFF
from hil.core.unmanaged import unmanaged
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
from hil.runtime.safety import (
    SS_CAUSE,
    SS_LAST_POSE_TICK,
    SS_TICK,
    check_outputs,
    check_tracking,
    latch_overload,
    supervise,
    supervise_inputs,
)
from hil.runtime.trajectory import eval_reference

MODE_WRENCH = 0
MODE_VOLTS = 1

# runtime scratch/state (int64[RT_N])
RT_DRIVE_SAT = 0  # drive saturation flags of the previous tick (no adaptation while set)
RT_FRAME = 1  # frame number of the latest accepted pose (-1 before the first)
RT_DAC_REFUSED = 2  # compiled DAC writes refused (driver not armed)
RT_N = 4

POSE_N = 12  # parsed pose: position (m), R row-major


@njit(cache=True)
def ingest_datagram(buf: np.ndarray, nbytes: int, source_ok: bool, want: np.ndarray,
                    vstate: np.ndarray, pos_bound: float, vcount: np.ndarray,
                    pose: np.ndarray, rt: np.ndarray) -> bool:
    """Parse one datagram; True when it carried a fresh, valid pose of our object."""
    status = parse_datagram(buf, nbytes, source_ok, want, vstate, pos_bound, vcount, pose)
    if status == ACCEPTED:
        rt[RT_FRAME] = vstate[ST_LAST_FRAME]
        return True
    return False


@njit(cache=True)
def log_row(row: np.ndarray, t: float, px: np.ndarray, est: np.ndarray, ref: np.ndarray,
            wrench: np.ndarray, cs: np.ndarray, diag: np.ndarray, sat: int, pose_new: bool,
            frame: float, cause: int) -> None:
    """Fill one flight-log row (layout in hil.runtime.flightlog); ``px``: true state if known."""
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
def runtime_tick(k: int, dt: float, pose_new: bool, pose: np.ndarray, rt: np.ndarray,
                 fp: np.ndarray, fs: np.ndarray, est: np.ndarray,
                 coef: np.ndarray, knots: np.ndarray, ref: np.ndarray,
                 cp: np.ndarray, cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray,
                 diag: np.ndarray, sp: np.ndarray, ss: np.ndarray, si: np.ndarray,
                 k_start: int, mode: int, dp: np.ndarray, dstate: np.ndarray,
                 volts: np.ndarray, codes: np.ndarray, ring: np.ndarray, px_log: np.ndarray,
                 row: np.ndarray, pring=None, praw=None) -> int:
    """One tick of the rig from an (optionally) fresh pose to the actuators; returns the cause.

    Safety order: the kill and driver-error words first (a kill cuts off in the tick it
    is seen), the state checks after the controller, the drive's own outputs last; a
    cut-off in any of them makes this very tick write the safe codes.

    ``pring``/``praw``: the backend's setpoint ring and an int64[5] scratch
    (``drivers.dac.can_protocol``): while not cut off, the drive's waveform parameters
    are published into it every ``pring[H_PUB_EVERY]`` ticks (the ``can`` backend's
    drain sends them). Other backends hand in ``new_param_ring(0)``, which publishes
    nothing; omitted (None), the call is compiled out.
    """
    if pose_new:
        ss[SS_LAST_POSE_TICK] = k
    supervise_inputs(ss, k, si, ring)
    t = k * dt
    estimator_update(fp, fs, pose[0:3], pose[3:12], est)
    eval_reference(coef, knots, t, ref)
    allow_adapt = ss[SS_CAUSE] == 0
    drive_sat = int(rt[RT_DRIVE_SAT])
    if cp[CP_KIND] == KIND_CASCADED:
        sat = cascaded_step(cp, cs, est, ref, allow_adapt, drive_sat, cwork, wrench, diag)
    else:
        sat = single_loop_step(cp, cs, est, ref, allow_adapt, drive_sat, cwork, wrench, diag)
    supervise(sp, ss, k, k_start, est, wrench)
    cause = check_tracking(sp, ss, k, est, ref)
    if cause != 0:
        for i in range(4):
            wrench[i] = 0.0
    if mode == MODE_VOLTS:
        flags = drive_tick(dp, dstate, wrench, k, 1 if cause == 0 else 0, volts, codes)
        rt[RT_DRIVE_SAT] = flags & SAT_ANY
        cause = check_outputs(sp, ss, k, flags, volts, codes)
        if cause == 0:
            if dac_write(ring, codes, k) < 0:
                rt[RT_DAC_REFUSED] += 1
            if pring is not None:
                publish_setpoint(pring, dstate, k, praw)
        else:
            write_safe(ring, k)
    log_row(row, t, px_log, est, ref, wrench, cs, diag, sat | int(rt[RT_DRIVE_SAT]) << 2,
            pose_new, rt[RT_FRAME], cause)
    return cause


@njit(cache=True)
def _due(ring: np.ndarray, cursor: np.ndarray, stamp_max: int) -> bool:
    """May the next unread sample be applied at tick ``stamp_max`` (-1: any tick)?"""
    if stamp_max < 0:
        return True
    nxt = ring_peek_tick(ring, cursor)
    return nxt == READ_DISARMED or 0 <= nxt <= stamp_max


@njit(cache=True)
def world_actuators(k: int, mode: int, wrench: np.ndarray, ring: np.ndarray,
                    cursor: np.ndarray, got: np.ndarray, got2: np.ndarray, ap: np.ndarray,
                    ast: np.ndarray, vamp: np.ndarray, actp: np.ndarray, acts: np.ndarray,
                    rec: np.ndarray, u: np.ndarray, stamp_max: int = -1) -> int:
    """What reaches the plant: the wrench itself, or what the DAC codes physically produce.

    The DAC is sampled as a real one is: the newest sample published by now counts,
    older unread ones are superseded, so a runtime that fell behind and caught up
    leaves no backlog (no added latency). ``stamp_max`` >= 0 takes only samples
    stamped up to that tick: a world process that wakes late then still applies the
    sample that was due at its tick, not a later one, so its own wake latency changes
    nothing it computes (lockstep passes -1: every sample there is due). ``got2`` is
    scratch for draining. Returns the read's result (the sample's tick stamp,
    READ_EMPTY or READ_DISARMED), 0 in wrench mode. An empty read is not a fresh
    update: the amplifier holds, and its watchdog counts towards zeroing the outputs.
    """
    if mode == MODE_VOLTS:
        r = ring_read(ring, cursor, got) if _due(ring, cursor, stamp_max) else READ_EMPTY
        while r >= 0 and _due(ring, cursor, stamp_max):
            nxt = ring_read(ring, cursor, got2)
            if nxt == READ_EMPTY:
                break
            r = nxt  # a newer sample, or READ_DISARMED with the safe codes
            for i in range(got.shape[0]):
                got[i] = got2[i]
            if nxt < 0:
                break
        amp_step(ap, ast, got, 0 if r == READ_EMPTY else 1, vamp)
        actuation_step(actp, acts, vamp, k, u, rec)
        return r
    for i in range(4):
        u[i] = wrench[i]
    return 0


@njit(cache=True)
def world_camera(t: float, emu, px: np.ndarray, epos: np.ndarray, erot: np.ndarray,
                 evis: np.ndarray) -> None:
    """The cameras see the plant: a Tracker frame is captured when one is due."""
    for i in range(3):
        epos[0, i] = px[PX_POS + i]
        for j in range(3):
            erot[0, i, j] = px[PX_R + 3 * i + j]
    capture(emu, t, epos, erot, evis)


@njit(cache=True)
def world_camera_faulted(t: float, k: int, emu, px: np.ndarray, epos: np.ndarray,
                         erot: np.ndarray, evis: np.ndarray, sched: np.ndarray) -> None:
    """The cameras see the plant, through the scheduled pose faults (teleport, NaN,
    the emulator stopping)."""
    for i in range(3):
        epos[0, i] = px[PX_POS + i]
        for j in range(3):
            erot[0, i, j] = px[PX_R + 3 * i + j]
    apply_pose_faults(sched, k, epos, erot)
    if camera_running(sched, k):
        capture(emu, t, epos, erot, evis)


@njit(cache=True)
def camera_frame(t: float, k: int, emu, px: np.ndarray, epos: np.ndarray, erot: np.ndarray,
                 evis: np.ndarray, sched: np.ndarray, faulty: bool,
                 wclock: np.ndarray) -> None:
    """Capture the due Tracker frame and refresh the cached emulator clocks.

    Call only when ``t + _EPS_T >= wclock[0]``: ``wclock`` holds (next camera frame
    time, next datagram release time) precisely so that the emulator, whose array-tuple
    state costs ~0.8 us to pass into any call, is entered only when it has something to
    do. With ``faulty`` the pose faults of ``sched`` apply.
    """
    if faulty:
        world_camera_faulted(t, k, emu, px, epos, erot, evis, sched)
    else:
        world_camera(t, emu, px, epos, erot, evis)
    wclock[0] = next_frame_time(emu)
    wclock[1] = next_release_time(emu)


@njit(cache=True)
def run_lockstep(k0: int, n_ticks: int, dt: float, mode: int,
                 pp: np.ndarray, px: np.ndarray, pwork: np.ndarray, u: np.ndarray,
                 emu, epos: np.ndarray, erot: np.ndarray, evis: np.ndarray,
                 wclock: np.ndarray, dgram: np.ndarray, want: np.ndarray, vstate: np.ndarray,
                 pos_bound: float, vcount: np.ndarray, pose: np.ndarray, rt: np.ndarray,
                 fp: np.ndarray, fs: np.ndarray, est: np.ndarray,
                 coef: np.ndarray, knots: np.ndarray, ref: np.ndarray,
                 cp: np.ndarray, cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray,
                 diag: np.ndarray, sp: np.ndarray, ss: np.ndarray, si: np.ndarray,
                 k_start: int, dp: np.ndarray, dstate: np.ndarray, volts: np.ndarray,
                 codes: np.ndarray, ring: np.ndarray, wring: np.ndarray, cursor: np.ndarray,
                 got: np.ndarray, got2: np.ndarray, ap: np.ndarray, ast: np.ndarray,
                 vamp: np.ndarray, actp: np.ndarray, acts: np.ndarray, rec: np.ndarray,
                 sched: np.ndarray, frng: np.ndarray, fbuf: np.ndarray, fforce: np.ndarray,
                 ftorque: np.ndarray, mon: np.ndarray, ov: np.ndarray, period_ns: int,
                 safe_v: float, post_ticks: int, lstate: np.ndarray, log: np.ndarray,
                 pring=None, praw=None) -> int:
    """Run ``n_ticks`` ticks from ``k0``; returns log rows written.

    ``ring`` is the DAC driver's output ring the runtime writes; ``wring`` the one the
    world reads (the same array for the loopback backend, a silent one for ``null``).
    ``wclock`` caches (next camera frame time, next datagram release time) so the
    emulator is only entered when it has something to do. ``sched`` is the fault
    schedule (firmware_sim.faults); ``mon`` watches, from the world's side, that the outputs go
    and stay safe after a cut-off (or a runtime death). After a cut-off the world
    keeps running ``post_ticks`` ticks, the runtime latched, so the check can see it.
    ``lstate`` (int64[4]) carries [rows written, stall ticks left, stall onset, post
    ticks left] across chunked calls. ``pring``/``praw`` go to ``runtime_tick``.
    """
    # the caller owns every array for the whole call: drop the refcount traffic
    # (hil/core/unmanaged.py; halves what every compiled call costs)
    pp = unmanaged(pp)
    px = unmanaged(px)
    pwork = unmanaged(pwork)
    u = unmanaged(u)
    epos = unmanaged(epos)
    erot = unmanaged(erot)
    evis = unmanaged(evis)
    wclock = unmanaged(wclock)
    dgram = unmanaged(dgram)
    want = unmanaged(want)
    vstate = unmanaged(vstate)
    vcount = unmanaged(vcount)
    pose = unmanaged(pose)
    rt = unmanaged(rt)
    fp = unmanaged(fp)
    fs = unmanaged(fs)
    est = unmanaged(est)
    coef = unmanaged(coef)
    knots = unmanaged(knots)
    ref = unmanaged(ref)
    cp = unmanaged(cp)
    cs = unmanaged(cs)
    cwork = unmanaged(cwork)
    wrench = unmanaged(wrench)
    diag = unmanaged(diag)
    sp = unmanaged(sp)
    ss = unmanaged(ss)
    si = unmanaged(si)
    dp = unmanaged(dp)
    dstate = unmanaged(dstate)
    volts = unmanaged(volts)
    codes = unmanaged(codes)
    ring = unmanaged(ring)
    wring = unmanaged(wring)
    cursor = unmanaged(cursor)
    got = unmanaged(got)
    got2 = unmanaged(got2)
    ap = unmanaged(ap)
    ast = unmanaged(ast)
    vamp = unmanaged(vamp)
    actp = unmanaged(actp)
    acts = unmanaged(acts)
    rec = unmanaged(rec)
    sched = unmanaged(sched)
    frng = unmanaged(frng)
    fbuf = unmanaged(fbuf)
    fforce = unmanaged(fforce)
    ftorque = unmanaged(ftorque)
    mon = unmanaged(mon)
    ov = unmanaged(ov)
    lstate = unmanaged(lstate)
    log = unmanaged(log)
    j = lstate[0]
    faulty = False  # nothing injected: the fault hooks are skipped (they cost ~20 % RTF)
    for i in range(N_FAULTS):
        if sched[FS_ONSET + i] >= 0:
            faulty = True
    for jj in range(n_ticks):
        k = k0 + jj
        t = k * dt
        if j >= log.shape[0] or lstate[3] == 0:
            break
        if faulty:
            apply_driver_fault(sched, k, ring)
        # world: cameras (through the pose faults), the network, the runtime
        if t + _EPS_T >= wclock[0]:
            camera_frame(t, k, emu, px, epos, erot, evis, sched, faulty, wclock)
        alive = True
        if faulty:
            s_new = stall_at(sched, k)
            if s_new > 0:
                lstate[1] = s_new
                lstate[2] = k
            alive = runtime_alive(sched, k) and lstate[1] == 0
        pose_new = False
        if alive and faulty:
            frame_now = vstate[ST_LAST_FRAME]
            for _ in range(malformed_count(sched, k)):
                nb = malformed_datagram(sched, k, frng, frame_now, fbuf)
                ingest_datagram(fbuf, nb, True, want, vstate, pos_bound, vcount, pose, rt)
            for _ in range(flood_count(sched, k)):
                nb = flood_datagram(sched, k, frng, want, frame_now + 1, fbuf)
                ingest_datagram(fbuf, nb, False, want, vstate, pos_bound, vcount, pose, rt)
        if t + _EPS_T >= wclock[1]:
            while True:
                nb = release(emu, t, dgram)
                if nb <= 0:
                    break
                if alive and ingest_datagram(dgram, nb, True, want, vstate, pos_bound, vcount,
                                             pose, rt):
                    pose_new = True
            wclock[1] = next_release_time(emu)
        if alive:
            if not faulty:
                if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
            elif lstate[2] >= 0 and lstate[1] == 0 and lstate[2] < k:
                # the first tick after a stall: the executive sees how late it is
                if stall_overload(ov, lstate[2], k - lstate[2], period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
                lstate[2] = -1
            else:
                if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
            cause = runtime_tick(k, dt, pose_new, pose, rt, fp, fs, est, coef, knots, ref, cp,
                                 cs, cwork, wrench, diag, sp, ss, si, k_start, mode, dp,
                                 dstate, volts, codes, ring, px, log[j], pring, praw)
            j += 1
        else:
            cause = ss[SS_CAUSE]
            if lstate[1] > 0:
                lstate[1] -= 1
        # world: actuators and physics, disturbances on top
        world_actuators(k, mode, wrench, wring, cursor, got, got2, ap, ast, vamp, actp, acts,
                        rec, u)
        plant_step(pp, px, u, t, dt, pwork)
        if faulty and apply_plant_faults(sched, k, fforce, ftorque):
            apply_disturbance(pp, px, fforce, ftorque, dt)
        # the world's view of the outputs after a cut-off (or the runtime's death)
        ref_tick = -1
        if ss[SS_CAUSE] != 0:
            ref_tick = ss[SS_TICK]
        elif faulty and not runtime_alive(sched, k):
            ref_tick = sched[FS_ONSET + F_SIGKILL]
        if ref_tick >= 0:
            if mode == MODE_VOLTS:
                safe_monitor_update(mon, k, ref_tick, vamp, safe_v)
            else:
                safe_monitor_update(mon, k, ref_tick, u, 0.0)
        if cause != 0 and lstate[3] < 0:
            lstate[3] = post_ticks
        elif lstate[3] > 0:
            lstate[3] -= 1
    lstate[0] = j
    return j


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


@njit(cache=True)
def world_preroll(n: int, dp: np.ndarray, dstate: np.ndarray, wrench: np.ndarray,
                  volts: np.ndarray, codes: np.ndarray, ap: np.ndarray, ast: np.ndarray,
                  vamp: np.ndarray, actp: np.ndarray, acts: np.ndarray, rec: np.ndarray,
                  u: np.ndarray) -> None:
    """Fill the amplifier's and the actuators' per-wingbeat windows with hover flapping.

    The world does this with its own copy of the drive, so a simulated flight that
    starts in the air does not first drop for a wingbeat, in lockstep or in its own
    process alike.
    """
    for k in range(n):
        drive_tick(dp, dstate, wrench, k, 1, volts, codes)
        amp_step(ap, ast, codes, 1, vamp)
        actuation_step(actp, acts, vamp, k, u, rec)

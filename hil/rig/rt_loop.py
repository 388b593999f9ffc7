"""The real-time runtime loop: the whole 10 kHz tick, paced, in one compiled call.

Per tick k (scheduled at t0 + k*period on CLOCK_MONOTONIC, integer ns):

    wait until the deadline (spin | hybrid | sleep)            -> wake latency
    drain the UDP socket: recvfrom (non-blocking), source allowlist, Vicon parser;
        every accepted datagram is recorded with its tick index (for replay)
    runtime_tick: estimator -> controller -> safety -> drive -> DAC ring write
    pose age = DAC write time - receive time of the pose it used
    TET = end - wake; overrun accounting and the overload policy

The loop runs ``nogil`` on its own thread; Python keeps the main thread for signals
and reads the histograms and counters while it runs. ``ctl`` is a small int64 array
both sides share: the stop request, the operator kill, and the loop's progress.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.mocap.vicon_wire import VS_LAST_FRAME
from firmware_sim.faults import apply_driver_fault
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout
from hil.core.histogram import hist_record
from hil.core.net import recv_nowait, source_allowed
from hil.core.overload import CUTOFF, OV_ADVANCE, overload_update
from hil.core.pacing import spin_until, tick_start_ns, wait_until
from hil.core.unmanaged import unmanaged
from hil.runtime.fault_hooks import stall_at
from hil.runtime.safety import (
    CAUSE_DRIVER_ERROR,
    CAUSE_KILL,
    CAUSE_OVERLOAD,
    SS_CAUSE,
    SS_DETAIL,
    latch_external,
    latch_overload,
)
from hil.runtime.tick import ingest_datagram, runtime_tick

# ctl words (int64)
LOOP_CONTROL = Layout("CTL_", (
    ("stop", 1, "set by Python: leave the loop at the next tick"),
    ("reserved", 1, "unused (was the kill request; kills go through the safety inputs)"),
    ("ticks", 1, "ticks executed so far"),
    ("k", 1, "index of the last executed tick"),
    ("rx", 1, "datagrams received (any source, any content)"),
    ("rx_denied", 1, "datagrams from a source not on the allowlist"),
    ("rec_full", 1, "accepted datagrams not recorded (recorder full)"),
    ("cut_k", 1, "tick of the cut-off, -1 none"),
    ("n_rec", 1, "accepted datagrams recorded"),
    ("n_ev", 1, "events recorded"),
    ("cut_ns", 1, "CLOCK_MONOTONIC when the cut-off latched (maps it onto the world's ticks)"),
), size=12)
CTL_STOP = LOOP_CONTROL.STOP
CTL_RESERVED = LOOP_CONTROL.RESERVED
CTL_TICKS = LOOP_CONTROL.TICKS
CTL_K = LOOP_CONTROL.K
CTL_RX = LOOP_CONTROL.RX
CTL_RX_DENIED = LOOP_CONTROL.RX_DENIED
CTL_REC_FULL = LOOP_CONTROL.REC_FULL
CTL_CUT_K = LOOP_CONTROL.CUT_K
CTL_N_REC = LOOP_CONTROL.N_REC
CTL_N_EV = LOOP_CONTROL.N_EV
CTL_CUT_NS = LOOP_CONTROL.CUT_NS
CTL_N = LOOP_CONTROL.size

# event records (int64[n, 4]: tick, kind, cause, detail) replay needs besides the datagrams
EV_CUT_BEFORE_TICK = 1  # latched at the start of the tick (kill word, driver error word)
EV_CUT_AFTER_TICK = 2  # latched after the tick ran (timing overload)
EV_N = 4


@njit(cache=True, nogil=True)
def _event(events: np.ndarray, n: int, k: int, kind: int, cause: int, detail: int) -> int:
    if n < events.shape[0]:
        events[n, 0] = k
        events[n, 1] = kind
        events[n, 2] = cause
        events[n, 3] = detail
        return n + 1
    return n


@njit(cache=True, nogil=True)
def rt_loop(n_ticks: int, period_ns: int, t0_ns: int, strategy: int, margin_ns: int,
            after_cut_ticks: int, fd: int, rxbuf: np.ndarray, addr: np.ndarray,
            addrlen: np.ndarray, allow: np.ndarray, ctl: np.ndarray,
            want: np.ndarray, vstate: np.ndarray, pos_bound: float, vcount: np.ndarray,
            pose: np.ndarray, rt: np.ndarray, fp: np.ndarray, fs: np.ndarray, est: np.ndarray,
            coef: np.ndarray, knots: np.ndarray, ref: np.ndarray, cp: np.ndarray,
            cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray, diag: np.ndarray,
            sp: np.ndarray, ss: np.ndarray, si: np.ndarray, mode: int, dp: np.ndarray,
            dstate: np.ndarray, volts: np.ndarray, codes: np.ndarray, ring: np.ndarray,
            px_none: np.ndarray, log: np.ndarray, rec_tick: np.ndarray, rec_len: np.ndarray,
            rec_bytes: np.ndarray, rec_frame: np.ndarray, rec_dac_ns: np.ndarray,
            events: np.ndarray, h_wake: np.ndarray, h_tet: np.ndarray, h_age: np.ndarray,
            ov: np.ndarray, sched: np.ndarray, dt: float, pring=None, praw=None) -> int:
    """Run up to ``n_ticks`` paced ticks; returns the number of log rows written.

    ``pring``/``praw``: the DAC backend's parameter ring and scratch (see runtime_tick).

    Leaves ``after_cut_ticks`` ticks after a cut-off (outputs safe, the bias ramping
    down), then returns. ``sched`` is the fault schedule (hil.core.faultspec): the runtime's own
    faults act here (a stall holds the loop; a driver error sets the ring's error word).
    For each accepted datagram the frame number and the time of the DAC write that
    used it are recorded (pose-to-drive latency against the sender's clock).
    ``log`` gets one row per executed tick (t = k*dt, so skipped
    ticks show as gaps in t).
    """
    # caller-owned arrays, alive for the whole call: no refcount traffic downstream
    rxbuf = unmanaged(rxbuf)
    addr = unmanaged(addr)
    addrlen = unmanaged(addrlen)
    allow = unmanaged(allow)
    ctl = unmanaged(ctl)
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
    px_none = unmanaged(px_none)
    log = unmanaged(log)
    rec_tick = unmanaged(rec_tick)
    rec_len = unmanaged(rec_len)
    rec_bytes = unmanaged(rec_bytes)
    rec_frame = unmanaged(rec_frame)
    rec_dac_ns = unmanaged(rec_dac_ns)
    events = unmanaged(events)
    h_wake = unmanaged(h_wake)
    h_tet = unmanaged(h_tet)
    h_age = unmanaged(h_age)
    ov = unmanaged(ov)
    sched = unmanaged(sched)
    k = 0
    j = 0
    n_rec = 0
    n_ev = 0
    cut_left = -1
    rx_pending_ns = 0
    max_len = rxbuf.shape[0]
    while k < n_ticks and j < log.shape[0]:
        if ctl[CTL_STOP] != 0:
            break
        due_ns = tick_start_ns(t0_ns, k, period_ns)
        start = wait_until(due_ns, strategy, margin_ns)
        hold = stall_at(sched, k)
        if hold > 0:  # injected stall: the loop is held, as a preempted one would be
            spin_until(start + hold * period_ns)
        apply_driver_fault(sched, k, ring)
        pose_new = False
        rec_first = n_rec
        while True:
            nb = recv_nowait(fd, rxbuf, addr, addrlen)
            if nb < 0:
                break
            ctl[CTL_RX] += 1
            t_rx = monotonic_ns()
            ok = source_allowed(addr, allow)
            if not ok:
                ctl[CTL_RX_DENIED] += 1
            if ingest_datagram(rxbuf, nb, ok, want, vstate, pos_bound, vcount, pose, rt):
                pose_new = True
                rx_pending_ns = t_rx
                if n_rec < rec_tick.shape[0]:
                    rec_tick[n_rec] = k
                    m = nb if nb < max_len else max_len
                    rec_len[n_rec] = m
                    for b in range(m):
                        rec_bytes[n_rec, b] = rxbuf[b]
                    rec_frame[n_rec] = vstate[VS_LAST_FRAME]
                    n_rec += 1
                else:
                    ctl[CTL_REC_FULL] += 1
        before = ss[SS_CAUSE]
        cause = runtime_tick(k, dt, pose_new, pose, rt, fp, fs, est, coef, knots, ref, cp, cs,
                             cwork, wrench, diag, sp, ss, si, 0, mode, dp, dstate, volts,
                             codes, ring, px_none, log[j], pring, praw)
        if before == 0 and (cause == CAUSE_KILL or cause == CAUSE_DRIVER_ERROR):
            # latched from outside the kernel's data (kill word, backend error word):
            # replay has neither, so it gets the event
            n_ev = _event(events, n_ev, k, EV_CUT_BEFORE_TICK, cause, ss[SS_DETAIL])
        if pose_new:
            t_dac = monotonic_ns()
            hist_record(h_age, t_dac - rx_pending_ns)
            for i in range(rec_first, n_rec):
                rec_dac_ns[i] = t_dac
        j += 1
        end = monotonic_ns()
        hist_record(h_wake, start - due_ns)
        hist_record(h_tet, end - start)
        ctl[CTL_TICKS] = j
        ctl[CTL_K] = k
        act = overload_update(ov, due_ns, start, end, period_ns)
        if act == CUTOFF and ss[SS_CAUSE] == 0:
            latch_overload(ss, ov, k)
            n_ev = _event(events, n_ev, k, EV_CUT_AFTER_TICK, CAUSE_OVERLOAD, ss[SS_DETAIL])
        if cause != 0 and cut_left < 0:
            cut_left = after_cut_ticks
            ctl[CTL_CUT_K] = k
            ctl[CTL_CUT_NS] = end
        if cut_left >= 0:
            if cut_left == 0:
                break
            cut_left -= 1
        adv = ov[OV_ADVANCE]
        k += adv if adv > 0 else 1
    ctl[CTL_N_REC] = n_rec
    ctl[CTL_N_EV] = n_ev
    return j


@njit(cache=True)
def replay_ticks(ticks: np.ndarray, rec_tick: np.ndarray, rec_len: np.ndarray,
                 rec_bytes: np.ndarray, events: np.ndarray, n_events: int,
                 want: np.ndarray, vstate: np.ndarray, pos_bound: float, vcount: np.ndarray,
                 pose: np.ndarray, rt: np.ndarray, fp: np.ndarray, fs: np.ndarray,
                 est: np.ndarray, coef: np.ndarray, knots: np.ndarray, ref: np.ndarray,
                 cp: np.ndarray, cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray,
                 diag: np.ndarray, sp: np.ndarray, ss: np.ndarray, si: np.ndarray, mode: int,
                 dp: np.ndarray, dstate: np.ndarray, volts: np.ndarray, codes: np.ndarray,
                 ring: np.ndarray, px_none: np.ndarray, rxbuf: np.ndarray, log: np.ndarray,
                 dt: float) -> int:
    """Re-run the recorded ticks offline: the same datagrams at the same ticks.

    No clock, no socket: what made the real-time run non-deterministic (arrival times,
    overruns, operator commands) is in the recording, so the kernel's outputs must
    come out bit for bit identical. Returns rows written.
    """
    r = 0
    e = 0
    for j in range(ticks.shape[0]):
        k = ticks[j]
        pose_new = False
        while r < rec_tick.shape[0] and rec_tick[r] == k:
            m = rec_len[r]
            for b in range(m):
                rxbuf[b] = rec_bytes[r, b]
            if ingest_datagram(rxbuf, m, True, want, vstate, pos_bound, vcount, pose, rt):
                pose_new = True
            r += 1
        e0 = e
        while e < n_events and events[e, 0] == k:
            if events[e, 1] == EV_CUT_BEFORE_TICK:
                latch_external(ss, events[e, 2], k, events[e, 3])
            e += 1
        runtime_tick(k, dt, pose_new, pose, rt, fp, fs, est, coef, knots, ref, cp, cs, cwork,
                     wrench, diag, sp, ss, si, 0, mode, dp, dstate, volts, codes, ring,
                     px_none, log[j])
        for i in range(e0, e):
            if events[i, 1] == EV_CUT_AFTER_TICK:
                latch_external(ss, events[i, 2], k, events[i, 3])
    return ticks.shape[0]

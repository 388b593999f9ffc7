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

from firmware_sim.faults import apply_driver_fault
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout
from hil.core.histogram import hist_record
from hil.core.overload import CUTOFF
from hil.core.pacing import spin_until
from hil.core.unmanaged import unmanaged, unmanaged_all
from hil.rig.loop_stages import (
    EV_CUT_AFTER_TICK,
    EV_CUT_BEFORE_TICK,
    RC_FULL,
    RC_N_EV,
    RC_N_REC,
    Net,
    Pacing,
    ReplayRecord,
    Timing,
    account_tick,
    drain_socket,
    next_tick,
    record_event,
    wait_for_tick,
)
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
from hil.runtime.tick import Runtime, ingest_datagram, runtime_tick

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



@njit(cache=True, nogil=True)
def rt_loop(n_ticks: int, after_cut_ticks: int, pace: Pacing, net: Net, ctl: np.ndarray,
            R: Runtime, coef: np.ndarray, knots: np.ndarray, px_none: np.ndarray,
            log: np.ndarray, rec: ReplayRecord, tm: Timing, sched: np.ndarray) -> int:
    """Run up to ``n_ticks`` paced ticks; returns the number of log rows written.

    Leaves ``after_cut_ticks`` ticks after a cut-off (outputs safe, the bias ramping
    down), then returns. ``sched`` is the fault schedule (hil.core.faultspec): the
    runtime's own faults act here (a stall holds the loop; a driver error sets the
    ring's error word). For each accepted datagram the frame number and the time of
    the DAC write that used it are recorded (pose-to-drive latency against the
    sender's clock). ``log`` gets one row per executed tick (t = k*dt, so skipped
    ticks show as gaps in t).
    """
    # caller-owned arrays, alive for the whole call: no refcount traffic downstream
    net = unmanaged_all(net)
    R = unmanaged_all(R)
    rec = unmanaged_all(rec)
    tm = unmanaged_all(tm)
    ctl = unmanaged(ctl)
    coef = unmanaged(coef)
    knots = unmanaged(knots)
    px_none = unmanaged(px_none)
    log = unmanaged(log)
    sched = unmanaged(sched)
    ss = R.ss
    k = 0
    j = 0
    cut_left = -1
    rx_pending_ns = 0
    while k < n_ticks and j < log.shape[0]:
        if ctl[CTL_STOP] != 0:
            break
        due_ns, start = wait_for_tick(pace, k)
        hold = stall_at(sched, k)
        if hold > 0:  # injected stall: the loop is held, as a preempted one would be
            spin_until(start + hold * pace.period_ns)
        apply_driver_fault(sched, k, R.ring)
        rec_first = rec.counts[RC_N_REC]
        t_rx = drain_socket(net, R, k, ctl, CTL_RX, CTL_RX_DENIED, rec)
        pose_new = t_rx >= 0
        if pose_new:
            rx_pending_ns = t_rx
        before = ss[SS_CAUSE]
        cause = runtime_tick(R, k, pose_new, coef, knots, 0, px_none, log[j])
        if before == 0 and (cause == CAUSE_KILL or cause == CAUSE_DRIVER_ERROR):
            # latched from outside the kernel's data (kill word, backend error word):
            # replay has neither, so it gets the event
            record_event(rec, k, EV_CUT_BEFORE_TICK, cause, ss[SS_DETAIL])
        if pose_new:
            t_dac = monotonic_ns()
            hist_record(tm.age, t_dac - rx_pending_ns)
            for i in range(rec_first, rec.counts[RC_N_REC]):
                rec.dac_ns[i] = t_dac
        j += 1
        end = monotonic_ns()
        act = account_tick(tm, due_ns, start, end, pace.period_ns)
        ctl[CTL_TICKS] = j
        ctl[CTL_K] = k
        if act == CUTOFF and ss[SS_CAUSE] == 0:
            latch_overload(ss, tm.ov, k)
            record_event(rec, k, EV_CUT_AFTER_TICK, CAUSE_OVERLOAD, ss[SS_DETAIL])
        if cause != 0 and cut_left < 0:
            cut_left = after_cut_ticks
            ctl[CTL_CUT_K] = k
            ctl[CTL_CUT_NS] = end
        if cut_left >= 0:
            if cut_left == 0:
                break
            cut_left -= 1
        k = next_tick(tm, k)
    ctl[CTL_N_REC] = rec.counts[RC_N_REC]
    ctl[CTL_REC_FULL] = rec.counts[RC_FULL]
    ctl[CTL_N_EV] = rec.counts[RC_N_EV]
    return j


@njit(cache=True)
def replay_ticks(ticks: np.ndarray, rec: ReplayRecord, n_events: int, R: Runtime,
                 coef: np.ndarray, knots: np.ndarray, px_none: np.ndarray,
                 rxbuf: np.ndarray, log: np.ndarray) -> int:
    """Re-run the recorded ticks offline: the same datagrams at the same ticks.

    No clock, no socket: what made the real-time run non-deterministic (arrival times,
    overruns, operator commands) is in the recording, so the kernel's outputs must
    come out bit for bit identical. Returns rows written.
    """
    ss = R.ss
    r = 0
    e = 0
    events = rec.events
    for j in range(ticks.shape[0]):
        k = ticks[j]
        pose_new = False
        while r < rec.tick.shape[0] and rec.tick[r] == k:
            m = rec.len[r]
            for b in range(m):
                rxbuf[b] = rec.bytes[r, b]
            if ingest_datagram(R, rxbuf, m, True):
                pose_new = True
            r += 1
        e0 = e
        while e < n_events and events[e, 0] == k:
            if events[e, 1] == EV_CUT_BEFORE_TICK:
                latch_external(ss, events[e, 2], k, events[e, 3])
            e += 1
        runtime_tick(R, k, pose_new, coef, knots, 0, px_none, log[j])
        for i in range(e0, e):
            if events[i, 1] == EV_CUT_AFTER_TICK:
                latch_external(ss, events[i, 2], k, events[i, 3])
    return ticks.shape[0]

"""The paced loop: the whole 10 kHz tick on CLOCK_MONOTONIC, in one compiled call.

One skeleton for every paced use of the runtime, a flight (``hil-run --flight``,
``hil.rig.realtime``) and the daemon (``hil.rig.daemon_host``); lockstep, replay and
the bench run the same tick (``hil.runtime.tick``) and the same stages
(``hil.rig.loop_stages``) with time and datagrams from a recording or a simulated
world instead. Per tick k (due at t0 + k*period, integer ns):

    wait until the deadline (spin | hybrid | sleep)            -> wake latency
    [the daemon: serve the host's requests at the tick boundary]
    drain the UDP socket: recvfrom (non-blocking), source allowlist, Vicon parser;
        [a flight: every accepted datagram is recorded with its tick, for replay]
    runtime_tick: estimator -> controller -> safety -> drive -> DAC ring write
        [the daemon, idle: the estimator and the safe drive only]
    pose age = DAC write time - receive time of the pose it used
    TET = end - wake; overrun accounting and the overload policy

The loop runs ``nogil`` on its own thread; Python keeps the main thread for signals
and reads the histograms and counters while it runs. ``ctl`` is a small int64 array
both sides share: the stop request and the loop's progress.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from firmware_sim.faults import apply_driver_fault
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout
from hil.core.histogram import hist_record
from hil.core.overload import CUTOFF, OV_CAUSE, OV_OVERRUNS, overload_rearm
from hil.core.pacing import spin_until
from hil.core.recorder import ring_push
from hil.core.unmanaged import unmanaged, unmanaged_all
from hil.rig.daemon_host import (
    D_K_START,
    D_MODE,
    D_NSEG,
    MODE_FLY,
    DaemonHost,
    idle_tick,
    publish_snapshot,
    serve_requests,
)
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
    latch_overload,
)
from hil.runtime.tick import Runtime, runtime_tick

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
def paced_loop(span: tuple, pace: Pacing, net: Net, ctl: np.ndarray, R: Runtime, ref: tuple,
               px_none: np.ndarray, log: np.ndarray, rec: ReplayRecord | None, tm: Timing,
               sched: np.ndarray | None, host: DaemonHost | None) -> int:
    """Run up to ``span[0]`` paced ticks (or until ``ctl[CTL_STOP]``); returns ticks run.

    One skeleton for both paced loops, its optional stages compiled in or out by what
    is passed (numba prunes an ``is None`` branch on an argument):

    - a flight (``hil-run --flight``): ``host`` None. Each tick gets a ``log`` row;
      the accepted datagrams and the external cut-offs go to ``rec`` for replay, with
      the frame number and the time of the DAC write that used each (pose-to-drive
      latency against the sender's clock); ``sched``'s runtime faults act here (a
      stall holds the loop; a driver error sets the ring's error word). After a
      cut-off ``span[1]`` more ticks run (outputs safe, the bias ramping down), then
      the loop returns.
    - the daemon: ``host`` a :class:`~hil.rig.daemon_host.DaemonHost`, ``rec`` and
      ``sched`` None. Requests are served at the tick boundary; idle ticks keep the
      estimate and the safe drive going; flying ticks run the reference the host
      staged (``host.pend``) and push their row (``log[0]``) into the recorder's
      ring; a cut-off latches and the loop goes on until stopped.

    ``ref`` is (coef, knots) for a flight. ``log`` rows have t = k*dt, so ticks the
    overload rule skipped show as gaps in t.
    """
    # caller-owned arrays, alive for the whole call: no refcount traffic downstream
    net = unmanaged_all(net)
    R = unmanaged_all(R)
    tm = unmanaged_all(tm)
    ref = unmanaged_all(ref)
    ctl = unmanaged(ctl)
    px_none = unmanaged(px_none)
    log = unmanaged(log)
    ss, ov = R.ss, tm.ov
    coef, knots = ref
    n_ticks, after_cut_ticks = span
    k = 0
    n = 0
    cut_left = -1
    rx_pending_ns = 0
    tet = 0
    while ctl[CTL_STOP] == 0:
        if host is None and (k >= n_ticks or n >= log.shape[0]):
            break  # a flight ends; the daemon runs until stopped
        due_ns, start = wait_for_tick(pace, k)
        if sched is not None:
            hold = stall_at(sched, k)
            if hold > 0:  # injected stall: the loop is held, as a preempted one would be
                spin_until(start + hold * pace.period_ns)
            apply_driver_fault(sched, k, R.ring)
        fly_mode = True
        if host is not None:
            serve_requests(host.dctl, k, R, host.pend, ov, host.log_ctr)
            fly_mode = host.dctl[D_MODE] == MODE_FLY
        rec_first = 0
        if rec is not None:
            rec_first = rec.counts[RC_N_REC]
        t_rx = drain_socket(net, R, k, ctl, CTL_RX, CTL_RX_DENIED, rec)
        pose_new = t_rx >= 0
        if pose_new:
            rx_pending_ns = t_rx
        before = ss[SS_CAUSE]
        cause = 0
        if host is None:
            cause = runtime_tick(R, k, pose_new, coef, knots, 0, px_none, log[n])
        else:
            nseg = host.dctl[D_NSEG]
            if fly_mode and nseg > 0:
                cause = runtime_tick(R, k, pose_new, host.pend.coef[:nseg],
                                     host.pend.knots[:nseg + 1], host.dctl[D_K_START],
                                     px_none, log[0])
                ring_push(host.log_ring, host.log_ctr, log[0])
            else:
                idle_tick(R, k, pose_new, host.zero_wrench)
        if rec is not None and before == 0 and (cause == CAUSE_KILL
                                                or cause == CAUSE_DRIVER_ERROR):
            # latched from outside the kernel's data (kill word, backend error word):
            # replay has neither, so it gets the event
            record_event(rec, k, EV_CUT_BEFORE_TICK, cause, ss[SS_DETAIL])
        if pose_new:
            t_dac = monotonic_ns()
            hist_record(tm.age, t_dac - rx_pending_ns)
            if rec is not None:
                for i in range(rec_first, rec.counts[RC_N_REC]):
                    rec.dac_ns[i] = t_dac
        n += 1
        end = monotonic_ns()
        tet = end - start
        act = account_tick(tm, due_ns, start, end, pace.period_ns)
        ctl[CTL_TICKS] = n
        ctl[CTL_K] = k
        if act == CUTOFF and ss[SS_CAUSE] == 0 and fly_mode:
            latch_overload(ss, ov, k)
            if rec is not None:
                record_event(rec, k, EV_CUT_AFTER_TICK, CAUSE_OVERLOAD, ss[SS_DETAIL])
        elif host is not None and ov[OV_CAUSE] != 0 and not fly_mode:
            # idle: nothing is driven, so a late tick harms nothing; keep judging afresh
            # (late ticks stay counted) instead of latching a cut-off for the next flight
            overload_rearm(ov)
        if host is None:
            if cause != 0 and cut_left < 0:
                cut_left = after_cut_ticks
                ctl[CTL_CUT_K] = k
                ctl[CTL_CUT_NS] = end
            if cut_left >= 0:
                if cut_left == 0:
                    break
                cut_left -= 1
        else:
            if k % host.snap_every == 0:
                publish_snapshot(host.snap, k, R.est, R.ref, ss, host.dctl[D_MODE], tet,
                                 ov[OV_OVERRUNS], R.wrench)
        k = next_tick(tm, k)
    if rec is not None:
        ctl[CTL_N_REC] = rec.counts[RC_N_REC]
        ctl[CTL_REC_FULL] = rec.counts[RC_FULL]
        ctl[CTL_N_EV] = rec.counts[RC_N_EV]
    return n

"""The rig's loop: one compiled skeleton around the runtime's tick, for every mode.

Lockstep, a real-time flight, the daemon, replay and the bench all run ``rig_loop``;
a mode is the set of optional stages it is handed (numba compiles one specialization
per set, each with the absent stages pruned out, so no mode pays for another's):

=================  =====  =====  =========  ========  ========  ==============  =====
mode               clock  net    world      player    host      rec             sched
=================  =====  =====  =========  ========  ========  ==============  =====
lockstep           -      -      the world  -         -         -               yes
real-time flight   yes    yes    -          -         -         for replay      yes
daemon             yes    yes    -          -         the host  -               -
daemon, lockstep   yes    -      the world  -         the host  -               -
replay             -      -      -          datagrams -         -               -
bench (kernel)     -      -      -          poses     -         -               -
=================  =====  =====  =========  ========  ========  ==============  =====

Per tick k:

    [clock]  wait until t0 + k*period (spin | hybrid | sleep)            -> wake latency
    [sched]  injected runtime faults: a stall holds the loop (paced) or the runtime
             (lockstep); a driver error sets the DAC ring's error word
    [host]   the daemon's requests, served at the tick boundary
    [clock]  a world process's lag behind the wall clock (hil.rig.world_watch):
             cut-off world-late
    inputs   [world] the simulated cameras, network and injected datagrams
             [net] the UDP socket through the source allowlist  [player] a recording
             [rec] each accepted datagram recorded with its tick, for replay
    [world]  virtual time: the overload rule judges an injected stall
    tick     runtime_tick: estimator -> controller -> safety -> drive -> DAC ring
             (the daemon idle: the estimator and the safe drive only)
    [world]  the world's actuators and physics, its view of the outputs
    [clock]  pose age, TET, the overload rule on the measured tick
    after a cut-off ``span[2]`` more ticks run (outputs safe), then the loop returns;
    the daemon latches it and goes on until stopped

A paced loop runs ``nogil`` on its own thread; Python keeps the main thread for
signals and reads the histograms and the ``ctl`` words (:data:`LOOP_CONTROL`) while it
runs. The ``ctl`` words also carry the loop's state across calls, so lockstep can run
a flight in chunks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.device_io import device_output
from firmware_sim.faults import apply_driver_fault
from hil.core.clock import monotonic_ns
from hil.core.faultspec import any_injected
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
from hil.rig.lockstep_stages import (
    LockstepWorld,
    judge_virtual_time,
    runtime_held,
    world_inputs,
    world_outputs,
)
from hil.rig.loop_stages import (
    EV_CUT_AFTER_TICK,
    EV_CUT_BEFORE_TICK,
    RC_FULL,
    RC_N_EV,
    RC_N_REC,
    Clock,
    Net,
    Playback,
    ReplayRecord,
    account_tick,
    drain_socket,
    next_tick,
    play_cutoffs,
    play_inputs,
    record_event,
    record_timing,
    wait_for_clock,
)
from hil.rig.world_watch import WW_LAG, watch_world
from hil.runtime.fault_hooks import stall_at
from hil.runtime.safety import (
    CAUSE_DRIVER_ERROR,
    CAUSE_KILL,
    CAUSE_OVERLOAD,
    CAUSE_WORLD_LATE,
    SS_CAUSE,
    SS_DETAIL,
    latch_external,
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
    ("rows", 1, "log rows written so far"),
    ("post_left", 1, "ticks still to run after the cut-off, -1 before one"),
    ("stall_left", 1, "lockstep: ticks an injected stall still holds the runtime"),
    ("stall_onset", 1, "lockstep: the held stall's first tick, -1 none"),
), size=16)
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
CTL_ROWS = LOOP_CONTROL.ROWS
CTL_POST_LEFT = LOOP_CONTROL.POST_LEFT
CTL_STALL_LEFT = LOOP_CONTROL.STALL_LEFT
CTL_STALL_ONSET = LOOP_CONTROL.STALL_ONSET
CTL_N = LOOP_CONTROL.size

# span[1] for a loop that ends with its inputs (replay) or never (the daemon)
UNBOUNDED = 1 << 62


class Stages(NamedTuple):
    """``rig_loop``'s optional stages by name, in its parameter order: a mode names the
    ones it hands the loop, ``rig_loop(span, ctl, R, ref, log, *Stages(world=w))``, and
    the rest stay None (pruned from that specialization)."""

    clock: Clock | None = None
    net: Net | None = None
    world: LockstepWorld | None = None
    player: Playback | None = None
    host: DaemonHost | None = None
    rec: ReplayRecord | None = None
    sched: np.ndarray | None = None


def new_loop_control() -> np.ndarray:
    """The ``ctl`` words of a loop that has run no tick yet."""
    ctl = np.zeros(CTL_N, np.int64)
    ctl[CTL_CUT_K] = -1
    ctl[CTL_POST_LEFT] = -1
    ctl[CTL_STALL_ONSET] = -1
    return ctl


@njit(cache=True, nogil=True)
def rig_loop(span: tuple, ctl: np.ndarray, R: Runtime, ref: tuple, log: tuple,
             clock: Clock | None, net: Net | None, world: LockstepWorld | None,
             player: Playback | None, host: DaemonHost | None, rec: ReplayRecord | None,
             sched: np.ndarray | None) -> int:
    """Run ticks from ``span[0]`` until ``span[1]`` ticks on (or the log is full, the
    post-cut-off ticks have run, the player's ticks are played, ``ctl[CTL_STOP]``);
    returns the log rows written so far (``ctl[CTL_ROWS]``).

    ``span`` is (first tick, ticks, ticks to run after a cut-off); ``ref`` the
    reference (coef, knots, the tick it started); ``log`` (rows, truth): the log rows
    written one per tick the runtime runs, and the true state each logs (the world's
    plant state, zeros or NaN when unknown). With ``host`` (the daemon) the loop runs
    until stopped: requests are served at the tick boundary, idle ticks keep the
    estimate and the safe drive going, flying ticks run the reference the host staged
    (``host.pend``) and push their row (``rows[0]``) into the recorder's ring, and a
    cut-off latches while the loop goes on. With ``clock``, ``log`` rows have
    t = k*dt, so ticks the overload rule skipped show as gaps in t.
    """
    # caller-owned arrays, alive for the whole call: no refcount traffic downstream (a
    # bundle left managed costs an atomic incref/decref per array each time a member is
    # taken: a Playback left managed cost the bench ~150 ns per tick)
    R = unmanaged_all(R)
    ref = unmanaged_all(ref)
    log = unmanaged_all(log)
    ctl = unmanaged(ctl)
    if clock is not None:
        clk = unmanaged_all(clock)
    if net is not None:
        nu = unmanaged_all(net)
    if world is not None:
        wu = unmanaged_all(world)
    if player is not None:
        pu = unmanaged_all(player)
    if host is not None:
        hu = unmanaged_all(host)
    ru = rec  # handed on to drain_socket as it is when None
    if rec is not None:
        ru = unmanaged_all(rec)
    if sched is not None:
        su = unmanaged(sched)
    ss = R.ss
    coef, knots, k_start = ref
    rows, truth = log
    k0, n_ticks, post_ticks = span
    faulty = False
    if sched is not None:
        faulty = any_injected(su)
    k = k0
    row = ctl[CTL_ROWS]
    rx_pending_ns = 0
    tet = 0
    while ctl[CTL_STOP] == 0:
        if player is not None:
            if row >= pu.ticks.shape[0]:
                break
            k = pu.ticks[row]
        if host is None and (k - k0 >= n_ticks or row >= rows.shape[0]
                             or ctl[CTL_POST_LEFT] == 0):
            break  # a flight ends; the daemon runs until stopped
        due = 0
        start = 0
        if clock is not None:
            due, start = wait_for_clock(clk, R.ring, k)
        alive = True
        if sched is not None:
            if faulty:
                if clock is not None:
                    hold = stall_at(su, k)
                    if hold > 0:  # injected stall: held, as a preempted loop would be
                        spin_until(start + hold * clk.pace.period_ns)
                else:
                    alive = runtime_held(ctl, CTL_STALL_LEFT, CTL_STALL_ONSET, su, k)
                apply_driver_fault(su, k, R.ring)
        fly_mode = True
        if host is not None:
            serve_requests(hu.dctl, k, R, hu.pend, clk.timing.ov, hu.log_ctr)
            fly_mode = hu.dctl[D_MODE] == MODE_FLY
        # inputs: the world's, the socket's or a recording's
        rec_first = 0
        if rec is not None:
            rec_first = ru.counts[RC_N_REC]
        pose_new = False
        if world is not None:
            pose_new = world_inputs(wu, R, k, k * R.dt, alive, faulty)
        if net is not None:
            t_rx = drain_socket(nu, R, k, ctl, CTL_RX, CTL_RX_DENIED, ru)
            pose_new = t_rx >= 0
            if pose_new:
                rx_pending_ns = t_rx
        e0 = 0
        if player is not None:
            pose_new = play_inputs(pu, R, k, row)
            e0 = pu.cursor[1]
            pu.cursor[1] = play_cutoffs(pu, ss, k, e0, EV_CUT_BEFORE_TICK)
        if clock is not None and world is None:
            # a world process's lag at this wake (the rule is off without one); judged
            # only while something is driven
            verdict = watch_world(clk.timing.world, clk.pace.t0_ns, clk.pace.period_ns, k,
                                  start)
            if verdict != 0 and fly_mode and ss[SS_CAUSE] == 0:
                detail = clk.timing.world.state[WW_LAG] // 1000  # us
                latch_external(ss, CAUSE_WORLD_LATE, k, detail)
                if rec is not None:  # replay has no world: it gets the event
                    record_event(ru, k, EV_CUT_BEFORE_TICK, CAUSE_WORLD_LATE, detail)
        # the tick
        cause = 0
        if alive:
            if world is not None:
                judge_virtual_time(wu, ss, ctl, CTL_STALL_LEFT, CTL_STALL_ONSET, k, faulty)
            before = ss[SS_CAUSE]
            if host is None:
                cause = runtime_tick(R, k, pose_new, coef, knots, k_start, truth, rows[row])
                row += 1
            else:
                nseg = hu.dctl[D_NSEG]
                if fly_mode and nseg > 0:
                    cause = runtime_tick(R, k, pose_new, hu.pend.coef[:nseg],
                                         hu.pend.knots[:nseg + 1], hu.dctl[D_K_START],
                                         truth, rows[0])
                    ring_push(hu.log_ring, hu.log_ctr, rows[0])
                else:
                    idle_tick(R, k, pose_new, hu.zero_wrench)
            if rec is not None and before == 0 and (cause == CAUSE_KILL
                                                    or cause == CAUSE_DRIVER_ERROR):
                # latched from outside the kernel's data (kill word, backend error
                # word): replay has neither, so it gets the event
                record_event(ru, k, EV_CUT_BEFORE_TICK, cause, ss[SS_DETAIL])
        else:  # lockstep: the runtime is held by a stall, or gone
            cause = ss[SS_CAUSE]
            if ctl[CTL_STALL_LEFT] > 0:
                ctl[CTL_STALL_LEFT] -= 1
        if player is not None:
            play_cutoffs(pu, ss, k, e0, EV_CUT_AFTER_TICK)
            if row - 1 < pu.codes.shape[0]:
                for i in range(pu.codes.shape[1]):
                    pu.codes[row - 1, i] = R.codes[i]
        if world is not None:
            world_outputs(wu, R, k, faulty)
        end = 0
        if clock is not None:
            device_output(clk.device, R.ring)  # a card written by the loop itself
            if pose_new:
                t_dac = monotonic_ns()
                hist_record(clk.timing.age, t_dac - rx_pending_ns)
                if rec is not None:
                    for i in range(rec_first, ru.counts[RC_N_REC]):
                        ru.dac_ns[i] = t_dac
            end = monotonic_ns()
            tet = end - start
            if world is not None:
                # lockstep paced to the wall clock: the world runs on the loop's virtual
                # time, so a late wake delays the simulated robot as much as the drive
                # and harms nothing (judge_virtual_time is the overload rule's judge);
                # the wake is how far the loop ran behind the wall clock
                record_timing(clk.timing, due, start, end)
            else:
                act = account_tick(clk.timing, due, start, end, clk.pace.period_ns)
                if act == CUTOFF and ss[SS_CAUSE] == 0 and fly_mode:
                    latch_overload(ss, clk.timing.ov, k)
                    if rec is not None:
                        record_event(ru, k, EV_CUT_AFTER_TICK, CAUSE_OVERLOAD,
                                     ss[SS_DETAIL])
                elif host is not None and clk.timing.ov[OV_CAUSE] != 0 and not fly_mode:
                    # idle: nothing is driven, so a late tick harms nothing; keep judging
                    # afresh (late ticks stay counted) instead of latching a cut-off for
                    # the next flight
                    overload_rearm(clk.timing.ov)
        ctl[CTL_TICKS] += 1
        ctl[CTL_K] = k
        ctl[CTL_ROWS] = row
        if host is None:
            if cause != 0 and ctl[CTL_POST_LEFT] < 0:
                ctl[CTL_POST_LEFT] = post_ticks
                ctl[CTL_CUT_K] = k
                ctl[CTL_CUT_NS] = end
            elif ctl[CTL_POST_LEFT] > 0:
                ctl[CTL_POST_LEFT] -= 1
        elif k % hu.snap_every == 0:
            publish_snapshot(hu.snap, k, R.est, R.ref, ss, hu.dctl[D_MODE], tet,
                             clk.timing.ov[OV_OVERRUNS], R.wrench)
        if world is not None:
            k += 1  # virtual time never skips: a late lockstep loop catches up
        elif clock is not None:
            k = next_tick(clk.timing, k)  # a real-time loop may skip the ticks a stall passed
        else:
            k += 1
    if rec is not None:
        ctl[CTL_N_REC] = ru.counts[RC_N_REC]
        ctl[CTL_N_EV] = ru.counts[RC_N_EV]
        ctl[CTL_REC_FULL] = ru.counts[RC_FULL]
    return row

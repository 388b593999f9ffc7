"""The simulated board's clock: its compiled ``nogil`` thread, one sample per tick.

A real board's firmware has its own clock: a pause of the host does not stop its
waveform. This thread runs on the host, so after a late wake it makes the samples the
firmware would have made meanwhile (:func:`board_catch_up`), each with its setpoint as it
stood at that sample, and the world, which reads them by tick stamp, sees what hardware
would have done across the pause. Frames reach it two ways: the bus side's mailbox
(``MB_*``, a setpoint the Python side validated) and, in real time, the bus FIFO the
host's loop sends on (:mod:`firmware_sim.board_rx`), with its heartbeat going back on a
second FIFO -- neither waits for the interpreter.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac import ring
from firmware_sim.board_core import (
    B_ARMED,
    B_K,
    BP_INTERP,
    CMD_ARM_RT,
    CMD_DISARM_RT,
    MB_ARRIVED,
    MB_CMD,
    MB_K,
    MB_MAX_SKIP,
    MB_SEQ,
    MB_SKIPPED,
    MB_STOP,
    MB_T0,
    MB_TRIPS,
    MB_VALUES,
    board_apply,
    board_arm,
    board_synth,
)
from firmware_sim.board_rx import (
    RX_SP_CAND,
    RX_SP_LAST,
    board_heartbeat,
    board_take_frames,
)
from hil.core.clock import monotonic_ns
from hil.core.pacing import SLEEP, wait_until


class BoardLink(NamedTuple):
    """The board's side of a compiled bus (all preallocated): its receive state, the
    host's frames in, its heartbeats out, and scratch."""

    rx: np.ndarray  # int64[RX_N] (firmware_sim.board_rx)
    down: np.ndarray  # int64 frame FIFO, host loop -> board (one unused word: none)
    host: np.ndarray  # int64 frame FIFO, the host's Python side -> board
    up: np.ndarray  # int64 frame FIFO, board -> host (one unused word: none)
    slot: np.ndarray  # int64[FQ_N] scratch
    raw: np.ndarray  # int64[5] scratch


@njit(cache=True, nogil=True)
def _frames(bp, bs, out, mb, vals, link: BoardLink, by_ns: float) -> None:
    if link.down.shape[0] > 1:
        board_take_frames(bp, bs, link.rx, mb, out, link.down, link.host, by_ns, link.slot,
                          link.raw, vals)


@njit(cache=True, nogil=True)
def _beat(bs, link: BoardLink, now_ns: int) -> None:
    if link.up.shape[0] > 1:
        board_heartbeat(bs, link.rx, link.up, now_ns)


@njit(cache=True, nogil=True)
def board_take_setpoint(bp: np.ndarray, bs: np.ndarray, mb: np.ndarray, vals: np.ndarray,
                        last_seq: float, by_ns: float) -> float:
    """The mailbox's setpoint, if new, complete (seqlock) and handed over by ``by_ns``:
    applied. Returns the sequence taken."""
    s1 = mb[MB_SEQ]
    if s1 != last_seq and np.int64(s1) % 2 == 0 and mb[MB_ARRIVED] <= by_ns:
        for i in range(5):
            vals[i] = mb[MB_VALUES + i]
        if mb[MB_SEQ] == s1:
            board_apply(bs, vals, np.int64(bp[BP_INTERP]))
            return s1
    return last_seq


@njit(cache=True, nogil=True)
def board_catch_up(bp: np.ndarray, bs: np.ndarray, out: np.ndarray, codes: np.ndarray,
                   mb: np.ndarray, vals: np.ndarray, last_seq: float, n: int, t0_ns: int,
                   period_ns: int, offset_ns: int, link: BoardLink) -> float:
    """The ``n`` samples a late wake missed, made now as the firmware made them on its
    own clock: from the setpoint it had, a setpoint handed over during the pause taking
    effect at the sample it arrived (``MB_ARRIVED``), the watchdog counting as the real
    board's (a host pause longer than it trips it). Returns the mailbox sequence taken."""
    for _ in range(n):
        k = np.int64(bs[B_K])
        due = t0_ns + k * period_ns + offset_ns
        last_seq = board_take_setpoint(bp, bs, mb, vals, last_seq, due)
        _frames(bp, bs, out, mb, vals, link, due)
        if board_synth(bp, bs, 1, out, codes):
            mb[MB_TRIPS] += 1.0
        _beat(bs, link, due)
    return last_seq


@njit(cache=True, nogil=True)
def board_rt_loop(bp: np.ndarray, bs: np.ndarray, out: np.ndarray, codes: np.ndarray,
                  mb: np.ndarray, vals: np.ndarray, t0_ns: int, period_ns: int,
                  strategy: int, margin_ns: int, offset_ns: int, link: BoardLink) -> int:
    """The board's firmware clock: one sample per tick, paced on CLOCK_MONOTONIC.

    ``t0_ns`` 0: the clock waits (sleeping) for the flight's t0 in ``MB_T0``, so it can
    be started before the runtime's loop picks it and begins with the loop's first tick.

    Runs ``nogil`` on its own thread so the 10 kHz synthesis never waits for Python; the
    bus side hands it each valid setpoint through the seqlocked mailbox and its ARM /
    DISARM through the command word, so the output ring keeps a single writer. Sample k
    is made at t0 + k period + ``offset_ns`` (after the runtime's tick, before the
    world reads it). Returns samples synthesised.

    After a late wake it makes the missed samples first (``board_catch_up``, see the
    module docstring).
    """
    if t0_ns == 0:  # started before the flight's t0 was picked: wait for it
        while mb[MB_T0] == 0.0 and mb[MB_STOP] == 0.0:
            wait_until(monotonic_ns() + 200_000, SLEEP, 0)  # never spin: it is FIFO
        t0_ns = np.int64(mb[MB_T0])
        bs[B_K] = max(bs[B_K], (monotonic_ns() - t0_ns - offset_ns) // period_ns, 0.0)
    last_seq = mb[MB_SEQ]
    n = 0
    nch = np.int64(out[ring.H_NCH])
    cap = (out.shape[0] - ring.HDR - nch) // (ring.SL_CODES + nch) - 1  # ring slots
    while mb[MB_STOP] == 0.0:
        k = np.int64(bs[B_K])
        late = (monotonic_ns() - t0_ns - offset_ns) // period_ns - k
        if late > 1:
            mb[MB_SKIPPED] += late
            if bs[B_ARMED] != 0.0:  # a stall the watchdog could see
                mb[MB_MAX_SKIP] = max(mb[MB_MAX_SKIP], late)
            if late > cap:  # older than the ring can hold: no reader can take them
                bs[B_K] += late - cap
                late = cap
            last_seq = board_catch_up(bp, bs, out, codes, mb, vals, last_seq, late, t0_ns,
                                      period_ns, offset_ns, link)
            n += late
            k = np.int64(bs[B_K])
        wait_until(t0_ns + k * period_ns + offset_ns, strategy, margin_ns)
        cmd = np.int64(mb[MB_CMD])
        if cmd == CMD_ARM_RT:
            board_arm(bs, out)
            link.rx[RX_SP_LAST] = -1
            link.rx[RX_SP_CAND] = -1
            mb[MB_CMD] = 0.0
        elif cmd == CMD_DISARM_RT:
            bs[B_ARMED] = 0.0
            ring.write_safe(out, k)
            mb[MB_CMD] = 0.0
        last_seq = board_take_setpoint(bp, bs, mb, vals, last_seq, np.inf)
        _frames(bp, bs, out, mb, vals, link, np.inf)
        if board_synth(bp, bs, 1, out, codes):
            mb[MB_TRIPS] += 1.0
        _beat(bs, link, monotonic_ns())
        n += 1
        mb[MB_K] = bs[B_K]
    return n

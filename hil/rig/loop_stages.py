"""The rig loop's stages for time, the socket and recordings, and the bundles they take.

The rig's loop (``hil.rig.rig_loop``) runs every mode; what a mode adds is a bundle
and its stages. Here: :class:`Pacing` and :class:`Timing` (a paced mode waits for each
deadline and judges how late it was: :class:`Clock` holds both), :class:`Net` (the
Vicon socket and its source allowlist, drained into the runtime's parser),
:class:`ReplayRecord` (what a real-time flight records so that replay can re-run it:
the accepted datagrams and the cut-off events) and :class:`Playback` (recorded inputs
played back at their ticks: replay's datagrams and events, or the bench's parsed
poses). Lockstep's world stages are ``hil.rig.lockstep_stages``; the daemon's,
``hil.rig.daemon_host``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.device_io import DIO_PACE, PACE_DEVICE, DeviceIO, device_wait
from drivers.mocap.vicon_wire import VS_LAST_FRAME
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout
from hil.core.histogram import hist_record
from hil.core.net import recv_nowait, source_allowed
from hil.core.overload import OV_ADVANCE, overload_update
from hil.core.pacing import tick_start_ns, wait_until
from hil.rig.world_watch import WorldWatch
from hil.runtime.safety import latch_external
from hil.runtime.tick import POSE_N, RT_FRAME, Runtime, ingest_datagram


class Pacing(NamedTuple):
    """Tick k is due at ``t0_ns + k * period_ns`` on CLOCK_MONOTONIC."""

    period_ns: int
    t0_ns: int
    strategy: int  # hil.core.pacing strategy code (spin | hybrid | sleep)
    margin_ns: int  # hybrid: spin this long before the deadline


class Net(NamedTuple):
    """The runtime's UDP socket: a non-blocking fd, its receive scratch, the allowlist."""

    fd: int
    rxbuf: np.ndarray  # uint8, one datagram
    addr: np.ndarray  # uint8[16], the sender's sockaddr
    addrlen: np.ndarray  # uint32[1]
    allow: np.ndarray  # hil.core.net.allowlist_array


# The most datagrams one tick takes from the socket (about 1 us each): a flood, or the
# backlog a stalled loop finds (a full receive buffer holds ~1600), cannot stretch a
# tick toward the overload rule's 4 ms hold limit; the rest wait for the next ticks,
# in order. Tracker sends at most one pose per tick, so a flood of up to 63 datagrams
# per tick is refused without building a backlog.
MAX_DATAGRAMS_PER_TICK = 64

# event records (int64[n, EV_N]: tick, kind, cause, detail) replay needs besides the
# datagrams
EV_CUT_BEFORE_TICK = 1  # latched at the start of the tick (kill word, driver error word)
EV_CUT_AFTER_TICK = 2  # latched after the tick ran (timing overload)
EV_N = 4

# ReplayRecord counters (int64)
RECORDER_COUNTS = Layout("RC_", (
    ("n_rec", 1, "accepted datagrams recorded"),
    ("full", 1, "accepted datagrams not recorded (recorder full)"),
    ("n_ev", 1, "events recorded"),
))
RC_N_REC = RECORDER_COUNTS.N_REC
RC_FULL = RECORDER_COUNTS.FULL
RC_N_EV = RECORDER_COUNTS.N_EV
RC_N = RECORDER_COUNTS.size


class ReplayRecord(NamedTuple):
    """What makes a real-time run replayable: each accepted datagram with its tick,
    and the cut-offs latched from outside the runtime's data (int64[n, 4] events)."""

    tick: np.ndarray
    len: np.ndarray
    bytes: np.ndarray  # uint8[n, max_len]
    frame: np.ndarray  # the parser's frame number of each
    dac_ns: np.ndarray  # when the DAC write that used it happened
    events: np.ndarray  # (tick, kind, cause, detail): EV_*
    counts: np.ndarray  # RC_*


def new_replay_record(n: int, max_len: int = 2048, n_events: int = 64) -> ReplayRecord:
    """Room for ``n`` datagrams of up to ``max_len`` bytes (the caller bounds both) and
    ``n_events`` events."""
    return ReplayRecord(tick=np.zeros(n, np.int64), len=np.zeros(n, np.int64),
                    bytes=np.zeros((n, max_len), np.uint8), frame=np.zeros(n, np.int64),
                    dac_ns=np.zeros(n, np.int64), events=np.zeros((n_events, EV_N), np.int64),
                    counts=np.zeros(RC_N, np.int64))


class Timing(NamedTuple):
    """Wake latency, TET and pose-age histograms (hil.core.histogram), and the two
    lateness rules: the overload rule on the loop's own ticks (hil.core.overload) and
    the world-late rule on a simulated world process (hil.rig.world_watch; off,
    ``world_watch_off()``, where there is none)."""

    wake: np.ndarray
    tet: np.ndarray
    age: np.ndarray
    ov: np.ndarray
    world: WorldWatch


class Clock(NamedTuple):
    """A paced mode's time: when ticks are due and how late they ran, and the card the
    paced loop writes every tick (``drivers.dac.device_io``; ``device_io_none()`` when
    the ring's consumer is elsewhere), which may also be what paces it."""

    pace: Pacing
    timing: Timing
    device: DeviceIO


class ParsedPoses(NamedTuple):
    """Poses as the parser left them, one per tick (the bench's kernel measures the
    tick alone, so its inputs skip the parser); zero rows for none."""

    pose: np.ndarray  # (n, POSE_N)
    fresh: np.ndarray  # bool (n,): accepted this tick
    frame: np.ndarray  # int64 (n,): the accepted pose's frame number


class Playback(NamedTuple):
    """Recorded inputs played back at the ticks they were taken, in place of a socket
    or a world: ``ticks[j]`` is the tick of row j (a real-time run's skipped ticks stay
    skipped). Replay plays ``datagrams`` (the accepted datagrams, through the parser,
    and the cut-off events latched from outside the runtime's data); the bench plays
    ``parsed`` instead. ``codes`` (rows, channels) receives each tick's DAC codes
    (zero rows: not kept)."""

    ticks: np.ndarray
    cursor: np.ndarray  # int64[2]: next datagram, next event
    datagrams: ReplayRecord  # counts[RC_N_EV] events are played
    rxbuf: np.ndarray  # uint8: the parser's receive buffer
    parsed: ParsedPoses
    codes: np.ndarray


def new_playback(ticks: np.ndarray, datagrams: ReplayRecord | None = None,
                 parsed: ParsedPoses | None = None, n_codes: int = 0,
                 channels: int = 0) -> Playback:
    """A :class:`Playback` from ``ticks`` and one kind of recorded input (the other
    left empty); ``n_codes`` rows of DAC codes kept."""
    if datagrams is None:
        datagrams = new_replay_record(0, 1, 0)
    if parsed is None:
        parsed = ParsedPoses(np.zeros((0, POSE_N)), np.zeros(0, np.bool_),
                             np.zeros(0, np.int64))
    return Playback(np.ascontiguousarray(ticks, np.int64), np.zeros(2, np.int64), datagrams,
                    np.zeros(max(2048, datagrams.bytes.shape[1]), np.uint8), parsed,
                    np.zeros((n_codes, channels), np.int64))


@njit(cache=True, nogil=True, inline="always")
def play_inputs(pb: Playback, R: Runtime, k: int, j: int) -> bool:
    """Row ``j`` (tick ``k``)'s recorded inputs into the runtime: the datagrams
    recorded at ``k`` through the parser, or the parsed pose of row ``j``. True when a
    fresh pose came."""
    rec, buf = pb.datagrams, pb.rxbuf
    pose_new = False
    r = pb.cursor[0]
    while r < rec.tick.shape[0] and rec.tick[r] == k:
        # bounded here too (replay's ``check_bounds`` refused a bad file before this)
        m = min(max(rec.len[r], 0), rec.bytes.shape[1], buf.shape[0])
        for b in range(m):
            buf[b] = rec.bytes[r, b]
        if ingest_datagram(R, buf, m, True):
            pose_new = True
        r += 1
    pb.cursor[0] = r
    p = pb.parsed
    if j < p.pose.shape[0]:
        pose_new = p.fresh[j]
        if pose_new:
            R.rt[RT_FRAME] = p.frame[j]
        for i in range(R.pose.shape[0]):
            R.pose[i] = p.pose[j, i]
    return pose_new


@njit(cache=True, nogil=True, inline="always")
def play_cutoffs(pb: Playback, ss: np.ndarray, k: int, e0: int, kind: int) -> int:
    """Latch the recorded cut-offs of ``kind`` at tick ``k`` from event ``e0`` on (the
    kill word and the backend's error word before the tick, the timing overload after
    it: replay has none of them); returns the event after tick ``k``'s."""
    events = pb.datagrams.events
    n_events = min(pb.datagrams.counts[RC_N_EV], events.shape[0])
    e = e0
    while e < n_events and events[e, 0] == k:
        if events[e, 1] == kind:
            latch_external(ss, events[e, 2], k, events[e, 3])
        e += 1
    return e


@njit(cache=True, nogil=True)
def wait_for_tick(pace: Pacing, k: int) -> tuple[int, int]:
    """Wait until tick ``k`` is due; (due, wake) in ns."""
    due = tick_start_ns(pace.t0_ns, k, pace.period_ns)
    return due, wait_until(due, pace.strategy, pace.margin_ns)


@njit(cache=True, nogil=True)
def wait_for_clock(clock: Clock, ring: np.ndarray, k: int) -> tuple[int, int]:
    """Wait for tick ``k``: on the host's clock, or on the card's sample clock when it
    paces the loop (NI's hardware-timed single point). Then the wake is the tick's
    start by definition, and a tick the card reports late is due a period earlier, so
    the overload rule counts it as an overrun and judges the hold as ever. (due, wake)."""
    if clock.device.words[DIO_PACE] == PACE_DEVICE:
        late = device_wait(clock.device, ring)
        wake = monotonic_ns()
        return (wake - clock.pace.period_ns if late else wake), wake
    return wait_for_tick(clock.pace, k)


@njit(cache=True, nogil=True)
def record_datagram(rec: ReplayRecord, k: int, buf: np.ndarray, nb: int, frame: int) -> None:
    """One accepted datagram with its tick (counted as not recorded when full)."""
    n = rec.counts[RC_N_REC]
    if n >= rec.tick.shape[0]:
        rec.counts[RC_FULL] += 1
        return
    rec.tick[n] = k
    m = min(nb, buf.shape[0], rec.bytes.shape[1])
    rec.len[n] = m
    for b in range(m):
        rec.bytes[n, b] = buf[b]
    rec.frame[n] = frame
    rec.counts[RC_N_REC] = n + 1


@njit(cache=True, nogil=True)
def drain_socket(net: Net, R: Runtime, k: int, counts: np.ndarray, rx_i: int, denied_i: int,
                 rec: ReplayRecord | None) -> int:
    """Take the waiting datagrams into the parser, at most ``MAX_DATAGRAMS_PER_TICK``
    (non-blocking; the allowlist decides whether a sender may be believed). Counts each
    in ``counts[rx_i]`` and each denied one in ``counts[denied_i]``; records each
    accepted one in ``rec`` (room permitting; None records nothing).
    Returns the receive time of the newest accepted pose, ns, or -1 when none came."""
    t_new = -1
    for _ in range(MAX_DATAGRAMS_PER_TICK):
        nb = recv_nowait(net.fd, net.rxbuf, net.addr, net.addrlen)
        if nb < 0:
            break
        counts[rx_i] += 1
        t_rx = monotonic_ns()
        ok = source_allowed(net.addr, net.allow)
        if not ok:
            counts[denied_i] += 1
        if ingest_datagram(R, net.rxbuf, nb, ok):
            t_new = t_rx
            if rec is not None:  # compiled out for a loop that records nothing
                record_datagram(rec, k, net.rxbuf, nb, R.vstate[VS_LAST_FRAME])
    return t_new


@njit(cache=True, nogil=True)
def record_event(rec: ReplayRecord, k: int, kind: int, cause: int, detail: int) -> None:
    """One cut-off event for replay (dropped when the table is full)."""
    n = rec.counts[RC_N_EV]
    if n < rec.events.shape[0]:
        rec.events[n, 0] = k
        rec.events[n, 1] = kind
        rec.events[n, 2] = cause
        rec.events[n, 3] = detail
        rec.counts[RC_N_EV] = n + 1


@njit(cache=True, nogil=True)
def record_timing(tm: Timing, due: int, start: int, end: int) -> None:
    """Wake latency and TET into the histograms."""
    hist_record(tm.wake, start - due)
    hist_record(tm.tet, end - start)


@njit(cache=True, nogil=True)
def account_tick(tm: Timing, due: int, start: int, end: int, period_ns: int) -> int:
    """Wake latency and TET into the histograms, then the overload rule's verdict on
    this tick (``hil.core.overload``: OK, or CUTOFF)."""
    record_timing(tm, due, start, end)
    return overload_update(tm.ov, due, start, end, period_ns)


@njit(cache=True, nogil=True)
def next_tick(tm: Timing, k: int) -> int:
    """The next tick to run: the overload rule may skip ticks a stall already passed."""
    adv = tm.ov[OV_ADVANCE]
    return k + (adv if adv > 0 else 1)

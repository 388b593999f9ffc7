"""How far the loopback world process runs behind the wall clock, judged every tick.

Why: the world process paces its physics on the wall clock. A world that falls behind
(a starved or paused process) still computes exactly what it would have computed on
time (it reads the DAC by tick stamp), but it sends every pose late by as much, so the
runtime flies on poses older than the rig it stands for: an unmodelled extra latency,
or a camera gap. Past a point the flight says nothing about the controller, and the
rig must say so instead of flying on silently. The real cameras never do this; the
check exists only where the world is simulated (``--world loopback``).

The lag is read live from the world's progress, not from its own report: world tick
``n`` is due at ``t0 + n*period + period/2`` (``hil.rig.world``), and
``lag = wake - due(ticks executed)`` is how far behind the world is *now*, also while it is
stopped and cannot report anything. Judged at every wake of the runtime's loop
(``watch_world``), the cut-off cause ``world-late`` latches when either bound holds
(``[safety]``, measured in docs/safety.md, "World lateness"):

- **a gap**: the lag exceeds ``world_late_max_s`` (20 ms): a pose gap longer than
  the one the loop flies through (a 20 ms gap moved the worst robot's errors by at most
  19 %; 30 ms multiplied the hover error by 2.6, 40 ms by nine);
- **a sustained delay**: the lag stays above ``world_late_sustained_s`` (6 ms) for
  ``world_late_sustained_for_s`` (0.1 s, the controller's response time) without a
  break: a pose delay the latency compensation does not know about (6 ms left the
  hover unchanged, 8 ms multiplied its error by nine, 10 ms cut four of five off).

Statistics for telemetry and summaries (the current lag, its maximum since the rule
was armed, and the maximum over the last ``RECENT_TICKS``) live in the same words.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numba import njit

from hil.core.fields import Layout
from hil.runtime.safety import SafetyConfig

RECENT_TICKS = 1000  # "recent": the newest 0.1 s at 10 kHz (two buckets of this many)

WORLD_WATCH = Layout("WW_", (
    ("max_lag", 1, "ns: cut off when the lag exceeds this (0 = off)"),
    ("sustained", 1, "ns: a lag above this ..."),
    ("sustained_ticks", 1, "... for this many consecutive judged ticks cuts off (0 = off)"),
    ("lag", 1, "ns: the lag at the last judged tick"),
    ("lag_max", 1, "ns: the largest lag since the rule was armed"),
    ("recent_cur", 1, "ns: the largest lag in the current bucket"),
    ("recent_prev", 1, "ns: the largest lag in the previous bucket"),
    ("bucket_end", 1, "tick at which the current bucket ends"),
    ("run", 1, "consecutive judged ticks with the lag above the sustained bound"),
    ("verdict", 1, "0 keeping up, 1 the gap bound, 2 the sustained bound"),
), size=16)
WW_MAX_LAG = WORLD_WATCH.MAX_LAG
WW_SUSTAINED = WORLD_WATCH.SUSTAINED
WW_SUSTAINED_TICKS = WORLD_WATCH.SUSTAINED_TICKS
WW_LAG = WORLD_WATCH.LAG
WW_LAG_MAX = WORLD_WATCH.LAG_MAX
WW_RECENT_CUR = WORLD_WATCH.RECENT_CUR
WW_RECENT_PREV = WORLD_WATCH.RECENT_PREV
WW_BUCKET_END = WORLD_WATCH.BUCKET_END
WW_RUN = WORLD_WATCH.RUN
WW_VERDICT = WORLD_WATCH.VERDICT
WW_N = WORLD_WATCH.size

VERDICT_OK = 0
VERDICT_GAP = 1
VERDICT_SUSTAINED = 2
VERDICT_NAMES = ("keeping up", "gap", "sustained")


class WorldWatch(NamedTuple):
    """The world's progress counter (shared memory) and the judge's words."""

    ticks: np.ndarray  # int64[1]: world ticks executed (a view of hil.rig.world's WC_TICKS)
    state: np.ndarray  # int64[WW_N]


def world_watch_new(ticks: np.ndarray, safety: SafetyConfig, dt: float) -> WorldWatch:
    """The judge of the world whose executed-tick counter is ``ticks`` (int64[1]), with
    the ``[safety]`` bounds."""
    st = np.zeros(WW_N, np.int64)
    st[WW_MAX_LAG] = int(round(safety.world_late_max_s * 1e9))
    st[WW_SUSTAINED] = int(round(safety.world_late_sustained_s * 1e9))
    st[WW_SUSTAINED_TICKS] = int(round(safety.world_late_sustained_for_s / dt))
    return WorldWatch(ticks, st)


def world_watch_off() -> WorldWatch:
    """No world process to judge (lockstep, a real robot): both bounds off, so the
    judge never cuts off, and its figures mean nothing (they are not reported)."""
    return WorldWatch(np.zeros(1, np.int64), np.zeros(WW_N, np.int64))


@njit(cache=True, nogil=True)
def world_watch_rearm(st: np.ndarray) -> None:
    """Judge afresh (a new flight, an operator's re-arm): statistics and verdict cleared."""
    st[WW_LAG] = 0
    st[WW_LAG_MAX] = 0
    st[WW_RECENT_CUR] = 0
    st[WW_RECENT_PREV] = 0
    st[WW_BUCKET_END] = 0
    st[WW_RUN] = 0
    st[WW_VERDICT] = VERDICT_OK


@njit(cache=True, nogil=True)
def watch_world(ww: WorldWatch, t0_ns: int, period_ns: int, k: int, now_ns: int) -> int:
    """The world's lag at ``now_ns`` (tick ``k``'s wake), its statistics and verdict
    updated; returns the verdict (``VERDICT_*``: non-zero means cut off)."""
    st = ww.state
    n = ww.ticks[0]
    due = t0_ns + n * period_ns + period_ns // 2
    lag = now_ns - due
    if lag < 0:
        lag = 0
    st[WW_LAG] = lag
    if lag > st[WW_LAG_MAX]:
        st[WW_LAG_MAX] = lag
    if k >= st[WW_BUCKET_END]:
        # a bucket that ended long ago (an idle stretch, a skip) leaves nothing recent
        st[WW_RECENT_PREV] = st[WW_RECENT_CUR] if k < st[WW_BUCKET_END] + RECENT_TICKS else 0
        st[WW_RECENT_CUR] = 0
        st[WW_BUCKET_END] = k + RECENT_TICKS
    if lag > st[WW_RECENT_CUR]:
        st[WW_RECENT_CUR] = lag
    if lag > st[WW_SUSTAINED]:
        st[WW_RUN] += 1
    else:
        st[WW_RUN] = 0
    if st[WW_VERDICT] == VERDICT_OK:
        if st[WW_MAX_LAG] > 0 and lag > st[WW_MAX_LAG]:
            st[WW_VERDICT] = VERDICT_GAP
        elif st[WW_SUSTAINED_TICKS] > 0 and st[WW_RUN] >= st[WW_SUSTAINED_TICKS]:
            st[WW_VERDICT] = VERDICT_SUSTAINED
    return st[WW_VERDICT]


def lag_summary(st: np.ndarray | None, dt: float) -> dict[str, Any] | None:
    """The judge's figures in ms (None without a simulated world)."""
    if st is None:
        return None
    recent = max(int(st[WW_RECENT_CUR]), int(st[WW_RECENT_PREV]))
    return {"lag_ms": int(st[WW_LAG]) / 1e6, "recent_max_ms": recent / 1e6,
            "max_ms": int(st[WW_LAG_MAX]) / 1e6,
            "verdict": VERDICT_NAMES[int(st[WW_VERDICT])],
            "limits": {"max_lag_ms": int(st[WW_MAX_LAG]) / 1e6,
                       "sustained_ms": int(st[WW_SUSTAINED]) / 1e6,
                       "sustained_for_ms": int(st[WW_SUSTAINED_TICKS]) * dt * 1e3}}

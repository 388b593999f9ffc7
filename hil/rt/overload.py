"""Overrun accounting and the overload policy, evaluated once per tick in compiled code.

Definitions (integer ns, per tick):
- the tick was scheduled at ``scheduled``; its deadline is the next tick's start,
  ``scheduled + period``;
- it *overran* when it ended strictly after that deadline (``end > scheduled + period``);
- with policy ``skip`` an overrunning tick does not make the loop run the late
  ticks back to back: the loop jumps to the first tick boundary at or after ``end``.
  The ticks jumped over are *skipped* (never executed; each is a missed deadline);
- with policy ``count`` the loop only counts and runs the next tick at once (it
  catches up, each late tick then overruns in turn until it has caught up).

Cut-off (latched, the loop must drive outputs safe and stop): after
``max_consecutive`` consecutive overrunning ticks, or when the number of missed
deadlines (overruns + skipped) among the last ``rate_window`` scheduled ticks
exceeds ``rate_limit * rate_window``. 0 disables either rule.

State: one int64 array (``overload_new``), parameters first, then counters, then
the window ring (one 0/1 slot per scheduled tick). Readable from another thread.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Action codes returned by ``overload_update``.
CONTINUE = 0  # on time (or overran under policy "count"): run tick k + 1
SKIP = 1  # overran under policy "skip": run tick k + state[OV_ADVANCE]
CUTOFF = 2  # latched: drive outputs safe and stop the loop

# Policies.
POLICY_COUNT = 0
POLICY_SKIP = 1
POLICIES: dict[str, int] = {"count": POLICY_COUNT, "skip": POLICY_SKIP}

# Cut-off causes (state[OV_CAUSE]).
CAUSE_NONE = 0
CAUSE_CONSECUTIVE = 1
CAUSE_RATE = 2
CAUSE_NAMES: dict[int, str] = {0: "none", 1: "consecutive_overruns", 2: "overrun_rate"}

# Parameters.
OV_POLICY = 0
OV_MAX_CONSEC = 1  # 0 = no consecutive cut-off
OV_WINDOW = 2  # ticks in the rate window (0 = no rate cut-off)
OV_RATE_MAX = 3  # cut off when missed deadlines in the window > this
# Counters.
OV_TICKS = 4  # ticks executed (calls to overload_update)
OV_OVERRUNS = 5  # executed ticks that ended after their deadline
OV_SKIPPED = 6  # ticks never executed because of skip
OV_CONSEC = 7  # current run of consecutive overrunning ticks
OV_MAX_CONSEC_SEEN = 8
OV_ADVANCE = 9  # ticks to advance k by after the last update (1 unless skipping)
OV_WIN_COUNT = 10  # missed deadlines currently in the window
OV_WIN_POS = 11  # next ring slot to overwrite
OV_WIN_FILL = 12  # slots filled so far (<= window)
OV_CAUSE = 13
OV_CUTOFF_TICK = 14  # OV_TICKS value when the cut-off latched (-1 = none)
OV_LAST_LATE_NS = 15  # end - deadline of the last tick (negative = slack)
OV_MAX_LATE_NS = 16  # worst end - deadline seen
OV_MAX_TET_NS = 17  # worst end - start seen
OV_HEADER = 24


def overload_new(
    policy: str = "skip",
    max_consecutive: int = 0,
    rate_window: int = 0,
    rate_limit: float = 0.0,
) -> np.ndarray:
    """Overload state for the loop (allocate before it starts), from config values.

    ``rate_limit`` is a fraction (1e-3 = one missed deadline per thousand ticks);
    the rate cut-off fires when more than ``floor(rate_limit * rate_window)``
    deadlines were missed in the last ``rate_window`` ticks.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown overload policy {policy!r}; one of {sorted(POLICIES)}")
    if max_consecutive < 0 or rate_window < 0 or not 0.0 <= rate_limit <= 1.0:
        raise ValueError("max_consecutive, rate_window >= 0 and 0 <= rate_limit <= 1")
    s = np.zeros(OV_HEADER + rate_window, dtype=np.int64)
    s[OV_POLICY] = POLICIES[policy]
    s[OV_MAX_CONSEC] = max_consecutive
    s[OV_WINDOW] = rate_window
    s[OV_RATE_MAX] = int(np.floor(rate_limit * rate_window + 1e-9))
    overload_reset(s)
    return s


@njit(cache=True, nogil=True)
def overload_reset(s: np.ndarray) -> None:
    """Clear counters, window and the latched cut-off; keep the parameters."""
    for i in range(OV_TICKS, s.shape[0]):
        s[i] = 0
    s[OV_ADVANCE] = 1
    s[OV_CUTOFF_TICK] = -1
    s[OV_MAX_LATE_NS] = np.iinfo(np.int64).min


@njit(cache=True, nogil=True)
def _window_push(s: np.ndarray, missed: int) -> None:
    w = s[OV_WINDOW]
    if w == 0:
        return
    pos = s[OV_WIN_POS]
    old = s[OV_HEADER + pos]
    s[OV_WIN_COUNT] += missed - old
    s[OV_HEADER + pos] = missed
    pos += 1
    if pos == w:
        pos = 0
    s[OV_WIN_POS] = pos
    if s[OV_WIN_FILL] < w:
        s[OV_WIN_FILL] += 1


@njit(cache=True, nogil=True)
def missed_boundaries(scheduled_ns: int, end_ns: int, period_ns: int) -> int:
    """How many ticks a skip jumps over (0 when the tick did not overrun).

    The next tick to run is the first boundary at or after ``end``:
    ``scheduled + advance * period`` with ``advance = ceil((end - scheduled) / period)``;
    the ticks jumped over are ``advance - 1``.
    """
    late = end_ns - scheduled_ns
    if late <= period_ns:
        return 0
    advance = (late + period_ns - 1) // period_ns
    return advance - 1


@njit(cache=True, nogil=True)
def overload_update(
    s: np.ndarray, scheduled_ns: int, start_ns: int, end_ns: int, period_ns: int
) -> int:
    """Account one executed tick and return CONTINUE, SKIP or CUTOFF.

    After the call, the loop's next tick index is ``k + s[OV_ADVANCE]``. Once a
    cut-off has latched every later call returns CUTOFF (``overload_reset`` re-arms).
    """
    if s[OV_CAUSE] != CAUSE_NONE:
        s[OV_ADVANCE] = 1
        return CUTOFF
    s[OV_TICKS] += 1
    tet = end_ns - start_ns
    if tet > s[OV_MAX_TET_NS]:
        s[OV_MAX_TET_NS] = tet
    late = end_ns - (scheduled_ns + period_ns)
    s[OV_LAST_LATE_NS] = late
    if late > s[OV_MAX_LATE_NS]:
        s[OV_MAX_LATE_NS] = late

    action = CONTINUE
    s[OV_ADVANCE] = 1
    if late > 0:
        s[OV_OVERRUNS] += 1
        s[OV_CONSEC] += 1
        if s[OV_CONSEC] > s[OV_MAX_CONSEC_SEEN]:
            s[OV_MAX_CONSEC_SEEN] = s[OV_CONSEC]
        _window_push(s, 1)
        if s[OV_POLICY] == POLICY_SKIP:
            skipped = missed_boundaries(scheduled_ns, end_ns, period_ns)
            if skipped > 0:
                s[OV_SKIPPED] += skipped
                s[OV_ADVANCE] = 1 + skipped
                # each skipped tick is a missed deadline in the window too; beyond
                # a full window the ring is all ones anyway
                n = skipped
                if n > s[OV_WINDOW]:
                    n = s[OV_WINDOW]
                for _ in range(n):
                    _window_push(s, 1)
                action = SKIP
    else:
        s[OV_CONSEC] = 0
        _window_push(s, 0)

    if s[OV_MAX_CONSEC] > 0 and s[OV_CONSEC] >= s[OV_MAX_CONSEC]:
        s[OV_CAUSE] = CAUSE_CONSECUTIVE
    elif s[OV_WINDOW] > 0 and s[OV_WIN_COUNT] > s[OV_RATE_MAX]:
        s[OV_CAUSE] = CAUSE_RATE
    if s[OV_CAUSE] != CAUSE_NONE:
        s[OV_CUTOFF_TICK] = s[OV_TICKS]
        s[OV_ADVANCE] = 1
        return CUTOFF
    return action


def overload_summary(s: np.ndarray) -> dict[str, int | float | str]:
    """Counters as a dict (copy first; safe while the loop runs).

    ``overrun_fraction`` = missed deadlines / scheduled ticks
    = (overruns + skipped) / (ticks + skipped), comparable across both policies.
    """
    c = s[:OV_HEADER].copy()
    ticks, overruns, skipped = int(c[OV_TICKS]), int(c[OV_OVERRUNS]), int(c[OV_SKIPPED])
    scheduled = ticks + skipped
    return {
        "ticks": ticks,
        "overruns": overruns,
        "skipped": skipped,
        "overrun_fraction": (overruns + skipped) / scheduled if scheduled else 0.0,
        "max_consecutive": int(c[OV_MAX_CONSEC_SEEN]),
        "max_late_us": float(c[OV_MAX_LATE_NS]) / 1e3 if ticks else 0.0,
        "max_tet_us": float(c[OV_MAX_TET_NS]) / 1e3,
        "cutoff": CAUSE_NAMES[int(c[OV_CAUSE])],
        "cutoff_tick": int(c[OV_CUTOFF_TICK]),
    }

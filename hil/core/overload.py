"""Overrun accounting and the overload rule, evaluated once per tick in compiled code.

Definitions (integer ns, per tick):
- the tick was scheduled at ``scheduled``; its deadline is the next tick's start,
  ``scheduled + period``;
- it *overran* when it ended strictly after that deadline (``end > scheduled + period``);
  its DAC sample came late, so the DAC held the previous one;
- with policy ``skip`` an overrunning tick does not make the loop run the late
  ticks back to back: the loop jumps to the first tick boundary at or after ``end``.
  The ticks jumped over are *skipped* (never executed; each is a missed deadline);
- with policy ``count`` the loop only counts and runs the next tick at once (it
  catches up, each late tick then overruns in turn until it has caught up).

The cut-off is judged on what a late tick does to the robot, not on a bare rate
(docs/realtime.md derives the defaults):

- **hold**: the time between two DAC writes (one tick's end to the next's). Cut off
  when the DAC held one sample longer than ``max_hold_ns`` (default 4 ms: half a
  wingbeat, under the amplifier's 5 ms watchdog).
- **waveform error**: in period ``b`` the DAC should output sample ``b``; after a
  late tick it still outputs an older one, ``lag`` periods old. Lagging a sinusoid of
  ``N`` ticks per cycle by ``lag`` ticks for one tick moves its fundamental by about
  ``w*dt * lag / window`` of its amplitude over a window (``w*dt = 2 pi / N``, the
  phase step per tick), so the window's lag sum gives the drive's waveform error.
  Cut off when it exceeds ``error_max`` (default 10 % over 0.1 s, the controller's
  response time). A run of ``g`` missed deadlines lags ``1 + 2 + ... + g``.
- **count** (xPC Target's "overloads allowed before halting"): cut off after
  ``max_count`` overruns since the rule was armed; 0 = unlimited.

Late ticks are always counted and reported, whether or not any rule is on.

State: one int64 array (``overload_new``), parameters first, then counters, then
the window ring (one weight per scheduled tick). Readable from another thread.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hil.core.config import RigConfig
from hil.core.fields import Layout

# Action codes returned by ``overload_update``.
CONTINUE = 0  # on time (or overran under policy "count"): run tick k + 1
SKIP = 1  # overran under policy "skip": run tick k + state[OV_ADVANCE]
CUTOFF = 2  # latched: drive outputs safe and stop the loop

# Policies.
POLICY_COUNT = 0
POLICY_SKIP = 1
POLICIES: dict[str, int] = {"count": POLICY_COUNT, "skip": POLICY_SKIP}

# Cut-off causes (state[OV_CAUSE]).
LIMIT_NONE = 0
LIMIT_HOLD = 1
LIMIT_WAVEFORM = 2
LIMIT_COUNT = 3
LIMIT_NAMES: dict[int, str] = {0: "none", 1: "max_hold", 2: "waveform_error",
                               3: "overrun_count"}

# Parameters.
OVERLOAD_WORDS = Layout("OV_", (
    ("policy", 1),
    ("max_hold", 1, "ns: cut off when the DAC held one sample longer (0 = off)"),
    ("window", 1, "periods in the waveform-error window (0 = off)"),
    ("sum_max", 1, "cut off when the window's lag sum is larger"),
    ("max_count", 1, "cut off after this many overruns since armed (0 = off)"),
    ("phase_nrad", 1, "w*dt in nano-radians (reporting the error in fractions)"),
    # Counters (since the state was made).
    ("ticks", 1, "ticks executed (calls to overload_update)"),
    ("overruns", 1, "executed ticks that ended after their deadline"),
    ("skipped", 1, "ticks never executed because of skip"),
    ("consec", 1, "current run of consecutive overrunning executed ticks"),
    ("max_consec_seen", 1),
    ("advance", 1, "ticks to advance k by after the last update (1 unless skipping)"),
    ("lag", 1, "the DAC's lag (periods) at the last accounted period"),
    ("max_lag_seen", 1),
    ("win_sum", 1, "lag sum currently in the window"),
    ("max_win_sum_seen", 1),
    ("win_pos", 1, "next ring slot to overwrite"),
    ("win_fill", 1, "slots filled so far (<= window)"),
    ("armed_overruns", 1, "overruns since the rule was (re-)armed"),
    ("cause", 1),
    ("cutoff_tick", 1, "OV_TICKS value when the cut-off latched (-1 = none)"),
    ("last_late_ns", 1, "end - deadline of the last tick (negative = slack)"),
    ("max_late_ns", 1, "worst end - deadline seen"),
    ("max_tet_ns", 1, "worst end - start seen"),
    ("rearms", 1, "times the rule was re-armed (a new flight, idle, re-arm)"),
    ("prev_end", 1, "end of the previous executed tick (its DAC write), 0 = none yet"),
    ("hold_ns", 1, "the last gap between two DAC writes"),
    ("max_hold_seen", 1),
    ("last_period", 1, "absolute index of the last executed tick's period"),
    ("next_period", 1, "first absolute period whose lag is not yet in the window"),
    ("bridge_end", 1, "the last DAC write before a re-arm: the hold across the re-arm is "
                      "reported (never judged), 0 = none"),
), size=32)
OV_POLICY = OVERLOAD_WORDS.POLICY
OV_MAX_HOLD = OVERLOAD_WORDS.MAX_HOLD
OV_WINDOW = OVERLOAD_WORDS.WINDOW
OV_SUM_MAX = OVERLOAD_WORDS.SUM_MAX
OV_MAX_COUNT = OVERLOAD_WORDS.MAX_COUNT
OV_PHASE_NRAD = OVERLOAD_WORDS.PHASE_NRAD
OV_TICKS = OVERLOAD_WORDS.TICKS
OV_OVERRUNS = OVERLOAD_WORDS.OVERRUNS
OV_SKIPPED = OVERLOAD_WORDS.SKIPPED
OV_CONSEC = OVERLOAD_WORDS.CONSEC
OV_MAX_CONSEC_SEEN = OVERLOAD_WORDS.MAX_CONSEC_SEEN
OV_ADVANCE = OVERLOAD_WORDS.ADVANCE
OV_LAG = OVERLOAD_WORDS.LAG
OV_MAX_LAG_SEEN = OVERLOAD_WORDS.MAX_LAG_SEEN
OV_WIN_SUM = OVERLOAD_WORDS.WIN_SUM
OV_MAX_WIN_SUM_SEEN = OVERLOAD_WORDS.MAX_WIN_SUM_SEEN
OV_WIN_POS = OVERLOAD_WORDS.WIN_POS
OV_WIN_FILL = OVERLOAD_WORDS.WIN_FILL
OV_ARMED_OVERRUNS = OVERLOAD_WORDS.ARMED_OVERRUNS
OV_CAUSE = OVERLOAD_WORDS.CAUSE
OV_CUTOFF_TICK = OVERLOAD_WORDS.CUTOFF_TICK
OV_LAST_LATE_NS = OVERLOAD_WORDS.LAST_LATE_NS
OV_MAX_LATE_NS = OVERLOAD_WORDS.MAX_LATE_NS
OV_MAX_TET_NS = OVERLOAD_WORDS.MAX_TET_NS
OV_REARMS = OVERLOAD_WORDS.REARMS
OV_PREV_END = OVERLOAD_WORDS.PREV_END
OV_HOLD_NS = OVERLOAD_WORDS.HOLD_NS
OV_MAX_HOLD_SEEN = OVERLOAD_WORDS.MAX_HOLD_SEEN
OV_LAST_PERIOD = OVERLOAD_WORDS.LAST_PERIOD
OV_NEXT_PERIOD = OVERLOAD_WORDS.NEXT_PERIOD
OV_BRIDGE_END = OVERLOAD_WORDS.BRIDGE_END
OV_HEADER = OVERLOAD_WORDS.size

MAX_WINDOW = 10_000_000  # ticks (1000 s at 10 kHz): the ring is sized from it


def waveform_phase_step(flap_freq_hz: float, dt: float) -> float:
    """``w*dt`` of the drive waveform: 2 pi over the whole ticks per wingbeat."""
    if not (flap_freq_hz > 0 and dt > 0):
        raise ValueError("flap frequency and dt must be > 0")
    n = max(1, int(round(1.0 / (flap_freq_hz * dt))))
    return 2.0 * math.pi / n


def overload_new(
    policy: str = "skip",
    max_hold_ns: int = 0,
    window: int = 0,
    error_max: float = 0.0,
    phase_step: float = 2.0 * math.pi / 83,
    max_count: int = 0,
) -> np.ndarray:
    """Overload state for the loop (allocate before it starts).

    ``error_max`` is the waveform error allowed over ``window`` ticks, as a fraction
    of the stroke amplitude; ``phase_step`` is the drive's ``w*dt`` (rad per tick).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown overload policy {policy!r}; one of {sorted(POLICIES)}")
    if max_hold_ns < 0 or max_count < 0:
        raise ValueError("max_hold_ns and max_count must be >= 0")
    if not 0 <= window <= MAX_WINDOW:
        raise ValueError(f"the overload window must be 0..{MAX_WINDOW} ticks, got {window}")
    if not (math.isfinite(error_max) and 0.0 <= error_max <= 1.0):
        raise ValueError(f"error_max must be in [0, 1], got {error_max}")
    if not (math.isfinite(phase_step) and 0.0 < phase_step <= math.pi):
        raise ValueError(f"phase_step must be in (0, pi], got {phase_step}")
    s = np.zeros(OV_HEADER + window, dtype=np.int64)
    s[OV_POLICY] = POLICIES[policy]
    s[OV_MAX_HOLD] = max_hold_ns
    s[OV_WINDOW] = window if error_max > 0 else 0
    s[OV_SUM_MAX] = int(math.floor(error_max * window / phase_step + 1e-9))
    s[OV_MAX_COUNT] = max_count
    s[OV_PHASE_NRAD] = int(round(phase_step * 1e9))
    overload_reset(s)
    return s


def overload_from_config(cfg: RigConfig, pause_tolerance_s: float = 0.0) -> np.ndarray:
    """The overload state from ``[executive]`` and the drive's wingbeat (``[drive]``).

    ``pause_tolerance_s`` > 0 is a backend whose device keeps the waveform going when
    the host stops writing (``DacDriver.host_pause_tolerance_s``: the CAN board, NI
    write-ahead): a hold is judged against that instead of the half-wingbeat limit, and
    late ticks shift no waveform (the device makes it), so the waveform-error limit is
    off. A sample-per-tick DAC (0) keeps both limits as configured."""
    e = cfg["executive"]
    dt = float(cfg["sim"]["dt_s"])
    device_waveform = pause_tolerance_s > 0
    hold_s = pause_tolerance_s if device_waveform else float(e["overload_max_hold_s"])
    return overload_new(
        e["overload_policy"],
        max_hold_ns=int(round(hold_s * 1e9)),
        window=int(round(float(e["overload_window_s"]) / dt)),
        error_max=0.0 if device_waveform else float(e["overload_waveform_error"]),
        phase_step=waveform_phase_step(float(cfg["drive"]["flap_freq_hz"]), dt),
        max_count=int(e["overload_max_count"]),
    )


@njit(cache=True, nogil=True)
def overload_reset(s: np.ndarray) -> None:
    """Clear counters, window and the latched cut-off; keep the parameters."""
    for i in range(OV_TICKS, s.shape[0]):
        s[i] = 0
    s[OV_ADVANCE] = 1
    s[OV_CUTOFF_TICK] = -1
    s[OV_MAX_LATE_NS] = np.iinfo(np.int64).min


@njit(cache=True, nogil=True)
def overload_rearm(s: np.ndarray) -> None:
    """Judge afresh from now (a new flight, a re-arm, ticks with nothing driven):
    clear the window, the latch and the worst hold/lag/error (reported per armed
    stretch); keep the counts of overruns and skipped ticks. The hold that spans the
    re-arm (the DAC held what was written before it) is reported in the new stretch's
    worst hold but not judged: a flight that starts after a stall shows it."""
    if s[OV_PREV_END] != 0:
        s[OV_BRIDGE_END] = s[OV_PREV_END]
    for i in range(OV_HEADER, s.shape[0]):
        s[i] = 0
    s[OV_WIN_SUM] = 0
    s[OV_WIN_POS] = 0
    s[OV_WIN_FILL] = 0
    s[OV_LAG] = 0
    s[OV_PREV_END] = 0
    s[OV_MAX_HOLD_SEEN] = 0  # the worst figures are reported per armed stretch
    s[OV_MAX_LAG_SEEN] = 0
    s[OV_MAX_WIN_SUM_SEEN] = 0
    s[OV_CONSEC] = 0
    s[OV_ARMED_OVERRUNS] = 0
    s[OV_CAUSE] = LIMIT_NONE
    s[OV_CUTOFF_TICK] = -1
    s[OV_ADVANCE] = 1
    s[OV_REARMS] += 1


@njit(cache=True, nogil=True)
def overload_start(s: np.ndarray, t0_ns: int, period_ns: int) -> None:
    """The DAC's hold is judged from ``t0_ns`` on, the first tick included: the world
    (and a real amplifier's watchdog) counts from t0 while the DAC holds the sample
    written before it, so a first tick that ends late held it from t0. The lag
    accounting starts as it would at the first tick (the period before t0's as the
    previous sample's), so on-time flights account exactly as before."""
    s[OV_PREV_END] = t0_ns
    s[OV_LAST_PERIOD] = t0_ns // period_ns - 1
    s[OV_NEXT_PERIOD] = t0_ns // period_ns


@njit(cache=True, nogil=True)
def _window_push(s: np.ndarray, weight: int) -> None:
    w = s[OV_WINDOW]
    if w == 0:
        return
    pos = s[OV_WIN_POS]
    old = s[OV_HEADER + pos]
    s[OV_WIN_SUM] += weight - old
    s[OV_HEADER + pos] = weight
    pos += 1
    if pos == w:
        pos = 0
    s[OV_WIN_POS] = pos
    if s[OV_WIN_FILL] < w:
        s[OV_WIN_FILL] += 1
    if s[OV_WIN_SUM] > s[OV_MAX_WIN_SUM_SEEN]:
        s[OV_MAX_WIN_SUM_SEEN] = s[OV_WIN_SUM]


@njit(cache=True, nogil=True)
def _account_lag(s: np.ndarray, scheduled_ns: int, end_ns: int, period_ns: int) -> None:
    """Push the DAC's lag for every period whose midpoint passed before this tick's write.

    Period ``b`` (absolute index ``scheduled // period``) should output sample ``b``;
    what it outputs is judged at its midpoint, where the loopback world samples the
    DAC. Until this tick's write at ``end`` the DAC holds the previous executed tick's
    sample, so every midpoint before ``end`` not yet accounted lags ``b - previous``
    periods. An on-time tick (written before its own midpoint) adds lag 0 for the
    period before it; a skipped stretch is charged to the tick that ends it.
    """
    this = scheduled_ns // period_ns
    d = end_ns - scheduled_ns - period_ns // 2
    first = this + ((d + period_ns - 1) // period_ns if d > 0 else 0)  # midpoint >= end
    started = s[OV_PREV_END] != 0
    prev = s[OV_LAST_PERIOD] if started else this - 1
    b = s[OV_NEXT_PERIOD] if started else this
    w = s[OV_WINDOW]
    if w > 0 and first - b > w:
        b = first - w  # beyond a full window only the newest periods can still be in it
    lag = s[OV_LAG]
    while b < first:
        lag = b - prev
        _window_push(s, lag)
        if lag > s[OV_MAX_LAG_SEEN]:
            s[OV_MAX_LAG_SEEN] = lag
        b += 1
    s[OV_NEXT_PERIOD] = b
    s[OV_LAST_PERIOD] = this
    s[OV_LAG] = lag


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
    cut-off has latched every later call returns CUTOFF (``overload_rearm`` re-arms).
    """
    if s[OV_CAUSE] != LIMIT_NONE:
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

    if s[OV_PREV_END] != 0:
        hold = end_ns - s[OV_PREV_END]
        s[OV_HOLD_NS] = hold
        if hold > s[OV_MAX_HOLD_SEEN]:
            s[OV_MAX_HOLD_SEEN] = hold
    else:
        s[OV_HOLD_NS] = period_ns
        if s[OV_BRIDGE_END] != 0:  # across a re-arm: reported, not judged
            bridge = end_ns - s[OV_BRIDGE_END]
            if bridge > s[OV_MAX_HOLD_SEEN]:
                s[OV_MAX_HOLD_SEEN] = bridge
    s[OV_BRIDGE_END] = 0
    _account_lag(s, scheduled_ns, end_ns, period_ns)
    s[OV_PREV_END] = end_ns

    action = CONTINUE
    s[OV_ADVANCE] = 1
    if late > 0:
        s[OV_OVERRUNS] += 1
        s[OV_ARMED_OVERRUNS] += 1
        s[OV_CONSEC] += 1
        if s[OV_CONSEC] > s[OV_MAX_CONSEC_SEEN]:
            s[OV_MAX_CONSEC_SEEN] = s[OV_CONSEC]
        if s[OV_POLICY] == POLICY_SKIP:
            skipped = missed_boundaries(scheduled_ns, end_ns, period_ns)
            if skipped > 0:
                s[OV_SKIPPED] += skipped
                s[OV_ADVANCE] = 1 + skipped
                action = SKIP
    else:
        s[OV_CONSEC] = 0

    if s[OV_MAX_HOLD] > 0 and s[OV_HOLD_NS] > s[OV_MAX_HOLD]:
        s[OV_CAUSE] = LIMIT_HOLD
    elif s[OV_WINDOW] > 0 and s[OV_WIN_SUM] > s[OV_SUM_MAX]:
        s[OV_CAUSE] = LIMIT_WAVEFORM
    elif s[OV_MAX_COUNT] > 0 and s[OV_ARMED_OVERRUNS] >= s[OV_MAX_COUNT]:
        s[OV_CAUSE] = LIMIT_COUNT
    if s[OV_CAUSE] != LIMIT_NONE:
        s[OV_CUTOFF_TICK] = s[OV_TICKS]
        s[OV_ADVANCE] = 1
        return CUTOFF
    return action


def waveform_error(s: np.ndarray, weight_sum: int | None = None) -> float:
    """The window's waveform error (fraction of the stroke amplitude) for a weight sum
    (default: the window now)."""
    w = int(s[OV_WINDOW])
    if w == 0:
        return 0.0
    total = int(s[OV_WIN_SUM]) if weight_sum is None else int(weight_sum)
    return float(s[OV_PHASE_NRAD]) * 1e-9 * total / w


def overload_summary(s: np.ndarray, period_ns: int = 100_000) -> dict[str, int | float | str]:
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
        "max_lag_ticks": int(c[OV_MAX_LAG_SEEN]),
        "max_hold_ms": int(c[OV_MAX_HOLD_SEEN]) / 1e6,
        "max_waveform_error": waveform_error(c, int(c[OV_MAX_WIN_SUM_SEEN])),
        "max_late_us": float(c[OV_MAX_LATE_NS]) / 1e3 if ticks else 0.0,
        "max_tet_us": float(c[OV_MAX_TET_NS]) / 1e3,
        "cutoff": LIMIT_NAMES[int(c[OV_CAUSE])],
        "cutoff_tick": int(c[OV_CUTOFF_TICK]),
        "rearms": int(c[OV_REARMS]),
        "limits": {
            "max_hold_ms": int(c[OV_MAX_HOLD]) / 1e6 if c[OV_MAX_HOLD] else None,
            "waveform_error": (waveform_error(c, int(c[OV_SUM_MAX])) if c[OV_WINDOW] else None),
            "window_ms": int(c[OV_WINDOW]) * period_ns / 1e6,
            "max_count": int(c[OV_MAX_COUNT]) or None,
        },
    }

"""Pacing benchmark core: wake latency, TET and overruns of a compiled 10 kHz dummy loop
for each strategy (spin, hybrid, sleep) with and without SCHED_FIFO, next to cyclictest
measured in the same run at the same interval.

Why it lives in ``hil.core``, next to the pacing it measures: ``hil-bench`` (an
installed entry point) reports these numbers under ``pacing``, the rig's pre-flight
check runs it (``run_paced``), and ``benchmarks/`` is not an installed package;
``benchmarks/bench_pacing.py`` is a thin command-line wrapper around this module.

Method (what ``hil-bench`` reports under ``pacing``):
- tick k is scheduled at ``t0 + k*period`` (integer ns, CLOCK_MONOTONIC);
- wake latency = (clock read right after the wait returns) - scheduled;
- TET (task execution time) = end of the tick's work - wake; the dummy work is a
  busy wait of ``work_us`` (a stand-in for the kernel's compiled tick);
- overrun = the tick ended after the next tick's scheduled start; policy ``skip``
  jumps to the next boundary; ``overrun_fraction`` = (overruns + skipped ticks) /
  scheduled ticks;
- cyclictest runs one SCHED_OTHER or SCHED_FIFO thread (priority as ours, -m) with
  the same interval; it measures what our ``sleep`` strategy does;
- our loop runs with mlockall, GC frozen and timer slack 1 ns (cyclictest leaves
  a SCHED_OTHER thread at the default 50 µs slack, which dominates its non-FIFO
  numbers; under FIFO there is no slack on either side).

Every FIFO run is bounded (a few seconds at most), so a spinning FIFO thread never
outlives it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba import njit

from hil.core import histogram as H
from hil.core import overload as O
from hil.core.clock import monotonic_ns
from hil.core.cyclictest import late_fraction, run_cyclictest
from hil.core.pacing import STRATEGIES, spin_until, tick_start_ns, wait_until
from hil.core.sched import RealtimeSetup

PERIOD_NS = 100_000  # 10 kHz
FIFO_PRIORITY = 80
SPIN_FIFO_MIN_S = 2.1  # > 2 x sched_rt_period (1 s): the throttle is always inside
MAX_RUN_S = 5.0  # no single (possibly spinning, possibly FIFO) run is longer than this


@njit(cache=True, nogil=True)
def run_paced(
    n_ticks: int,
    period_ns: int,
    strategy: int,
    margin_ns: int,
    work_ns: int,
    hist_wake: np.ndarray,
    hist_tet: np.ndarray,
    overload_state: np.ndarray,
) -> tuple[int, int, int]:
    """Pace ``n_ticks`` scheduled ticks; returns (ticks executed, final k, last action).

    Stops early on CUTOFF. Time-bounded: ``k`` advances by at least one per tick and
    skips over stalls, so it ends about ``n_ticks * period`` after it starts.
    """
    t0 = monotonic_ns() + 10 * period_ns
    k = 0
    executed = 0
    action = O.CONTINUE
    while k < n_ticks:
        scheduled = tick_start_ns(t0, k, period_ns)
        start = wait_until(scheduled, strategy, margin_ns)
        spin_until(start + work_ns)  # the tick's "work"
        end = monotonic_ns()
        H.hist_record(hist_wake, start - scheduled)
        H.hist_record(hist_tet, end - start)
        action = O.overload_update(overload_state, scheduled, start, end, period_ns)
        executed += 1
        if action == O.CUTOFF:
            break
        k += overload_state[O.OV_ADVANCE]
    return executed, k, action


def warm_up() -> dict[str, Any]:
    """Compile or load ``run_paced`` from the cache; report time and cache hits."""
    t = time.perf_counter()
    run_paced(3, PERIOD_NS, STRATEGIES["sleep"], 0, 0, H.hist_new(), H.hist_new(),
              O.overload_new("skip"))
    st = run_paced.stats
    return {
        "warmup_s": round(time.perf_counter() - t, 3),
        "cache_hits": int(sum(st.cache_hits.values())),
        "cache_misses": int(sum(st.cache_misses.values())),
    }


def run_one(strategy: str, fifo: bool, n_ticks: int, margin_ns: int, work_ns: int,
            cpu: int | None) -> dict[str, Any]:
    """One bounded paced run in the calling thread, its settings undone afterwards.

    ``n_ticks`` is capped at ``MAX_RUN_S`` worth of ticks so that no call can leave a
    spinning SCHED_FIFO thread running longer than that.
    """
    n_ticks = min(int(n_ticks), int(MAX_RUN_S * 1e9 / PERIOD_NS))
    wake, tet = H.hist_new(), H.hist_new()
    ov = O.overload_new("skip")
    setup = RealtimeSetup(
        cpus=[cpu] if cpu is not None else None,
        fifo_priority=FIFO_PRIORITY if fifo else None,
        lock_memory=True, freeze_gc=True, timer_slack_ns=1,
        strategy=strategy, margin_ns=margin_ns, period_ns=PERIOD_NS,
    )
    try:
        applied = setup.apply()
        wall = time.perf_counter()
        run_paced(n_ticks, PERIOD_NS, STRATEGIES[strategy], margin_ns, work_ns, wake, tet, ov)
        wall = time.perf_counter() - wall
    finally:
        setup.restore()
    ovs = O.overload_summary(ov)
    w, t = H.summary(wake), H.summary(tet)
    return {
        "strategy": strategy,
        "fifo": fifo,
        "fifo_applied": bool(applied.get("fifo", {}).get("applied", False)),
        "wake_us": {key: w[key] for key in ("p50", "p99", "p999", "max", "count")},
        "tet_us": {key: t[key] for key in ("p50", "p99", "p999", "max")},
        "overrun_fraction": ovs["overrun_fraction"],
        "ticks": ovs["ticks"],
        "overruns": ovs["overruns"],
        "skipped": ovs["skipped"],
        "wall_s": round(wall, 3),
        "warnings": applied["warnings"],
    }


def run_pacing_bench(
    quick: bool = True,
    margin_us: float = 40.0,
    work_us: float = 10.0,
    cpu: int | None = None,
    seconds: float | None = None,
    *,
    strategies: Sequence[str] = ("spin", "hybrid", "sleep"),
    fifo_modes: Sequence[bool] = (False, True),
    with_cyclictest: bool = True,
    spin_fifo_min_s: float = SPIN_FIFO_MIN_S,
    install_cyclictest: bool | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every strategy x FIFO off/on plus cyclictest; the ``pacing`` part of hil-bench.

    Returns ``{"pacing": [...], "pacing_settings": {...}, "jit": {...}}`` with the
    issue's keys per entry (``strategy``, ``fifo``, ``wake_us``, ``overrun_fraction``,
    ``cyclictest_us`` or None) plus TET and raw counters. The keyword-only arguments
    exist so tests can run a tiny subset; the defaults are the benchmark.
    ``install_cyclictest`` (default: not ``quick``) lets cyclictest be apt-installed.
    """
    say = progress or (lambda _m: None)
    per_run_s = min(seconds if seconds is not None else (1.0 if quick else 4.0), MAX_RUN_S)
    n_ticks = max(1, int(per_run_s * 1e9 / PERIOD_NS))
    margin_ns, work_ns = int(margin_us * 1000), int(work_us * 1000)
    install = (not quick) if install_cyclictest is None else install_cyclictest
    jit = warm_up()
    rows: list[dict[str, Any]] = []
    ct_notes: dict[str, Any] = {}
    for fifo in fifo_modes:
        ct_us: dict[str, Any] | None = None
        if with_cyclictest:
            say(f"pacing: cyclictest {per_run_s:g} s, {'FIFO' if fifo else 'SCHED_OTHER'} ...")
            ct, reason = run_cyclictest(
                per_run_s, interval_us=PERIOD_NS // 1000,
                fifo_priority=FIFO_PRIORITY if fifo else None, cpu=cpu, install=install,
            )
            ct_us = None if ct is None else {k: ct[k] for k in ("p50", "p99", "p999", "max")}
            if ct is not None:  # what a loop with period - work of slack would miss
                ct_us["late_fraction"] = late_fraction(ct, (PERIOD_NS - work_ns) / 1e3)
            ct_notes["fifo" if fifo else "other"] = (
                {"count": ct["count"], "overflows": ct["overflows"], "command": ct["command"]}
                if ct else {"unavailable": reason}
            )
        else:
            ct_notes["fifo" if fifo else "other"] = {"unavailable": "not run (with_cyclictest)"}
        for strategy in strategies:
            n = n_ticks
            if fifo and strategy == "spin":
                # a run shorter than two RT periods can fall between two throttle
                # windows and hide the stall; make sure one full period is inside
                n = max(n_ticks, int(spin_fifo_min_s * 1e9 / PERIOD_NS))
            say(f"pacing: {strategy}, {'FIFO' if fifo else 'SCHED_OTHER'}, "
                f"{n * PERIOD_NS / 1e9:g} s ...")
            row = run_one(strategy, fifo, n, margin_ns, work_ns, cpu)
            row["cyclictest_us"] = ct_us
            rows.append(row)
    return {
        "pacing": rows,
        "pacing_settings": {
            "period_us": PERIOD_NS / 1000, "seconds_per_run": per_run_s,
            "margin_us": margin_us, "work_us": work_us, "fifo_priority": FIFO_PRIORITY,
            "cpu": cpu, "overload_policy": "skip", "mlockall": True, "gc_frozen": True,
            "timer_slack_ns": 1, "spin_fifo_min_s": spin_fifo_min_s,
            "cyclictest": ct_notes,
        },
        "jit": jit,
    }


def format_table(result: dict[str, Any]) -> str:
    """Human-readable table of ``run_pacing_bench``'s result."""
    def f(d: dict[str, Any] | None, key: str) -> str:
        return "-" if not d or d.get(key) is None else f"{d[key]:.1f}"

    head = (f"{'strategy':8} {'fifo':5} | {'wake p50':>8} {'p99':>7} {'p99.9':>7} {'max':>8}"
            f" | {'TET p99':>7} {'max':>8} | {'overrun':>8} | {'cyclictest p50':>14}"
            f" {'p99':>6} {'p99.9':>6} {'max':>8}  (µs)")
    lines = [head, "-" * len(head)]
    for r in result["pacing"]:
        w, t, c = r["wake_us"], r["tet_us"], r["cyclictest_us"]
        lines.append(
            f"{r['strategy']:8} {('yes' if r['fifo_applied'] else 'no'):5} | {f(w, 'p50'):>8}"
            f" {f(w, 'p99'):>7} {f(w, 'p999'):>7} {f(w, 'max'):>8} | {f(t, 'p99'):>7}"
            f" {f(t, 'max'):>8} | {r['overrun_fraction']:8.1e} | {f(c, 'p50'):>14}"
            f" {f(c, 'p99'):>6} {f(c, 'p999'):>6} {f(c, 'max'):>8}"
        )
    return "\n".join(lines)

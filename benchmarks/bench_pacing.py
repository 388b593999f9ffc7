"""Pacing benchmark: wake latency, TET and overruns of a compiled 10 kHz dummy loop for
each strategy (spin, hybrid, sleep) with and without SCHED_FIFO, next to cyclictest
measured in the same run at the same interval.

Method (also what ``hil-bench`` reports under ``pacing``):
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

Run: ``python benchmarks/bench_pacing.py [--quick] [--json PATH]``. Every FIFO run is
bounded (a few seconds at most), so a spinning FIFO thread never outlives it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from hil.rt import histogram as H
from hil.rt import overload as O
from hil.rt.clock import monotonic_ns
from hil.rt.cyclictest import run_cyclictest
from hil.rt.pacing import STRATEGIES, spin_until, tick_start_ns, wait_until
from hil.rt.sched import RealtimeSetup

PERIOD_NS = 100_000  # 10 kHz
FIFO_PRIORITY = 80
SPIN_FIFO_MIN_S = 2.1  # > 2 x sched_rt_period (1 s): the throttle is always inside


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


def _one(strategy: str, fifo: bool, n_ticks: int, margin_ns: int, work_ns: int,
         cpu: int | None) -> dict[str, Any]:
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
        executed, k_end, _ = run_paced(n_ticks, PERIOD_NS, STRATEGIES[strategy], margin_ns,
                                       work_ns, wake, tet, ov)
        wall = time.perf_counter() - wall
    finally:
        setup.restore()
    ovs = O.overload_summary(ov)
    w, t = H.summary(wake), H.summary(tet)
    return {
        "strategy": strategy,
        "fifo": fifo,
        "fifo_applied": bool(applied.get("fifo", {}).get("applied", False)),
        "wake_us": {key: w[key] for key in ("p50", "p99", "p999", "max")},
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
) -> dict[str, Any]:
    """Every strategy x FIFO off/on plus cyclictest; the ``pacing`` part of hil-bench.

    Returns ``{"pacing": [...], "pacing_settings": {...}, "jit": {...}}`` with the
    issue's keys per entry (``strategy``, ``fifo``, ``wake_us``, ``overrun_fraction``,
    ``cyclictest_us`` or None) plus TET and raw counters.
    """
    per_run_s = seconds if seconds is not None else (1.0 if quick else 4.0)
    n_ticks = int(per_run_s * 1e9 / PERIOD_NS)
    margin_ns, work_ns = int(margin_us * 1000), int(work_us * 1000)
    jit = warm_up()
    rows: list[dict[str, Any]] = []
    ct_notes: dict[str, Any] = {}
    for fifo in (False, True):
        ct, reason = run_cyclictest(
            per_run_s, interval_us=PERIOD_NS // 1000,
            fifo_priority=FIFO_PRIORITY if fifo else None, cpu=cpu, install=not quick,
        )
        ct_us = None if ct is None else {k: ct[k] for k in ("p50", "p99", "p999", "max")}
        ct_notes["fifo" if fifo else "other"] = (
            {"count": ct["count"], "overflows": ct["overflows"], "command": ct["command"]}
            if ct else {"unavailable": reason}
        )
        for strategy in ("spin", "hybrid", "sleep"):
            n = n_ticks
            if fifo and strategy == "spin":
                # a run shorter than two RT periods can fall between two throttle
                # windows and hide the stall; make sure one full period is inside
                n = max(n_ticks, int(SPIN_FIFO_MIN_S * 1e9 / PERIOD_NS))
            row = _one(strategy, fifo, n, margin_ns, work_ns, cpu)
            row["cyclictest_us"] = ct_us
            rows.append(row)
    return {
        "pacing": rows,
        "pacing_settings": {
            "period_us": PERIOD_NS / 1000, "seconds_per_run": per_run_s,
            "margin_us": margin_us, "work_us": work_us, "fifo_priority": FIFO_PRIORITY,
            "cpu": cpu, "overload_policy": "skip", "mlockall": True, "gc_frozen": True,
            "timer_slack_ns": 1, "spin_fifo_min_s": SPIN_FIFO_MIN_S,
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 s per run (well under 60 s)")
    ap.add_argument("--json", type=Path, help="write the result as JSON here")
    ap.add_argument("--margin-us", type=float, default=40.0, help="hybrid spin margin")
    ap.add_argument("--work-us", type=float, default=10.0, help="dummy work per tick")
    ap.add_argument("--cpu", type=int, default=None, help="pin loop and cyclictest here")
    ap.add_argument("--seconds", type=float, default=None, help="per run (max 5)")
    a = ap.parse_args(argv)
    seconds = None if a.seconds is None else min(a.seconds, 5.0)
    res = run_pacing_bench(a.quick, a.margin_us, a.work_us, a.cpu, seconds)
    print(format_table(res))
    print(f"JIT warm-up {res['jit']['warmup_s']} s (cache hits {res['jit']['cache_hits']},"
          f" misses {res['jit']['cache_misses']})")
    for r in res["pacing"]:
        for w in r["warnings"]:
            print(f"warning [{r['strategy']}, fifo={r['fifo']}]: {w}", file=sys.stderr)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

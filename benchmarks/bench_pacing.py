"""Pacing benchmark: wake latency, TET and overruns of a compiled 10 kHz dummy loop for
each strategy (spin, hybrid, sleep) with and without SCHED_FIFO, next to cyclictest
measured in the same run at the same interval.

A thin command-line wrapper: the measurement (and its method, in the docstring) lives
in ``hil.core.pacing_bench`` so the installed ``hil-bench`` can use it too.

Run: ``python benchmarks/bench_pacing.py [--quick] [--json PATH]``. Every FIFO run is
bounded (a few seconds at most), so a spinning FIFO thread never outlives it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.core.pacing_bench import (  # noqa: F401 - re-exported for existing callers
    FIFO_PRIORITY,
    PERIOD_NS,
    SPIN_FIFO_MIN_S,
    format_table,
    run_one,
    run_paced,
    run_pacing_bench,
    warm_up,
)


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run every strategy x FIFO plus cyclictest, print, save."""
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

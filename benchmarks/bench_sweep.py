"""hil-sweep's local engine: parallel efficiency and per-run overhead, side by side.

One run, three measurements of the same lockstep hover flights (robots 1..N):

- the flight itself: the lockstep real-time factor each run reports (its compiled
  loop alone; the median over the 1-worker runs), so the ideal rate of one worker is
  RTF / flight duration flights per second;
- the local engine on 1 worker (in this process: planning, arrays, the result row
  written and fsync'd per run: the per-run overhead is what it loses against ideal);
- the local engine on 2 workers (forked processes).

Prints a table and writes JSON. Targets (issue #17): efficiency on 2 workers >= 0.8
and 1-worker rate >= 0.8 x ideal. On a shared 2-vCPU VM the second worker competes
with everything else on the machine, so read the ratios, not the seconds.

    python benchmarks/bench_sweep.py [--runs 40] [--duration 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

SPEC = """
[sweep]
name = "bench"
flights = ["hover"]
duration_s = {dur}
[zip]
"sim.robot_seed" = {{ from = 1, to = {n} }}
"sim.seed" = {{ from = 1, to = {n} }}
"""


def _engine(runs, workers: int, out: Path) -> tuple[float, list[float]]:
    """(wall seconds, each run's own lockstep RTF)."""
    from hil.tools.sweep import engines
    from hil.tools.sweep.results import open_store

    with open_store(out, resume=False) as store:
        t0 = time.perf_counter()
        engines.run_local(runs, workers, store.append)
        wall = time.perf_counter() - t0
        return wall, [r["rtf"] for r in store.rows.values() if r.get("rtf")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    n = max(4, min(a.runs, 2000))
    dur = max(0.5, min(a.duration, 60.0))

    from hil.rig.lockstep import fly
    from hil.tools.sweep.runner import warm
    from hil.tools.sweep.spec import load_spec

    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "bench.toml"
        spec.write_text(SPEC.format(dur=dur, n=n))
        sweep = load_spec(spec)
        r0 = sweep.runs[0]
        warm(r0.config, r0.flight)
        from hil.tools.sweep.runner import _flight

        best = max(fly(r0.config, _flight(r0.flight), None, duration_s=dur).summary["rtf"]
                   for _ in range(3))
        t1, rtfs = _engine(sweep.runs, 1, Path(tmp) / "w1")
        t2, _ = _engine(sweep.runs, 2, Path(tmp) / "w2")
    # the ideal rate: the flights' own loop speed in the 1-worker sweep (same runs, same
    # moment), so the ratio is what planning, arrays, hashing and the row cost
    rtf = float(statistics.median(rtfs))
    ideal = rtf / dur
    rate1, rate2 = n / t1, n / t2
    res = {
        "runs": n, "flight_s": dur, "lockstep_rtf_median_of_runs": rtf,
        "lockstep_rtf_best_of_3": best,
        "ideal_flights_per_s_per_worker": ideal,
        "workers_1": {"wall_s": t1, "flights_per_s": rate1},
        "workers_2": {"wall_s": t2, "flights_per_s": rate2},
        "per_worker_vs_ideal": rate1 / ideal,
        "efficiency_2_workers": rate2 / (2 * rate1),
        "targets": {"per_worker_vs_ideal >= 0.8": rate1 / ideal >= 0.8,
                    "efficiency_2_workers >= 0.8": rate2 / (2 * rate1) >= 0.8},
    }
    print(f"{'':22s} {'flights/s':>10s} {'vs ideal':>9s}")
    print(f"{'ideal (RTF/duration)':22s} {ideal:10.2f} {1.0:9.2f}   RTF {rtf:.1f} (median of "
          f"the runs; best of 3 alone {best:.1f}), {dur:g} s flights")
    print(f"{'1 worker':22s} {rate1:10.2f} {rate1 / ideal:9.2f}")
    print(f"{'2 workers':22s} {rate2:10.2f} {rate2 / ideal:9.2f}   efficiency "
          f"{res['efficiency_2_workers']:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Lockstep benchmark: real-time factor, JIT warm-up (cold vs warm cache), Table I cells.

Side by side in one run; prints a table and writes JSON. Nothing here is asserted by
the test suite: timings on a shared machine are noisy, so compare ratios.

    python benchmarks/bench_lockstep.py [--json PATH] [--seeds N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

_PROBE = """
import time, json
t0 = time.perf_counter()
from hil.core.config import load_config
from hil.runtime.flight import load_flight
from hil.rig.lockstep import warm_up
cfg = load_config(); f = load_flight("hover")
import_s = time.perf_counter() - t0
jit = warm_up(cfg, f)
print(json.dumps({"import_s": import_s, "jit_s": jit}))
"""


def _warmup_in_fresh_process(cache_dir: str | None) -> dict:
    env = dict(os.environ)
    if cache_dir:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         env=env, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write results here")
    ap.add_argument("--seeds", type=int, default=3, help="robot/noise seeds per flight")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as cold_dir:
        cold = _warmup_in_fresh_process(cold_dir)  # empty cache: full compile
        warm = _warmup_in_fresh_process(cold_dir)  # same cache, now populated
    from hil.core.config import load_config
    from hil.rig.lockstep import fly
    from hil.runtime.flight import load_flight

    cfg = load_config()
    hover = load_flight("hover")
    fly(cfg, hover, None, duration_s=0.1)
    rtfs = [fly(cfg, hover, None, duration_s=10.0).summary["rtf"] for _ in range(3)]

    cells = []
    t0 = time.perf_counter()
    for name in ("hover", "hover2", "traj_1s", "traj_1_5s", "traj_2s"):
        flight = load_flight(name)
        rms = []
        for s in range(args.seeds):
            c = load_config(overrides=[f"sim.seed={s + 1}", f"sim.robot_seed={s}"])
            r = fly(c, flight, None).summary
            rms.append([r["rms_cm"][a] for a in "xyz"])
        worst = [max(v[i] for v in rms) for i in range(3)]
        mean = [sum(v[i] for v in rms) / len(rms) for i in range(3)]
        cells.append({"flight": name, "paper_rms_cm": dict(zip("xyz", flight.paper_rms_cm,
                                                                strict=True)),
                      "mean_rms_cm": dict(zip("xyz", mean, strict=True)),
                      "worst_rms_cm": dict(zip("xyz", worst, strict=True))})
    table_s = time.perf_counter() - t0

    res = {"rtf_10s_hover": {"runs": rtfs, "best": max(rtfs), "median": sorted(rtfs)[1]},
           "jit": {"cold_cache_s": cold["jit_s"], "warm_cache_s": warm["jit_s"],
                   "cold_over_warm": cold["jit_s"] / warm["jit_s"],
                   "import_s": warm["import_s"]},
           "table1": cells, "table1_wall_s": table_s, "seeds": args.seeds}
    med = res["rtf_10s_hover"]["median"]
    print("lockstep real-time factor, 10 s hover: "
          + ", ".join(f"{r:.0f}" for r in rtfs) + f"  (median {med:.0f})")
    print(f"JIT warm-up: cold cache {cold['jit_s']:.2f} s, warm cache {warm['jit_s']:.2f} s "
          f"({res['jit']['cold_over_warm']:.0f}x)")
    print(f"\n{'flight':<10} {'paper X/Y/Z cm':>20} {'ours mean':>22} {'ours worst':>22}")
    for c in cells:
        def f3(d):
            return "/".join(f"{d[a]:.3f}" for a in "xyz")
        print(f"{c['flight']:<10} {f3(c['paper_rms_cm']):>20} {f3(c['mean_rms_cm']):>22} "
              f"{f3(c['worst_rms_cm']):>22}")
    print(f"({args.seeds} seeds per flight, {table_s:.1f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Lockstep real-time factor and compiled tick cost of two checkouts, side by side.

Why: a restructuring of the compiled loops must not cost speed. Each round runs one
process per checkout (interleaved A B A B ..., so a noisy machine hits both alike),
each measuring the lockstep hover RTF (best of two 10 s flights) and the kernel tick
(hil-bench's kernel loop: ``runtime_tick`` over 5000 recorded ticks, best of 7, ns
per tick). Prints the medians over rounds and the ratios after/before; writes JSON.

    python benchmarks/bench_two_trees.py BEFORE_DIR AFTER_DIR [--rounds 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

_PROBE = r"""
import json, time
from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight
from hil.tools import bench
cfg = load_config(); f = load_flight("hover")
fly(cfg, f, None, duration_s=0.2)
rtf = max(fly(cfg, f, None, duration_s=10.0).summary["rtf"] for _ in range(2))
kc = bench.kernel_config()
inputs = bench.record_kernel_inputs(kc, bench.KERNEL_FLIGHT, 5000)
bench.run_kernel(kc, bench.KERNEL_FLIGHT, inputs, 4)
ns = min(bench.run_kernel(kc, bench.KERNEL_FLIGHT, inputs)[1] / 5000 for _ in range(7))
print(json.dumps({"rtf": rtf, "tick_ns": ns}))
"""


def _run(tree: str) -> dict:
    env = dict(os.environ, PYTHONPATH=tree)
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         env=env, cwd=tree, timeout=900, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    res: dict[str, list[dict]] = {"before": [], "after": []}
    for i in range(max(1, min(a.rounds, 20))):
        for name, tree in (("before", a.before), ("after", a.after)):
            res[name].append(_run(tree))
            print(f"round {i + 1} {name}: {res[name][-1]}", file=sys.stderr)
    med = {n: {key: statistics.median(r[key] for r in rs) for key in ("rtf", "tick_ns")}
           for n, rs in res.items()}
    ratio = {key: med["after"][key] / med["before"][key] for key in ("rtf", "tick_ns")}
    print(f"{'':14s} {'lockstep RTF':>14s} {'kernel ns/tick':>16s}   (medians)")
    for n in ("before", "after"):
        print(f"{n:14s} {med[n]['rtf']:14.1f} {med[n]['tick_ns']:16.1f}")
    print(f"{'after/before':14s} {ratio['rtf']:14.3f} {ratio['tick_ns']:16.3f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"runs": res, "median": med, "ratio": ratio}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

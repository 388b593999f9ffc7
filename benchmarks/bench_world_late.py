"""Where the world-late cut-off's bounds come from: what a late world does to a flight.

A simulated world that runs behind the wall clock computes the physics exactly (it reads
the DAC by tick stamp) but sends every pose late by as much. Two shapes, each flown in
lockstep (deterministic) over robots 1-5 on the shipped config, hover and the 1-s
trajectory, and compared side by side with the same flight on time:

- **sustained**: the world L ms behind for the whole flight: every pose L ms older than
  the runtime (and its latency compensation) believes. Flown as the emulator's transport
  latency raised by L for the world only (the runtime's config keeps the shipped 4 ms).
- **gap**: the world stopped for L ms once (2.0 s into the flight), then caught up: no
  pose for L ms, as a paused world process delivers. Flown as every datagram lost for
  those L ms; judged on the 0.5 s after the gap.

Prints a table (worst robot's RMS per axis, the largest error, cut-offs, and the ratio
of the worst RMS to the on-time flight's) and writes JSON (``--json``). The shipped
``[safety] world_late_*`` bounds are the largest L of each shape that changed nothing.

    python benchmarks/bench_world_late.py [--robots 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

SUSTAINED_MS = (0, 2, 4, 6, 8, 10, 15)
GAP_MS = (0, 10, 15, 20, 30, 40)
GAP_AT_S = 2.0
GAP_JUDGED_S = 0.5


def _cfg(robot: int, extra: list[str] = ()) -> dict:
    from hil.core.config import load_config

    return load_config(overrides=[f"sim.robot_seed={robot}", f"sim.seed={robot}", *extra])


def fly_sustained(flight: str, robot: int, lag_s: float) -> dict[str, Any]:
    """The flight with the world's poses ``lag_s`` later than the runtime believes."""
    import hil.rig.lockstep as ls
    from hil.runtime.flight import load_flight

    world_cfg = _cfg(robot, [f"vicon.latency_s={0.004 + lag_s}"])
    plain = ls.build_world
    ls.build_world = lambda cfg, *a, **k: plain(world_cfg, *a, **k)  # the world's own view
    try:
        s = ls.fly(_cfg(robot), load_flight(flight), None).summary
    finally:
        ls.build_world = plain
    return {"rms_cm": [s["rms_cm"][a] for a in "xyz"], "max_cm": s["max_err_cm"],
            "cutoff": (s["cutoff"] or {}).get("cause")}


def fly_gap(flight: str, robot: int, gap_s: float) -> dict[str, Any]:
    """The flight with no pose for ``gap_s`` from GAP_AT_S, judged on the 0.5 s after."""
    import hil.rig.lockstep as ls
    from firmware_sim.plant import unknowns_from_config
    from firmware_sim.vicon_emulator import EP_LOSS
    from hil.runtime import flightlog
    from hil.runtime.flight import load_flight
    from hil.runtime.safety import cutoff_dict

    cfg = _cfg(robot)
    fl = load_flight(flight)
    ls.warm_up(cfg, fl)
    a = ls.build(cfg, fl, unknowns_from_config(cfg), None)
    n = ls.flight_ticks(cfg, fl)
    log = np.zeros((n, flightlog.LOG_N))
    k1 = int(round(GAP_AT_S / a["dt"]))
    k2 = k1 + int(round(gap_s / a["dt"]))
    loss = a["emu"].params
    try:
        done = ls.run(a, 0, k1, log)
        loss[EP_LOSS] = 1.0  # the world stopped: nothing reaches the runtime
        if k2 > k1:
            done = ls.run(a, k1, k2 - k1, log)
        loss[EP_LOSS] = 0.0
        done = ls.run(a, k2, n - k2, log)
    finally:
        ls.close_dac(a["driver"])
    rms, mx = ls.rms_in_window(log[:done], (GAP_AT_S, GAP_AT_S + GAP_JUDGED_S))
    c = cutoff_dict(a["ss"], a["dt"])
    return {"rms_cm": (rms * 100).tolist(), "max_cm": float(mx * 100),
            "cutoff": c["cause"] if c else None}


def sweep(shape: str, robots: int, report) -> list[dict[str, Any]]:
    fly, levels = (fly_sustained, SUSTAINED_MS) if shape == "sustained" else (fly_gap, GAP_MS)
    rows = []
    for flight in ("hover", "traj_1s"):
        base = None
        for ms in levels:
            runs = [fly(flight, r, ms / 1e3) for r in range(1, robots + 1)]
            ok = [x for x in runs if x["cutoff"] is None]
            worst = np.max([x["rms_cm"] for x in ok], axis=0).tolist() if ok else None
            row = {"shape": shape, "flight": flight, "lag_ms": ms, "worst_rms_cm": worst,
                   "max_cm": max((x["max_cm"] for x in ok), default=None),
                   "cutoffs": [x["cutoff"] for x in runs if x["cutoff"]]}
            if ms == 0:
                base = worst
            row["ratio"] = (max(w / b for w, b in zip(worst, base, strict=True))
                            if worst and base else None)
            rows.append(row)
            report(f"{shape} {flight} {ms} ms: {row}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=5, help="robots 1..N (default 5)")
    ap.add_argument("--only", choices=("sustained", "gap"), default=None)
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    if not 1 <= args.robots <= 100:
        ap.error("--robots must be 1..100")
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    rows = []
    for shape in ("sustained", "gap"):
        if args.only in (None, shape):
            rows += sweep(shape, args.robots, say)
    print(f"{'shape':<10} {'flight':<8} {'lag ms':>6}  {'worst RMS x / y / z cm':<24} "
          f"{'max cm':>7} {'x on time':>9}  cut-offs")
    for r in rows:
        w = r["worst_rms_cm"]
        rms = " / ".join(f"{v:.3f}" for v in w) if w else "-"
        mx = f"{r['max_cm']:.2f}" if r["max_cm"] is not None else "-"
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        print(f"{r['shape']:<10} {r['flight']:<8} {r['lag_ms']:>6}  {rms:<24} {mx:>7} "
              f"{ratio:>9}  {', '.join(r['cutoffs']) or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps({"robots": args.robots, "rows": rows},
                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

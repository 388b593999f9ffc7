"""Lockstep determinism guard: fly a fixed set of lockstep flights and compare digests.

A change that must not alter what a lockstep flight computes (a refactor, a new
real-time-only stage, a new backend) is checked by recording the digests before it
and comparing after:

    python benchmarks/lockstep_digests.py --write benchmarks/lockstep_digests.json
    ... change the code ...
    python benchmarks/lockstep_digests.py --check benchmarks/lockstep_digests.json

The set covers both controllers, both actuator paths, every shipped flight, a
take-off and landing from the pad, the paper rig, the CAN board's path and every
injectable fault kind that lockstep flies. A digest is the sha256 of the log rows
(``hil.runtime.flightlog.digest``). Prints a table (name, digest, same/changed) and,
with ``--check``, exits 1 when any digest changed. Where a change alters behaviour on
purpose, rewrite the file in that commit and say so in its message.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# (name, flight, config overrides, injections, duration_s or None)
CASES: list[tuple[str, str, list[str], list[str], float | None]] = [
    ("hover", "hover", [], [], None),
    ("hover2", "hover2", [], [], None),
    ("traj_1s", "traj_1s", [], [], None),
    ("traj_1_5s", "traj_1_5s", [], [], None),
    ("traj_2s", "traj_2s", [], [], None),
    ("traj_1s-cascaded", "traj_1s", ["controller.kind=cascaded"], [], None),
    ("hover-wrench", "hover", ["sim.actuators=wrench"], [], None),
    ("hover-uncompensated", "hover", ["predictor.enabled=false"], [], 3.0),
    ("hover-robot3", "hover", ["sim.robot_seed=3", "sim.seed=2"], [], 3.0),
    ("takeoff-landing", "hop", [], [], None),
    ("hover-can", "hover", ["dac.backend=can"], [], 2.0),
    ("paper-rig-traj_1s", "traj_1s", ["@paper-rig"], [], None),
    ("fault-stall", "hover", [], ["stall@1.0"], 2.0),
    ("fault-stale-pose", "hover", [], ["stale-pose@1.0"], 2.0),
    ("fault-teleport", "hover", [], ["teleport@1.0"], 2.0),
    ("fault-nan", "hover", [], ["nan@1.0"], 2.0),
    ("fault-flyaway", "hover", [], ["flyaway@1.0"], 2.0),
    ("fault-tilt", "hover", [], ["tilt@1.0"], 2.0),
    ("fault-flood", "hover", [], ["flood@1.0"], 2.0),
    ("fault-malformed", "hover", [], ["malformed@1.0"], 2.0),
    ("fault-driver-error", "hover", [], ["driver-error@1.0"], 2.0),
]


# a take-off from the pad, a hover and a landing (tests/rig/test_takeoff_landing_flights.py)
HOP = {"waypoints_m": [[0.0, 0.0, 0.10]], "segment_times_s": [], "hover_before_s": 0.0,
       "hover_after_s": 2.0, "take_off": True, "land": True}


def _config(overrides: list[str]) -> dict:
    from hil.core.config import load_config

    overlays = []
    sets = []
    for o in overrides:
        if o.startswith("@"):
            overlays.append(str(Path(__file__).resolve().parents[1] / "configs" / "rigs"
                                / f"{o[1:]}.toml"))
        else:
            sets.append(o)
    return load_config(overlays or None, overrides=sets)


def digests(report=print) -> dict[str, str]:
    from hil.rig.lockstep import fly
    from hil.runtime.flight import flight_from_dict, load_flight

    out: dict[str, str] = {}
    for i, (name, flight, sets, inject, dur) in enumerate(CASES):
        cfg = _config(sets)
        fl = flight_from_dict(HOP, "hop") if flight == "hop" else load_flight(flight)
        res = fly(cfg, fl, None, dur, inject)
        out[name] = res.summary["digest"]
        report(f"[{i + 1}/{len(CASES)}] {name}: {out[name][:16]}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", metavar="JSON", help="record the digests here")
    g.add_argument("--check", metavar="JSON", help="compare with the digests recorded here")
    args = ap.parse_args(argv)
    got = digests(lambda m: print(m, file=sys.stderr, flush=True))
    if args.write:
        Path(args.write).write_text(json.dumps(got, indent=1) + "\n")
        print(f"wrote {len(got)} digests to {args.write}")
        return 0
    want = json.loads(Path(args.check).read_text())
    changed = 0
    print(f"{'flight':<22} {'digest':<18} result")
    for name, d in got.items():
        w = want.get(name)
        verdict = "same" if d == w else ("new" if w is None else "CHANGED")
        changed += verdict == "CHANGED"
        print(f"{name:<22} {d[:16]:<18} {verdict}")
    print(f"{len(got) - changed} of {len(got)} unchanged")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Accuracy studies behind docs/controller.md and the README, side by side in one run.

Three tables, lockstep (deterministic), robots and noise seeds 1..N:

- ``latency``: worst RMS X / Y / Z (cm) and cut-offs of hover and traj_1s against the
  transport latency, latency compensation off and on (docs/controller.md);
- ``yaw``: hover yaw-rate RMS (rad/s, t > 1 s) on the voltage path against the ideal
  wrench stage, and their ratio (the yaw section);
- ``elements``: mean RMS of hover and traj_1s on the default rig with each element of
  configs/rigs/paper-rig.toml added alone, then all of it (README, "The paper's rig").

    python benchmarks/bench_compensation.py [--robots 5] [--only latency] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import configs
from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight
from hil.runtime.flightlog import L_OMEGA_EST

ELEMENTS = {  # each as configs/rigs/paper-rig.toml sets it
    "default rig": [],
    "+ 12 ms loop": ["vicon.latency_s=0.008"],
    "+ hidden robot": ["actuation.spread_frac=0.10", "plant.truth.mass_draw_frac=0.10",
                       "plant.truth.inertia_draw_frac=0.15",
                       "plant.truth.thrust_lag_draw_frac=0.20"],
    "+ tether": ["plant.tether.stiffness_N_m=1.5e-4", "plant.tether.weight_N=1.0e-5"],
    "+ gusts": ["plant.gusts.force_rms_N=6.0e-6", "plant.gusts.torque_rms_N_m=8.0e-8"],
}


def _fly(flight: str, robot: int, sets: list[str], rig: bool = False):
    files = [configs.path("rigs", "paper-rig.toml")] if rig else None
    cfg = load_config(files, overrides=[f"sim.seed={robot}", f"sim.robot_seed={robot}", *sets])
    return fly(cfg, load_flight(flight), None, sha256=False)


def _rms(s: dict) -> list[float]:
    return [np.nan] * 3 if s["cutoff"] else [s["rms_cm"][a] for a in "xyz"]


def latency(robots: int) -> list[dict]:
    rows = []
    for flight in ("hover", "traj_1s"):
        for lat in (0.004, 0.008, 0.010, 0.012):
            for on in (False, True):
                runs = [_fly(flight, r, [f"vicon.latency_s={lat}",
                                         f"predictor.enabled={str(on).lower()}"]).summary
                        for r in range(1, robots + 1)]
                ok = [_rms(s) for s in runs if not s["cutoff"]]
                rows.append({"flight": flight, "latency_ms": lat * 1e3, "compensated": on,
                             "cutoffs": sum(1 for s in runs if s["cutoff"]),
                             "worst_cm": np.max(ok, axis=0).tolist() if ok else None})
    return rows


def yaw(robots: int) -> list[dict]:
    rows = []
    for r in range(1, robots + 1):
        rms = {}
        for act in ("wrench", "volts"):
            wz = _fly("hover", r, [f"sim.actuators={act}"]).rows[10_000:, L_OMEGA_EST + 2]
            rms[act] = float(np.sqrt(np.mean(wz**2)))
        rows.append({"robot": r, **rms, "ratio": rms["volts"] / rms["wrench"]})
    return rows


def elements(robots: int) -> list[dict]:
    cases = [(name, sets, False) for name, sets in ELEMENTS.items()]
    cases.append(("the paper's rig (all of them)", [], True))
    rows = []
    for name, sets, rig in cases:
        row = {"world": name}
        for flight in ("hover", "traj_1s"):
            runs = [_rms(_fly(flight, r, sets, rig).summary) for r in range(1, robots + 1)]
            row[flight] = np.nanmean(runs, axis=0).tolist()
        rows.append(row)
    return rows


def _xyz(v) -> str:
    return "cut off" if v is None else " / ".join(f"{x:.3f}" for x in v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=5, help="robots (and seeds) 1..N")
    ap.add_argument("--only", choices=("latency", "yaw", "elements"))
    ap.add_argument("--json", help="write the tables here")
    a = ap.parse_args(argv)
    if not 1 <= a.robots <= 100:
        ap.error("--robots must be 1..100")
    res: dict = {"robots": a.robots}
    if a.only in (None, "latency"):
        res["latency"] = latency(a.robots)
        print("flight   latency  compensation  cut-offs  worst RMS X / Y / Z cm")
        for r in res["latency"]:
            comp = "on " if r["compensated"] else "off"
            print(f"{r['flight']:8s} {r['latency_ms']:4.0f} ms  {comp}           "
                  f"{r['cutoffs']}/{a.robots}       {_xyz(r['worst_cm'])}")
    if a.only in (None, "yaw"):
        res["yaw"] = yaw(a.robots)
        print("robot  yaw-rate RMS wrench  volts  ratio")
        for r in res["yaw"]:
            print(f"{r['robot']:5d}  {r['wrench']:17.3f}  {r['volts']:5.3f}  {r['ratio']:5.2f}")
    if a.only in (None, "elements"):
        res["elements"] = elements(a.robots)
        print("world                          hover X / Y / Z        traj_1s X / Y / Z")
        for r in res["elements"]:
            print(f"{r['world']:30s} {_xyz(r['hover']):22s} {_xyz(r['traj_1s'])}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

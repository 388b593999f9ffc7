"""Table I of the paper, flown here: both controllers, the five paper rows, N seeds.

The paper's claim is that the single-loop controller follows trajectories as well
as it hovers; this runner puts our numbers beside the paper's on identical
conditions so the claim is checked rather than believed. Each (flight, controller,
seed) is one cold-start lockstep flight (``estimates=None``): ``sim.robot_seed =
seed`` (the robot's unknowns) and ``sim.seed = 100 * row + seed`` (the noise), so
each seed is a different robot, each row of the paper a different flight of it (as
the paper's two hover flights were), and both controllers fly exactly the same
robots, noise and references. RMS errors come from :func:`hil.rig.lockstep.fly` over the
flight's window (the manoeuvre plus 0.5 s either side, as in the paper).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hil.core.config import RigConfig
from hil.rig import lockstep
from hil.runtime.flight import load_flight

PAPER_FLIGHTS: tuple[str, ...] = ("hover", "hover2", "traj_1s", "traj_1_5s", "traj_2s")
CONTROLLERS: tuple[str, ...] = ("single_loop", "cascaded")
AXES = ("x", "y", "z")
_PROBE_S = 0.02  # seconds flown by the dispatch probe


def _cfg_for(cfg: RigConfig, controller: str, seed: int, row: int = 0) -> RigConfig:
    """``cfg`` set up for one flight of the table (row ``row`` of the paper)."""
    return cfg.replace({"controller.kind": controller, "sim.seed": 100 * int(row) + int(seed),
                        "sim.robot_seed": int(seed)})


def kernel_dispatches(cfg: RigConfig) -> bool:
    """True when the lockstep kernel really flies the cascaded controller.

    A kernel that ignores ``controller.kind`` would silently fill the cascaded rows
    with single-loop flights; a 20 ms probe of each must give different logs.
    """
    flight = load_flight("hover")
    digests = [lockstep.fly(_cfg_for(cfg, k, 1), flight, None, _PROBE_S).summary["digest"]
               for k in CONTROLLERS]
    return digests[0] != digests[1]


def _num(v: float) -> float | None:
    """JSON-safe float: NaN (no valid seed) becomes null."""
    return None if not math.isfinite(v) else float(v)


def aggregate(per_seed: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean, spread and worst of the per-seed RMS over the seeds that were not cut off.

    A cut-off flight has no full-window RMS, so it is counted (``cutoffs``) rather
    than averaged; any cut-off fails the row.
    """
    ok = [p for p in per_seed if p["cutoff"] is None]
    out: dict[str, Any] = {"rms_cm": {}, "rms_cm_std": {}, "rms_cm_max": {}, "rms_cm_p95": {}}
    for ax in AXES:
        v = np.array([p["rms_cm"][ax] for p in ok], dtype=float)
        fin = v.size > 0 and bool(np.all(np.isfinite(v)))
        out["rms_cm"][ax] = _num(float(np.mean(v))) if fin else None
        out["rms_cm_std"][ax] = _num(float(np.std(v))) if fin else None
        out["rms_cm_max"][ax] = _num(float(np.max(v))) if fin else None
        out["rms_cm_p95"][ax] = _num(float(np.percentile(v, 95))) if fin else None
    out["cutoffs"] = len(per_seed) - len(ok)
    return out


def robot_verdicts(per_seed: Sequence[dict[str, Any]], paper: dict[str, float] | None
                   ) -> list[dict[str, Any]]:
    """Each robot (seed) against the paper's cells: the axes it exceeds, or its cut-off.
    Why: a mean within the paper can hide robots outside it; the paper flew each."""
    out = []
    for p in per_seed:
        if p.get("cutoff") is not None:
            fails = ["cut-off " + str(p["cutoff"].get("cause"))]
        elif paper is None:
            fails = []
        else:
            rms = p.get("rms_cm") or {}
            fails = [ax for ax in AXES if not (rms.get(ax) is not None and math.isfinite(
                rms[ax]) and rms[ax] <= paper[ax])]
        out.append({"robot_seed": p.get("robot_seed"), "seed": p.get("seed"),
                    "fails": fails})
    return out


def _meets(row: dict[str, Any]) -> bool:
    paper = row["paper_rms_cm"]
    if paper is None or row["cutoffs"]:
        return False
    return all(row["rms_cm"][ax] is not None and row["rms_cm"][ax] <= paper[ax] for ax in AXES)


def run_table1(cfg: RigConfig, seeds: int = 3, progress: Callable[[str], None] | None = None,
               flights: Sequence[str] = PAPER_FLIGHTS,
               controllers: Sequence[str] = CONTROLLERS) -> dict[str, Any]:
    """Fly ``flights`` x ``controllers`` x seeds 1..``seeds``; return the table as a dict.

    ``rows`` has one entry per (flight, controller) in that order, with the mean RMS
    (cm) over the seeds, its std and max, the paper's cell values, the number of
    cut-offs and ``meets_paper`` (all three means at or below the paper's). Raises
    RuntimeError if the kernel does not dispatch on ``controller.kind``.
    """
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    t0 = time.perf_counter()
    if "cascaded" in controllers and not kernel_dispatches(cfg):
        raise RuntimeError("the lockstep kernel ignores controller.kind: the cascaded "
                               "rows would be single-loop flights")
    loaded = {name: load_flight(name) for name in flights}
    total = len(flights) * len(controllers) * seeds
    rows: list[dict[str, Any]] = []
    i = 0
    for row_index, name in enumerate(flights):
        flight = loaded[name]
        paper = (dict(zip(AXES, flight.paper_rms_cm, strict=True))
                 if flight.paper_rms_cm else None)
        for ctrl in controllers:
            per_seed = []
            for seed in range(1, seeds + 1):
                i += 1
                if progress is not None:
                    progress(f"[{i}/{total}] {name} {ctrl} seed {seed} ...")
                s = lockstep.fly(_cfg_for(cfg, ctrl, seed, row_index), flight, None).summary
                per_seed.append({"seed": s["seed"], "robot_seed": s["robot_seed"],
                                 "rms_cm": s["rms_cm"], "cutoff": s["cutoff"],
                                 "digest": s["digest"]})
            row: dict[str, Any] = {"flight": name, "paper_row": flight.paper_row,
                                   "controller": ctrl, **aggregate(per_seed),
                                   "paper_rms_cm": paper, "seeds": seeds}
            row["meets_paper"] = _meets(row)
            row["robots"] = robot_verdicts(per_seed, paper)
            row["every_robot_meets_paper"] = paper is not None and not any(
                r["fails"] for r in row["robots"])
            row["per_seed"] = per_seed
            rows.append(row)
    cas = _cfg_for(cfg, "cascaded", 1)["controller"]["cascaded"]
    return {"rows": rows, "seeds": seeds, "flights": list(flights),
            "controllers": list(controllers), "cascaded_gains": dict(cas),
            "wall_s": time.perf_counter() - t0}


def _cell(row: dict[str, Any], ax: str) -> str:
    m = row["rms_cm"][ax]
    paper = row["paper_rms_cm"][ax] if row["paper_rms_cm"] else None
    ours = "--" if m is None else f"{m:.3f}±{row['rms_cm_std'][ax]:.3f}"
    return f"{ours:>12s} ({'--' if paper is None else f'{paper:.2f}'})"


def _worst(row: dict[str, Any]) -> str:
    w = row["rms_cm_max"]
    return " ".join("--" if w[ax] is None else f"{w[ax]:.3f}" for ax in AXES)


def format_table(result: dict[str, Any]) -> str:
    """Our mean ± std beside the paper's value per cell; one line per row and controller,
    the verdict on the mean and robot by robot, then which robots fail which cells."""
    head = (f"{'flight':<10s} {'controller':<12s} {'X cm (paper)':>19s} {'Y cm (paper)':>19s} "
            f"{'Z cm (paper)':>19s} {'cut':>4s}  mean  robots  worst X Y Z")
    lines = [f"Table I, RMS position error (cm), mean ± std over {result['seeds']} robot(s)"
             " (each seed its own robot); 'robots': how many are within every cell",
             head, "-" * len(head)]
    failing = []
    for row in result["rows"]:
        cells = " ".join(f"{_cell(row, ax):>19s}" for ax in AXES)
        robots = row.get("robots", [])
        within = sum(not r["fails"] for r in robots)
        lines.append(f"{row['flight']:<10s} {row['controller']:<12s} {cells} "
                     f"{row['cutoffs']:>4d}  {'yes' if row['meets_paper'] else 'NO ':<4s}"
                     f"  {within}/{len(robots):<4d}  {_worst(row)}")
        for r in robots:
            if r["fails"]:
                failing.append(f"  {row['flight']} {row['controller']}: robot "
                               f"{r['robot_seed']} exceeds {', '.join(r['fails'])}")
    if failing:
        lines.append("robots outside the paper's cells:")
        lines.extend(failing)
    lines.append(f"wall {result['wall_s']:.1f} s")
    return "\n".join(lines)

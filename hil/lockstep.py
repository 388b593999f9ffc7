"""Lockstep flights: build every array from config + flight, warm the JIT, run, summarise.

Lockstep is deterministic and faster than real time: one process, the plant
advanced by dt each tick, the Vicon emulator on its own seeded schedule, the same
compiled runtime tick as the real-time rig. Same config + seed + initial estimates
give a bit-identical log (compare ``digest``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac import ring as dac_ring
from drivers.dac.base import DacCapabilities
from drivers.mocap import vicon_wire
from firmware_sim.plant import RobotUnknowns, unknowns_from_config
from firmware_sim.vicon_emulator import stats_dict
from hil import flightlog
from hil.assembly import build_runtime, build_world
from hil.control.layout import estimates_dict
from hil.drive import DriveParams
from hil.flight import Flight
from hil.kernel import RT_DAC_REFUSED, run_lockstep
from hil.safety import CAUSE_NAMES, SS_CAUSE, SS_TICK

_warm = {"done": False, "seconds": 0.0}

# the order of run_lockstep's array arguments after (k0, n, dt, mode)
_ARGS = (
    "pp", "px", "pwork", "u", "emu", "epos", "erot", "evis", "wclock", "dgram", "want",
    "vstate", "pos_bound", "vcount", "pose", "rt", "fp", "fs", "est", "coef", "knots", "ref",
    "cp", "cs", "cwork", "wrench", "diag", "sp", "ss", "k_start", "dp", "dstate", "volts",
    "codes", "ring", "world_ring", "cursor", "got", "got2", "ap", "ast", "vamp", "actp", "acts",
    "rec",
)


@dataclass
class FlightResult:
    """Everything a flight produced: the log rows and the summary figures."""

    rows: np.ndarray
    summary: dict[str, Any]


def open_dac(cfg: dict):
    """The configured DAC driver (configured, armed) and the ring the world reads."""
    caps = DacCapabilities.from_section(cfg["dac"])
    drv = dac_registry.create(cfg["dac"]["backend"], capabilities=caps,
                              n_slots=int(cfg["dac"]["ring_slots"]))
    drv.configure()
    DriveParams.from_config(cfg).check_dac(drv.capabilities)
    drv.arm()
    endpoint = getattr(drv, "endpoint", None)
    world_ring = endpoint.buf if endpoint is not None else dac_ring.new_ring(
        caps.channels, 4, caps.safe_codes)  # a dry-run backend: nothing reaches the world
    return drv, world_ring


def build(cfg: dict, flight: Flight, unknowns: RobotUnknowns, estimates: dict | None) -> dict:
    """Every array of one lockstep flight, at t = 0 (airborne at the first waypoint)."""
    drv, world_ring = open_dac(cfg)
    a = build_runtime(cfg, flight, estimates, drv.out_buf)
    a.update(build_world(cfg, flight, unknowns, estimates, world_ring))
    a["driver"] = drv
    return a


def run(a: dict, k0: int, n: int, log: np.ndarray) -> int:
    """Run ``n`` lockstep ticks of the arrays ``a`` from tick ``k0`` into ``log``."""
    return run_lockstep(k0, n, a["dt"], a["mode"], *(a[name] for name in _ARGS), log)


def warm_up(cfg: dict, flight: Flight) -> float:
    """Compile (or load from cache) the kernel once per process; returns seconds spent."""
    if not _warm["done"]:
        t0 = time.perf_counter()
        for actuators in ("wrench", "volts"):
            c = {**cfg, "sim": {**cfg["sim"], "actuators": actuators}}
            a = build(c, flight, unknowns_from_config(c), None)
            run(a, 0, 2, np.zeros((2, flightlog.LOG_N)))
            a["driver"].close()
        _warm["seconds"] = time.perf_counter() - t0
        _warm["done"] = True
    return _warm["seconds"]


def rms_in_window(rows: np.ndarray, window: tuple[float, float]) -> tuple[np.ndarray, float]:
    """RMS (per axis) and max of the true position error inside the evaluation window."""
    rec = flightlog.as_records(rows)
    sel = (rec["t"] >= window[0]) & (rec["t"] <= window[1])
    if not np.any(sel):
        return np.full(3, np.nan), float("nan")
    err = rec["pos"][sel] - rec["ref"][sel]
    return np.sqrt(np.mean(err**2, axis=0)), float(np.max(np.linalg.norm(err, axis=1)))


def fly(cfg: dict, flight: Flight, estimates: dict | None = None,
        duration_s: float | None = None) -> FlightResult:
    """Fly one lockstep flight; ``estimates`` are the initial adaptive estimates (or None)."""
    jit_s = warm_up(cfg, flight)
    unknowns = unknowns_from_config(cfg)
    a = build(cfg, flight, unknowns, estimates)
    dt = a["dt"]
    sim_s = flight.duration_s if duration_s is None else float(duration_s)
    n = int(round(sim_s / dt))
    log = np.zeros((n, flightlog.LOG_N))
    t0 = time.perf_counter()
    try:
        done = run(a, 0, n, log)
    finally:
        a["driver"].safe()
        a["driver"].close()
    wall = time.perf_counter() - t0
    rows = log[:done]
    window = (flight.eval_window_s[0], min(flight.eval_window_s[1], sim_s))
    rms, max_err = rms_in_window(rows, window)
    cause = int(a["ss"][SS_CAUSE])
    cutoff = None
    if cause:
        cutoff = {"cause": CAUSE_NAMES[cause], "t_s": float(a["ss"][SS_TICK] * dt),
                  "tick": int(a["ss"][SS_TICK])}
    summary = {
        "flight": flight.name,
        "controller": cfg["controller"]["kind"],
        "actuators": cfg["sim"]["actuators"],
        "seed": int(cfg["sim"]["seed"]),
        "robot_seed": int(cfg["sim"]["robot_seed"]),
        "robot": cfg["robot"]["name"],
        "rms_cm": {ax: float(v * 100.0) for ax, v in zip("xyz", rms, strict=True)},
        "max_err_cm": max_err * 100.0,
        "eval_window_s": list(window),
        "paper_rms_cm": (dict(zip("xyz", flight.paper_rms_cm, strict=True))
                         if flight.paper_rms_cm else None),
        "cutoff": cutoff,
        "ticks": int(done),
        "sim_s": done * dt,
        "wall_s": wall,
        "rtf": (done * dt) / wall if wall > 0 else float("inf"),
        "jit_s": jit_s,
        "digest": flightlog.digest(rows),
        "estimates": estimates_dict(a["cs"]),
        "initial_estimates": estimates,
        "truth": unknowns.as_dict(),
        "vicon": {"receiver": vicon_wire.counter_summary(a["vcount"]),
                  "emulator": stats_dict(a["emu"])},
        "dac_refused": int(a["rt"][RT_DAC_REFUSED]),
    }
    return FlightResult(rows=rows, summary=summary)

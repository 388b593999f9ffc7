"""Lockstep flights: build every array from config + flight, warm the JIT, run, summarise.

Lockstep is deterministic and faster than real time: one process, the plant
advanced by dt each tick, the mocap world on its own seeded schedule, the same
compiled kernel as the real-time rig. Same config + seed + initial estimates
give a bit-identical log (compare ``digest``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.mocap_sampler import MS_N, MS_POS, MS_R, sampler_params, sampler_state
from firmware_sim.plant import PX_N, RobotUnknowns, plant_init, plant_params, unknowns_from_config
from firmware_sim.rng import new_stream
from hil import flightlog
from hil.control.layout import (
    CD_N,
    W_N,
    controller_params,
    controller_state,
    estimates_dict,
)
from hil.estimator import ES_N, estimator_params, estimator_reset, estimator_state
from hil.flight import Flight
from hil.kernel import run_lockstep
from hil.safety import CAUSE_NAMES, SS_CAUSE, SS_TICK, safety_params, safety_state

STREAM_MOCAP = 2  # firmware_sim.rng stream of the camera noise and loss

_warm = {"done": False, "seconds": 0.0}


@dataclass
class FlightResult:
    """Everything a flight produced: the log rows and the summary figures."""

    rows: np.ndarray
    summary: dict[str, Any]


def _arrays(cfg: dict, flight: Flight, unknowns: RobotUnknowns, estimates: dict | None) -> dict:
    dt = cfg["sim"]["dt_s"]
    g = cfg["robot"]["gravity_m_s2"]
    start = np.asarray(flight.start, dtype=np.float64)
    mcount, mqueue, mrelease = sampler_state()
    # airborne start: at the first waypoint, thrust state holding hover (simulation only)
    px = plant_init(start, g)
    pose = np.zeros(MS_N)
    pose[0] = -1.0
    pose[MS_POS:MS_POS + 3] = start
    pose[MS_R:MS_R + 9] = np.eye(3).ravel()
    fs = estimator_state()
    estimator_reset(fs, pose[MS_POS:MS_POS + 3], pose[MS_R:MS_R + 9])
    cs = controller_state(estimates)
    t_o_hat = cs[0]
    cs[38] = g + t_o_hat  # CS_LAST_TC: the hover command the robot was trimmed to
    return dict(
        dt=dt,
        pp=plant_params(cfg, unknowns), px=px, pwork=np.zeros((5, PX_N)), u=np.zeros(4),
        mp=sampler_params(cfg, dt), mcount=mcount, mqueue=mqueue, mrelease=mrelease,
        mrng=new_stream(int(cfg["sim"]["seed"]), STREAM_MOCAP), pose=pose,
        fp=estimator_params(cfg, dt), fs=fs, est=np.zeros(ES_N),
        coef=np.ascontiguousarray(flight.coef), knots=np.ascontiguousarray(flight.knots),
        ref=np.zeros((5, 3)),
        cp=controller_params(cfg, dt), cs=cs, cwork=np.zeros(W_N), wrench=np.zeros(4),
        diag=np.zeros(CD_N),
        sp=safety_params(cfg, dt, flight.duration_s + 1.0), ss=safety_state(),
    )


def _call(a: dict, k0: int, n: int, log: np.ndarray) -> int:
    return run_lockstep(k0, n, a["dt"], a["pp"], a["px"], a["pwork"], a["u"], a["mp"],
                        a["mcount"], a["mqueue"], a["mrelease"], a["mrng"], a["pose"], a["fp"],
                        a["fs"], a["est"], a["coef"], a["knots"], a["ref"], a["cp"], a["cs"],
                        a["cwork"], a["wrench"], a["diag"], a["sp"], a["ss"], 0, log)


def warm_up(cfg: dict, flight: Flight) -> float:
    """Compile (or load from cache) the kernel once per process; returns seconds spent."""
    if not _warm["done"]:
        t0 = time.perf_counter()
        a = _arrays(cfg, flight, unknowns_from_config(cfg), None)
        _call(a, 0, 2, np.zeros((2, flightlog.LOG_N)))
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
    a = _arrays(cfg, flight, unknowns, estimates)
    dt = a["dt"]
    sim_s = flight.duration_s if duration_s is None else float(duration_s)
    n = int(round(sim_s / dt))
    log = np.zeros((n, flightlog.LOG_N))
    t0 = time.perf_counter()
    done = _call(a, 0, n, log)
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
    }
    return FlightResult(rows=rows, summary=summary)

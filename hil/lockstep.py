"""Lockstep flights: build every array from config + flight, warm the JIT, run, summarise.

Lockstep is deterministic and faster than real time: one process, the plant
advanced by dt each tick, the Vicon emulator on its own seeded schedule, the same
compiled runtime tick as the real-time rig. Same config + seed + initial estimates
give a bit-identical log (compare ``digest``).
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac import ring as dac_ring
from drivers.dac.base import DacCapabilities
from drivers.mocap import vicon_wire
from firmware_sim.plant import RobotUnknowns, unknowns_from_config
from firmware_sim.rng import new_stream
from firmware_sim.vicon_emulator import stats_dict
from hil import flightlog
from hil.assembly import build_runtime, build_world
from hil.control.layout import estimates_dict
from hil.drive import DriveParams
from hil.faults import (
    attribute,
    injected,
    outputs_safe,
    parse_injections,
    safe_monitor_new,
    signal_onsets,
)
from hil.flight import Flight
from hil.kernel import MODE_VOLTS, RT_DAC_REFUSED, run_lockstep
from hil.rt.overload import overload_new
from hil.safety import KILL_SIGINT, cutoff_dict, install_kill_signals, safety_inputs

_warm = {"done": False, "seconds": 0.0}

# the order of run_lockstep's array arguments after (k0, n, dt, mode)
_ARGS = (
    "pp", "px", "pwork", "u", "emu", "epos", "erot", "evis", "wclock", "dgram", "want",
    "vstate", "pos_bound", "vcount", "pose", "rt", "fp", "fs", "est", "coef", "knots", "ref",
    "cp", "cs", "cwork", "wrench", "diag", "sp", "ss", "si", "k_start", "dp", "dstate",
    "volts", "codes", "ring", "world_ring", "cursor", "got", "got2", "ap", "ast", "vamp", "actp",
    "acts", "rec", "sched", "frng", "fbuf", "fforce", "ftorque", "mon", "ov", "period_ns",
    "safe_v", "post_ticks", "lstate",
)
STREAM_FAULTS = 40  # firmware_sim.rng stream of the injected bad datagrams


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


def build(cfg: dict, flight: Flight, unknowns: RobotUnknowns, estimates: dict | None,
          injections: list[str] | tuple[str, ...] = ()) -> dict:
    """Every array of one lockstep flight, at t = 0 (airborne at the first waypoint).

    ``injections`` are ``--inject FAULT@T_S`` specs (hil.faults).
    """
    drv, world_ring = open_dac(cfg)
    a = build_runtime(cfg, flight, estimates, drv.out_buf)
    a.update(build_world(cfg, flight, unknowns, estimates, world_ring))
    dt = cfg["sim"]["dt_s"]
    e, sf = cfg["executive"], cfg["safety"]
    a.update(
        driver=drv, si=safety_inputs(),
        sched=parse_injections(list(injections), dt, cfg.get("faults")),
        frng=new_stream(int(cfg["sim"]["seed"]), STREAM_FAULTS),
        fbuf=np.zeros(512, np.uint8), fforce=np.zeros(3), ftorque=np.zeros(3),
        mon=safe_monitor_new(),
        ov=overload_new(e["overload_policy"], int(e["overload_max_consecutive"]),
                        int(e["overload_rate_window_ticks"]), float(e["overload_rate_limit"])),
        period_ns=int(round(dt * 1e9)), safe_v=float(sf["outputs_safe_V"]),
        post_ticks=int(round(sf["post_cutoff_s"] / dt)),
        lstate=np.array([0, 0, -1, -1], np.int64),
    )
    return a


def run(a: dict, k0: int, n: int, log: np.ndarray) -> int:
    """Run ``n`` lockstep ticks of the arrays ``a`` from tick ``k0`` into ``log``.

    Split at every injected SIGINT/SIGTERM onset: the real signal is sent to this
    process with the kill-word handler installed, as an operator's Ctrl-C would be.
    Returns the log rows written.
    """
    onsets = [(t, c) for t, c in signal_onsets(a["sched"]) if k0 <= t < k0 + n]
    if not onsets:
        return run_lockstep(k0, n, a["dt"], a["mode"], *(a[name] for name in _ARGS), log)
    restore = install_kill_signals(a["si"])
    try:
        k = k0
        for onset, code in onsets:
            run_lockstep(k, onset - k, a["dt"], a["mode"], *(a[name] for name in _ARGS), log)
            os.kill(os.getpid(), signal.SIGINT if code == KILL_SIGINT else signal.SIGTERM)
            k = onset
        return run_lockstep(k, k0 + n - k, a["dt"], a["mode"], *(a[name] for name in _ARGS),
                            log)
    finally:
        restore()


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
        duration_s: float | None = None, injections: list[str] | tuple[str, ...] = ()
        ) -> FlightResult:
    """Fly one lockstep flight; ``estimates`` are the initial adaptive estimates (or None)."""
    jit_s = warm_up(cfg, flight)
    unknowns = unknowns_from_config(cfg)
    a = build(cfg, flight, unknowns, estimates, injections)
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
    cutoff = cutoff_dict(a["ss"], dt)
    sf = cfg["safety"]
    within = int(round(sf["outputs_safe_s"] / dt))
    safe_v = sf["outputs_safe_V"] if a["mode"] == MODE_VOLTS else 0.0
    world_safe = None
    if a["mon"][0] >= 0:  # a cut-off happened, or the runtime died (sigkill)
        if cutoff is None:  # the runtime died: only the amplifier's watchdog can act
            amp = cfg["amplifier"]
            within = int(round((amp["watchdog_timeout_s"] + cfg["drive"]["bias_V"]
                                / amp["watchdog_ramp_V_per_s"]) / dt)) + 2
        world_safe = outputs_safe(a["mon"], within, safe_v)
        world_safe["within_ticks"] = within
    if cutoff is not None:
        cutoff.update(attribute(a["sched"], cutoff["cause"], cutoff["tick"]) or {})
        cutoff.update(world_safe or {"outputs_safe": None})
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
        "faults": [{"fault": f, "onset_tick": k, "t_s": k * dt}
                   for f, k in injected(a["sched"])],
        "world_outputs_safe": world_safe,
    }
    return FlightResult(rows=rows, summary=summary)

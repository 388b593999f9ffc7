"""Lockstep flights: build every array from config + flight, warm the JIT, run, summarise.

Lockstep is deterministic and faster than real time: one process, the plant
advanced by dt each tick, the Vicon emulator on its own seeded schedule, the same
compiled runtime tick as the real-time rig. Same config + seed + initial estimates
give a bit-identical log (compare ``digest``).

With a backend whose hardware is a board of its own (``DacDriver.sim_board``; the
``can`` backend: ``dac.backend = "can"``) the DAC codes reach the world through that
board's simulation (``firmware_sim.can_board``, on a python-can ``virtual`` bus of its
own): the kernel publishes the waveform parameters into the driver's parameter ring,
the driver's drain (``poll``) sends the newest one every ``every_ticks`` (1 ms), the
board validates it, synthesises the 10 kHz waveform and writes its own ring, which the
world reads. That stays deterministic: no threads; per tick the board synthesises the
sample of that tick and then the kernel runs it (the world samples the newest DAC
sample each tick, so the board must not run ahead of it), and the drain runs between
chunks (``run_with_board``).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from drivers.dac import ring as dac_ring
from drivers.dac.drive_signal import ACT_VOLTS, DriveParams
from drivers.dac.loopback import LoopbackDac
from drivers.mocap import vicon_wire
from firmware_sim.amplifier import AS_TRIPPED
from firmware_sim.plant import RobotUnknowns, unknowns_from_config
from firmware_sim.safe_monitor import outputs_safe, safe_within_ticks
from firmware_sim.vicon_emulator import stats_dict
from hil.core.config import RigConfig, validate
from hil.core.faultspec import FaultDefaults, check_within, injected, parse_injections
from hil.rig.assembly import (
    build_runtime,
    build_world,
    flight_ticks,
    lockstep_world,
    starts_on_ground,
)
from hil.rig.can_rig import board_airborne
from hil.rig.fault_expectations import attribute
from hil.rig.rig import open_driver
from hil.rig.rig_loop import CTL_POST_LEFT, CTL_ROWS, Stages, new_loop_control, rig_loop
from hil.runtime import flightlog
from hil.runtime.control.layout import estimates_dict
from hil.runtime.fault_hooks import signal_onsets
from hil.runtime.flight import Flight
from hil.runtime.flightlog import L_POS, L_REF
from hil.runtime.safety import (
    KILL_SIGINT,
    cutoff_dict,
    install_kill_signals,
    safety_inputs,
    split_touchdown,
)
from hil.runtime.tick import RT_DAC_REFUSED, runtime_bundle

_warm = {"done": False, "seconds": 0.0}


@dataclass
class FlightResult:
    """Everything a flight produced: the log rows and the summary figures."""

    rows: np.ndarray
    summary: dict[str, Any]


def open_dac(cfg: RigConfig):
    """The configured DAC driver (configured, armed), the ring the world reads, the board.

    A backend with a simulated board (``DacDriver.sim_board``): the world reads the
    board's ring (lockstep: no threads, see ``run_with_board``); else the driver's own
    endpoint, or a silent ring for a dry-run backend. The board is None without one.
    Created where every rig creates it (``hil.rig.rig.open_driver``, which also refuses
    a configuration the backend cannot run).
    """
    drv, board, endpoint = open_driver(cfg, "lockstep")
    try:
        drv.configure()
        DriveParams.from_config(cfg).check_dac(drv.capabilities)
        drv.arm()
    except BaseException:
        drv.close()
        if board is not None:
            board.close()
        raise
    if board is not None:
        return drv, board.out_buf, board
    caps = drv.capabilities
    world_ring = endpoint.buf if endpoint is not None else dac_ring.new_ring(
        caps.channels, 4, caps.safe_codes)  # a dry-run backend: nothing reaches the world
    return drv, world_ring, None


def build(cfg: RigConfig, flight: Flight, unknowns: RobotUnknowns, estimates: dict | None,
          injections: list[str] | tuple[str, ...] = (), duration_s: float | None = None,
          record_datagrams: int = 0) -> dict:
    """Every array of one lockstep flight, at t = 0 (airborne at the first waypoint).

    ``injections`` are ``--inject FAULT@T_S`` specs (hil.core.faultspec);
    ``record_datagrams`` (at most 100000) the accepted datagrams to keep in ``a["dgram_rec"]``,
    as a real-time flight records them for replay.
    """
    drv, world_ring, board = open_dac(cfg)
    try:
        a = build_runtime(cfg, flight, estimates, drv.out_buf, drv.param_buf,
                          duration_s=duration_s)
        world = build_world(cfg, flight, unknowns, estimates, world_ring)
        if clash := sorted(a.keys() & world.keys()):  # one dict: a shared name is a lost array
            raise RuntimeError(f"the runtime and the world both name {clash}")
        a.update(world)
        if board is not None:
            board_airborne(board, a["dstate"], drv.param_buf)
    except BaseException:
        close_dac(drv, board)
        raise
    dt = cfg["sim"]["dt_s"]
    sched = parse_injections(list(injections), dt, FaultDefaults.from_config(cfg))
    # the compiled loop's bundles, built once: they hold the dict's own arrays, which
    # no one replaces during a flight (chunks can be 1 ms of flight apart)
    world = lockstep_world(cfg, a, a["dgram"], sched, record_datagrams,
                           drv.host_pause_tolerance_s())
    a.update(
        driver=drv, board=board, si=safety_inputs(), sched=sched, mon=world.mon,
        ov=world.ov, post_ticks=int(round(cfg["safety"]["post_cutoff_s"] / dt)),
        loop_ctl=new_loop_control(), dgram_rec=world.rec,
    )
    a["bundles"] = (runtime_bundle(a), world, (a["coef"], a["knots"], a["k_start"]))
    return a


def close_dac(drv, board=None) -> None:
    """Outputs safe, the driver closed, then its simulated board (if any)."""
    drv.safe()
    drv.close()
    if board is not None:
        board.close()


def _step(a: dict, k0: int, n: int, log: np.ndarray) -> int:
    R, world, ref = a["bundles"]
    return rig_loop((k0, n, a["post_ticks"]), a["loop_ctl"], R, ref, (log, a["px"]),
                    *Stages(world=world, sched=a["sched"]))


def run(a: dict, k0: int, n: int, log: np.ndarray) -> int:
    """Run ``n`` lockstep ticks of the arrays ``a`` from tick ``k0`` into ``log``.

    Split at every injected SIGINT/SIGTERM onset: the real signal is sent to this
    process with the kill-word handler installed, as an operator's Ctrl-C would be.
    Returns the log rows written. (Flights through a simulated board go through
    ``run_with_board``, which calls this one tick at a time.)
    """
    onsets = [(t, c) for t, c in signal_onsets(a["sched"]) if k0 <= t < k0 + n]
    if not onsets:
        return _step(a, k0, n, log)
    restore = install_kill_signals(a["si"])
    try:
        k = k0
        for onset, code in onsets:
            _step(a, k, onset - k, log)
            os.kill(os.getpid(), signal.SIGINT if code == KILL_SIGINT else signal.SIGTERM)
            k = onset
        return _step(a, k, k0 + n - k, log)
    finally:
        restore()


def run_paced(a: dict, n: int, log: np.ndarray, pace: Callable[[np.ndarray, int], None],
              every: int) -> int:
    """``run`` in chunks of ``every`` ticks, ``pace(log, rows)`` after each; stops when
    the kernel is done (log full, or the post-cut-off ticks run). Rows written."""
    ctl, k = a["loop_ctl"], 0
    every = max(1, int(every))
    while k < n:
        m = min(every, n - k)
        run(a, k, m, log)
        k += m
        rows = int(ctl[CTL_ROWS])
        if ctl[CTL_POST_LEFT] == 0 or rows >= log.shape[0]:
            return rows
        pace(log, rows)
    return int(ctl[CTL_ROWS])


def _pacing_hook(chunk_hook, pace, log: np.ndarray, every: int):
    """A board flight's chunk hook that also paces every ``every`` ticks."""
    due = [max(1, int(every))]

    def hook(a: dict, k: int) -> None:
        if chunk_hook is not None:
            chunk_hook(a, k)
        rows = int(a["loop_ctl"][CTL_ROWS])
        if rows >= due[0]:
            pace(log, rows)
            due[0] = rows + max(1, int(every))

    return hook


def run_with_board(a: dict, k0: int, n: int, log: np.ndarray,
                   chunk_hook: Callable[[dict, int], None] | None = None) -> int:
    """Lockstep through the backend's simulated board: ``n`` ticks from ``k0``.

    Per tick: the board takes what is on its link and synthesises that tick's sample,
    then the kernel runs the tick (the world reads the board's ring); after every
    ``driver.every_ticks`` (``can``: the setpoint period, ``can.rate_hz``, 10 ticks =
    1 ms by default) the driver's drain polls (board frames in, the newest setpoint out).
    So a setpoint the tick publishes at the end of a chunk reaches the board at the
    start of the next one. ``chunk_hook(a, k)`` runs before each chunk (tests use it to
    put error frames on the bus). Stops early when the kernel is done (log full, or
    the post-cut-off ticks run). Returns rows written.
    """
    drv, board, ctl = a["driver"], a["board"], a["loop_ctl"]
    chunk = drv.every_ticks
    k, end = k0, k0 + n
    while k < end:
        if chunk_hook is not None:
            chunk_hook(a, k)
        for _ in range(min(chunk, end - k)):
            board.step(1)
            run(a, k, 1, log)
            k += 1
            if ctl[CTL_POST_LEFT] == 0 or ctl[CTL_ROWS] >= log.shape[0]:
                return int(ctl[CTL_ROWS])
        drv.poll()
    return int(ctl[CTL_ROWS])


def warm_up(cfg: RigConfig, flight: Flight) -> float:
    """Compile (or load from cache) the kernel once per process; returns seconds spent."""
    if not _warm["done"]:
        t0 = time.perf_counter()
        for actuators in ("wrench", "volts"):
            # the kernel's types do not depend on the backend: compile on loopback
            c = cfg.replace({"sim.actuators": actuators, "dac.backend": LoopbackDac.name})
            a = build(c, flight, unknowns_from_config(c), None)
            run(a, 0, 2, np.zeros((2, flightlog.LOG_N)))
            a["driver"].close()
        _warm["seconds"] = time.perf_counter() - t0
        _warm["done"] = True
    return _warm["seconds"]


def eval_window(flight: Flight, sim_s: float) -> tuple[float, float]:
    """The RMS window: the flight's (its manoeuvre +- 0.5 s), cut at a shorter
    ``--duration``, or stretched over the held last waypoint of a longer one."""
    w0, w1 = flight.eval_window_s
    if sim_s > flight.duration_s:
        return (w0, sim_s)
    return (w0, min(w1, sim_s))


@njit(cache=True)
def _window_errors(rows: np.ndarray, a: int, b: int, out: np.ndarray) -> None:
    """Sum of squared error per axis into out[0:3], max error norm into out[3], over
    rows a..b; one pass, in the order numpy's mean(axis=0) and norm(axis=1) take them,
    so the figures are bit for bit what they were."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    mx = -1.0
    for i in range(a, b):
        e0 = rows[i, L_POS] - rows[i, L_REF]
        e1 = rows[i, L_POS + 1] - rows[i, L_REF + 1]
        e2 = rows[i, L_POS + 2] - rows[i, L_REF + 2]
        s0 += e0 * e0
        s1 += e1 * e1
        s2 += e2 * e2
        nrm = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if nrm > mx or np.isnan(nrm):
            mx = nrm
    out[0] = s0
    out[1] = s1
    out[2] = s2
    out[3] = mx


def rms_in_window(rows: np.ndarray, window: tuple[float, float]) -> tuple[np.ndarray, float]:
    """RMS (per axis) and max of the true position error inside the evaluation window."""
    # the log's t rises tick by tick, so the window is one block of rows, found by
    # bisection (a 5 s log is 20 MB: a pass over it costs milliseconds)
    t = rows[:, flightlog.L_T]
    a = int(np.searchsorted(t, window[0], side="left"))
    b = int(np.searchsorted(t, window[1], side="right"))
    if b <= a:
        return np.full(3, np.nan), float("nan")
    out = np.zeros(4)
    _window_errors(np.ascontiguousarray(rows), a, b, out)
    return np.sqrt(out[:3] / (b - a)), float(out[3])


def fly(cfg: RigConfig, flight: Flight, estimates: dict | None = None,
        duration_s: float | None = None, injections: list[str] | tuple[str, ...] = (),
        chunk_hook: Callable[[dict, int], None] | None = None,
        sha256: bool = True,
        pace: Callable[[np.ndarray, int], None] | None = None,
        pace_ticks: int = 0) -> FlightResult:
    """Fly one lockstep flight; ``estimates`` are the initial adaptive estimates (or None).

    ``sha256`` False leaves the summary's ``digest`` None (a sweep identifies its runs'
    outputs by ``log_hash64``, a seventh of the cost).

    ``chunk_hook``: through a simulated board (the ``can`` backend), called before every
    drain period's chunk (``run_with_board``).

    ``pace(log, rows)``: called after every ``pace_ticks`` ticks with the rows written so
    far (the live scope's wall-clock pacing, ``hil.scope.live.WallPacer``); the flight's
    rows are the same as without it (the kernel resumes where it stopped).
    """
    sim_s = flight.duration_s if duration_s is None else float(duration_s)
    n = flight_ticks(cfg, flight, duration_s)
    check_within(parse_injections(list(injections), cfg["sim"]["dt_s"],
                                  FaultDefaults.from_config(cfg)), n, cfg["sim"]["dt_s"])
    jit_s = warm_up(cfg, flight)
    unknowns = unknowns_from_config(cfg)
    a = build(cfg, flight, unknowns, estimates, injections, duration_s)
    dt = a["dt"]
    log = np.zeros((n, flightlog.LOG_N))
    t0 = time.perf_counter()
    try:
        if a["board"] is not None:
            hook = chunk_hook if pace is None else _pacing_hook(chunk_hook, pace, log,
                                                                pace_ticks)
            done = run_with_board(a, 0, n, log, hook)
        elif pace is not None:
            done = run_paced(a, n, log, pace, pace_ticks)
        else:
            done = run(a, 0, n, log)
        if pace is not None:
            pace(log, done)
    finally:
        link = None
        if a["board"] is not None:
            a["driver"].poll()  # the board's last frames (a fault it reported)
            link = {"driver": a["driver"].counters(), "board": a["board"].counters()}
        close_dac(a["driver"], a["board"])
    wall = time.perf_counter() - t0
    rows = log[:done]
    window = eval_window(flight, sim_s)
    rms, max_err = rms_in_window(rows, window)
    cutoff, landed = split_touchdown(cutoff_dict(a["ss"], dt))
    sf = cfg["safety"]
    safe_v = sf["outputs_safe_V"] if a["mode"] == ACT_VOLTS else 0.0
    world_safe = None
    if a["mon"][0] >= 0:  # a cut-off happened, or the runtime died (sigkill)
        # died: only the amplifier's watchdog can act; tripped: its ramp does
        within = safe_within_ticks(cfg, amp_tripped=a["ast"][AS_TRIPPED] != 0,
                                   runtime_dead=cutoff is None and landed is None)
        world_safe = outputs_safe(a["mon"], within, safe_v)
        world_safe["within_ticks"] = within
    if landed is not None:
        landed.update(world_safe or {"outputs_safe": None})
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
        "start": ("on the ground" if starts_on_ground(cfg, flight)
                  else "airborne at the first waypoint (simulation only)"),
        "rms_cm": {ax: float(v * 100.0) for ax, v in zip("xyz", rms, strict=True)},
        "max_err_cm": max_err * 100.0,
        "eval_window_s": list(window),
        "paper_rms_cm": (dict(zip("xyz", flight.paper_rms_cm, strict=True))
                         if flight.paper_rms_cm else None),
        "cutoff": cutoff,
        "landed": landed,
        "ticks": int(done),
        "sim_s": done * dt,
        "wall_s": wall,
        "rtf": (done * dt) / wall if wall > 0 else float("inf"),
        "jit_s": jit_s,
        "digest": flightlog.digest(rows) if sha256 else None,
        "log_hash64": flightlog.log_hash64(rows),
        "estimates": estimates_dict(a["cs"]),
        "initial_estimates": estimates,
        "truth": unknowns.as_dict(),
        "vicon": {"receiver": vicon_wire.counter_summary(a["vcount"]),
                  "emulator": stats_dict(a["emu"])},
        "dac_refused": int(a["rt"][RT_DAC_REFUSED]),
        "faults": [{"fault": f, "onset_tick": k, "t_s": k * dt}
                   for f, k in injected(a["sched"])],
        "world_outputs_safe": world_safe,
        "dac": cfg["dac"]["backend"],
    }
    if link is not None:  # the driver-board link's counters, under the backend's name
        summary[a["driver"].name] = link
    return FlightResult(rows=rows, summary=summary)


def lockstep_envelope(cfg: RigConfig, flight: Flight, seeds: range | list[int],
                      duration_s: float | None = None) -> dict[str, float]:
    """The worst RMS per axis (cm) of ``flight`` flown in lockstep once per noise seed.

    Why: a real-time flight meets the same seeded noise on other ticks (a pose that
    arrives a tick later shifts every sample after it), so it is one more realisation
    of the noise, and is judged against the spread of realisations, not one of them.
    """
    worst = {ax: 0.0 for ax in "xyz"}
    for seed in seeds:
        c = validate(cfg).replace({"sim.seed": int(seed)})
        s = fly(c, flight, None, duration_s=duration_s, sha256=False).summary
        rms = [float(s["rms_cm"][ax]) for ax in "xyz"]
        if s["cutoff"] is not None or not np.all(np.isfinite(rms)):
            raise ValueError(f"lockstep seed {seed}: no RMS to judge by (cut-off "
                             f"{s['cutoff']}, window {s['eval_window_s']} s)")
        for ax, v in zip("xyz", rms, strict=True):
            worst[ax] = max(worst[ax], v)
    return worst

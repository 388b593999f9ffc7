"""Real-time HIL flights: the runtime paced at 10 kHz against the loopback world process.

``fly_realtime`` flies one flight on a ``hil.rig.rig.Rig``:

1. configure: the runtime (same ``hil.rig.assembly`` as lockstep), a shared-memory
   loopback DAC ring, a UDP socket on loopback for the Vicon stream, the world's
   shared memory;
2. SIGINT/SIGTERM handlers installed, then activate: ``python -m hil.rig.world``
   (plant + amplifier + Vicon emulator) started and waited for until it has compiled
   and is ready, the pre-flight check run (a signal meanwhile: ``FlightStopped``);
3. arms, picks t0 on CLOCK_MONOTONIC, runs the compiled loop ``hil.rig.rig_loop.rig_loop``
   on its own thread under the pacing settings (affinity, SCHED_FIFO, mlockall, GC
   frozen when configured), while the main thread handles SIGINT/SIGTERM;
4. on every exit path (end of flight, cut-off, signal, exception) deactivates: the
   outputs safe, the world's confirmation, the world process stopped and waited for;
   the rig's cleanup then frees every segment;
5. scores the flight from the world's truth and reports the timing histograms.

Every accepted datagram is recorded with its tick, so ``hil-replay`` can re-run the
flight offline and reproduce the outputs bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac.base import DacCapabilities
from drivers.dac.device_io import DeviceIO, device_io_none
from firmware_sim.plant import unknowns_from_config
from firmware_sim.safe_monitor import safe_within_ticks
from hil.core import histogram, jsonsafe
from hil.core.config import RigConfig
from hil.core.faultspec import (
    FAULT_KIND,
    FS_ONSET,
    FaultDefaults,
    check_within,
    injected,
    new_schedule,
    parse_injections,
)
from hil.core.files import atomic_output, read_text
from hil.core.net import allowlist_array, udp_socket
from hil.core.overload import overload_new, overload_start, overload_summary
from hil.core.sched import read_rt_throttling, throttle_warning
from hil.rig.assembly import build_runtime, flight_ticks
from hil.rig.fault_expectations import attribute
from hil.rig.loop_stages import Clock, Net, Pacing, ReplayRecord, Timing, new_replay_record
from hil.rig.placement import plan as placement_plan
from hil.rig.rig import WORLDS, Rig, RigError, RigState
from hil.rig.rig_loop import (
    CTL_CUT_NS,
    CTL_K,
    CTL_N_EV,
    CTL_N_REC,
    CTL_REC_FULL,
    CTL_ROWS,
    CTL_RX,
    CTL_RX_DENIED,
    CTL_STOP,
    CTL_TICKS,
    Stages,
    new_loop_control,
    rig_loop,
)
from hil.rig.world import (
    SEND_TAB,
    TR_POS,
    TR_TRIPPED,
    TR_U,
    TR_VAMP,
    WC_EMPTY,
    WC_MAX_LATE,
    WC_SENT,
    WC_TICKS,
)
from hil.rig.world_watch import WorldWatch, lag_summary, world_watch_off
from hil.runtime import flightlog
from hil.runtime.control.layout import estimates_dict
from hil.runtime.flight import Flight
from hil.runtime.safety import (
    KILL_SIGINT,
    KILL_SIGTERM,
    SI_KILL,
    cutoff_dict,
    safety_inputs,
    split_touchdown,
)
from hil.runtime.tick import runtime_bundle

AFTER_CUT_S = 0.06  # keep ticking after a cut-off while the bias ramps down (50 ms)


RealtimeError = RigError  # the rig could not be brought up (world did not start, ...)


class FlightStopped(RuntimeError):
    """SIGINT/SIGTERM came before the arm (world start-up, pre-flight check): nothing was
    driven, so there is no flight to finish; the rig is taken down and this is raised."""

    def __init__(self, signal_name: str, world_pid: int | None) -> None:
        super().__init__(f"stopped by {signal_name} before arming (outputs never driven)")
        self.signal = signal_name
        self.world_pid = world_pid


@dataclass
class RealtimeResult:
    rows: np.ndarray
    summary: dict[str, Any]
    recording: dict[str, np.ndarray]
    truth: np.ndarray  # the world's record per tick (hil.rig.world TR_* columns)


def _loop_args(r: dict, sock, allow, ctl, log, rec: ReplayRecord, h, ov, n_ticks, period, t0,
               strategy, margin, after_cut, sched, watch: WorldWatch, device: DeviceIO):
    """``rig_loop``'s arguments for a real-time flight: paced, the socket, recorded for
    replay, the fault schedule, the world process's lag judged (``watch``; off without
    one), the card the loop writes (``device``; none for a ring-drained backend); no
    world, player or host stage. The runtime does not know the true state:
    the truth columns log zeros."""
    net = Net(sock.fileno(), r["dgram"], np.zeros(16, np.uint8), np.zeros(1, np.uint32), allow)
    clock = Clock(Pacing(period, t0, strategy, margin),
                  Timing(h["wake"], h["tet"], h["age"], ov, watch), device)
    return ((0, n_ticks, after_cut), ctl, runtime_bundle(r), (r["coef"], r["knots"], 0),
            (log, np.zeros(32)), *Stages(clock=clock, net=net, rec=rec, sched=sched))


def warm_up(cfg: RigConfig, flight: Flight) -> float:
    """Compile (or load from the cache) the real-time loop; seconds spent."""
    t0 = time.perf_counter()
    # everything the loop thread calls compiled, not only the loop: a function first
    # compiled there (overload_start, 150 ms after a source change) made the first
    # flight after an install start 130 ms late and cut off (overload, at t=0)
    overload_start(overload_new("count"), 0, 100_000)
    drv = dac_registry.create("null", capabilities=DacCapabilities.from_section(cfg["dac"]))
    drv.configure()
    r = build_runtime(cfg, flight, None, drv.out_buf)
    r["si"] = safety_inputs()
    with contextlib.closing(udp_socket("127.0.0.1", 0)) as sock:
        rec = _recording(1, 8)
        h = {k: histogram.hist_new() for k in ("wake", "tet", "age")}
        rig_loop(*_loop_args(r, sock, allowlist_array("127.0.0.1"), new_loop_control(),
                            np.zeros((1, flightlog.LOG_N)), rec, h, overload_new("count"), 0,
                            100_000, 0, 2, 0, 0, new_schedule(cfg["sim"]["dt_s"],
                                                                FaultDefaults.from_config(cfg)),
                            world_watch_off(), device_io_none()))
    drv.close()
    return time.perf_counter() - t0


def _signal_faults(sched: np.ndarray) -> list[tuple[int, int]]:
    """(onset tick, signal number) of the injected sigterm/sigint/sigkill."""
    out = []
    for name, sig in (("sigterm", signal.SIGTERM), ("sigint", signal.SIGINT),
                      ("sigkill", signal.SIGKILL)):
        on = sched[FS_ONSET + FAULT_KIND[name]]
        if on >= 0:
            out.append((int(on), sig))
    return out


def pose_to_drive(frames: np.ndarray, dac_ns: np.ndarray, sendtab: np.ndarray) -> dict:
    """Emulator sendto -> the DAC write that used the pose, in us (both CLOCK_MONOTONIC)."""
    sent = sendtab[frames % SEND_TAB]
    ok = (dac_ns > 0) & (sent > 0) & (dac_ns >= sent)
    lat = (dac_ns[ok] - sent[ok]) / 1e3
    if len(lat) == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None, "count": 0}
    p = np.percentile(lat, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]),
            "max": float(lat.max()), "count": int(len(lat))}


def _safe_after_cut(cfg: RigConfig, truth: np.ndarray, cut_tick: int) -> dict:
    """From the world's record: did every amplifier output go below the threshold within
    ``outputs_safe_s`` of the cut-off (the amplifier's own ramp, if it had tripped) and
    stay there?"""
    thr = float(cfg["safety"]["outputs_safe_V"])
    # tripped by the cut-off's tick or while the drive was still ramping down
    near = truth[cut_tick:cut_tick + safe_within_ticks(cfg), TR_TRIPPED]
    within = safe_within_ticks(cfg, amp_tripped=bool(np.any(near > 0)))
    v = np.abs(truth[cut_tick:, TR_VAMP:TR_VAMP + 3]) if cut_tick < len(truth) else None
    if v is None or len(v) == 0 or np.isnan(v).all():
        return {"outputs_safe": None, "safe_after_ticks": None}
    high = np.nonzero(np.any(~(v < thr), axis=1))[0]
    after = int(high[-1]) + 1 if len(high) else 0
    return {"outputs_safe": bool(after < len(v) and after <= within),
            "safe_after_ticks": after if after < len(v) else None}


def measure_closed_loop(cfg: RigConfig, flight_name: str = "hover", step_m: float = 0.005,
                        onset_s: float = 1.5, progress=None) -> dict:
    """Closed-loop latency of the rig: a step in what the cameras see -> the actuators.

    The world shifts the measured x position by ``step_m`` at ``onset_s`` (a marker
    jump: ``teleport`` with a small offset); the pitch torque the robot's actuators
    produce (recovered from the amplifier volts, as the robot feels it) responds after
    camera latency, UDP, estimator, controller, drive synthesis, the DAC ring, the
    amplifier and the per-wingbeat recovery. Reported: the time from the step to the
    first tick where that torque leaves its pre-step band (mean +- 8 sigma over 0.5 s).
    """
    from hil.runtime.flight import load_flight

    flight = load_flight(flight_name)
    res = fly_realtime(cfg, flight, None, duration_s=onset_s + 0.5, progress=progress,
                       injections=[f"teleport@{onset_s}:offset={step_m},0,0"])
    truth = res.truth
    dt = cfg["sim"]["dt_s"]
    k0 = int(round(onset_s / dt))
    tau = truth[:, TR_U + 2]
    pre = tau[k0 - int(0.5 / dt):k0]
    mu, sd = float(np.mean(pre)), float(np.std(pre))
    band = 8.0 * sd + 1e-12
    post = np.nonzero(np.abs(tau[k0:] - mu) > band)[0]
    lat = float(post[0] * dt * 1e3) if len(post) else None
    return {"closed_loop_ms": lat, "step_m": step_m, "band_N_m": band,
            "pre_sigma_N_m": sd, "flight": flight_name, "cutoff": res.summary["cutoff"]}


def _recording(n_ticks: int, rate_per_tick: float, max_len: int = 2048) -> ReplayRecord:
    return new_replay_record(int(n_ticks * rate_per_tick) + 64, max_len)


def fly_realtime(cfg: RigConfig, flight: Flight, estimates: dict | None = None,
                 duration_s: float | None = None, world: str = "loopback",
                 progress=None, stop_event: threading.Event | None = None,
                 injections: list[str] | tuple[str, ...] = (),
                 world_report_path: str | Path | None = None,
                 pending_signal: Callable[[], str | None] | None = None,
                 watch_rows: Callable[[np.ndarray, int], None] | None = None
                 ) -> RealtimeResult:
    """Fly ``flight`` in real time; see the module docstring for the sequence.

    ``pending_signal`` reports a SIGINT/SIGTERM the caller caught before this flight
    could take over the handlers (during the JIT warm-up): it becomes a kill the first
    tick latches, so the operator's stop is never lost and never flies.

    ``injections`` are ``--inject FAULT@T_S`` specs: the world applies the pose, plant
    and network faults, the runtime loop the stall and the driver error, and a timer
    sends this process the real SIGTERM/SIGINT/SIGKILL at its onset.

    ``watch_rows(log, rows)``: told every 50 ms, on this (the main) thread, how many log
    rows the loop has finished (the live scope's feed; it reads them on its own thread).
    """
    if world not in WORLDS:
        raise RealtimeError(f"unknown world {world!r}; use loopback or none")
    if cfg["sim"]["actuators"] != "volts":
        raise RealtimeError("real time runs the voltage path (sim.actuators = \"volts\")")
    say = progress or (lambda m: None)
    dt = cfg["sim"]["dt_s"]
    period = int(round(dt * 1e9))
    sim_s = flight.duration_s if duration_s is None else float(duration_s)
    n_ticks = flight_ticks(cfg, flight, duration_s)
    after_cut = int(round(AFTER_CUT_S / dt))
    placement_plan(cfg["executive"])  # a bad executive.cpus fails before the warm-up
    sched = parse_injections(list(injections), dt, FaultDefaults.from_config(cfg))
    check_within(sched, n_ticks, dt)
    jit_s = warm_up(cfg, flight)

    with Rig(cfg, world, progress=say, world_report=world_report_path) as rig:
        # the truth record's size is checked there, before anything of this size exists
        rig.configure(flight, estimates, duration_s=sim_s, sched=sched,
                      truth_rows=n_ticks + after_cut + 600)
        r, ov = rig.r, rig.ov
        vic = cfg["vicon"]
        ctl = new_loop_control()
        log = np.zeros((n_ticks + after_cut + 8, flightlog.LOG_N))
        rec = _recording(n_ticks + after_cut, 2.0 * vic["rate_hz"] * dt)
        hists = {k: histogram.hist_new() for k in ("wake", "tet", "age")}
        timers: list[threading.Timer] = []
        loop_result: dict[str, Any] = {}
        old_handlers = {}

        def on_signal(signum, frame):  # main thread: a kill the next tick latches (and logs)
            if r["si"][SI_KILL] == 0:
                r["si"][SI_KILL] = KILL_SIGINT if signum == signal.SIGINT else KILL_SIGTERM
            loop_result.setdefault("signal", signal.Signals(signum).name)

        def stopped_before_arming() -> None:
            if "signal" in loop_result:
                raise FlightStopped(loop_result["signal"], rig.world_pid)

        def stop_loop() -> None:  # after the outputs are safe (Rig.deactivate)
            for tm in timers:
                tm.cancel()
            ctl[CTL_STOP] = 1
            for sig, h in old_handlers.items():
                signal.signal(sig, h)

        try:
            # before the world starts: a signal while it starts or while the pre-flight
            # check runs is a kill the first tick latches (outputs never driven), not the
            # default action that would skip every clean-up
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(ValueError):  # not the main thread: caller handles it
                    old_handlers[sig] = signal.signal(sig, on_signal)
            if pending_signal is not None and (early := pending_signal()):
                on_signal(signal.Signals[early], None)
            rig.activate(interrupt=stopped_before_arming)  # PreflightRefused: the rig cleans up
            plan = rig.plan
            strategy, margin = plan.strategy_code, plan.margin_ns
            sock, allow = rig.sock, rig.allow
            watch = rig.world_watch()
            device = rig.driver.device_io()
            rig.arm()
            say(f"flying {flight.name} for {sim_s:.1f} s in real time ...")

            def body(t0: int) -> None:
                overload_start(ov, t0, period)  # a late first tick is a hold from t0
                loop_result["rows"] = rig_loop(*_loop_args(
                    r, sock, allow, ctl, log, rec, hists, ov, n_ticks, period, t0, strategy,
                    margin, after_cut, sched, watch, device))

            wall0 = time.perf_counter()
            th = rig.start_loop(body, "hil-rt-loop")
            t0 = rig.wait_started()
            for onset, signum in _signal_faults(sched):
                delay = (t0 + onset * period - time.monotonic_ns()) / 1e9
                tm = threading.Timer(max(0.0, delay), os.kill, (os.getpid(), signum))
                tm.daemon = True
                tm.start()
                timers.append(tm)
            while th.is_alive():
                th.join(0.05)
                if watch_rows is not None:
                    watch_rows(log, int(ctl[CTL_ROWS]))
                if stop_event is not None and stop_event.is_set():
                    ctl[CTL_STOP] = 1
                if (code := rig.world_exited()) is not None and "world_died" not in loop_result:
                    loop_result["world_died"] = code
            wall = time.perf_counter() - wall0
        finally:
            # every exit path: outputs safe first, then prove it from the world's side
            if rig.state is RigState.ACTIVE:
                rig.deactivate(stop_loop)
            else:
                stop_loop()

        if rig.loop_error is not None:
            raise rig.loop_error
        n_rows = int(loop_result.get("rows", ctl[CTL_TICKS]))
        rows = log[:n_rows]
        if watch_rows is not None:
            watch_rows(log, n_rows)
        wc = rig.wc
        truth_np = np.array(rig.truth[: max(int(wc[WC_TICKS]), 0)])
        world_counts = {"ticks": int(wc[WC_TICKS]), "empty_reads": int(wc[WC_EMPTY]),
                        "sent": int(wc[WC_SENT]), "max_late_ms": int(wc[WC_MAX_LATE]) / 1e6,
                        "pid": rig.world_pid,
                        "lag": lag_summary(watch.state, dt) if rig.world == "loopback" else None}
        send_np = np.array(rig.sendtab)
        wc = None  # no view into a segment outlives the rig's cleanup
    summary = _summary(cfg, flight, r, rows, truth_np, ctl, hists, ov, rig.setup_report,
                       jit_s, wall, sim_s, rig.outputs_safe, world_counts, loop_result,
                       estimates, plan)
    summary["dac"] = cfg["dac"]["backend"]
    if rig.link_counters is not None:  # the driver-board link, under the backend's name
        summary[cfg["dac"]["backend"]] = rig.link_counters
        # how long the link's own threads went unrun: a stall the board's watchdog sees
        summary["link_stall_ms"] = max(float(c.get("stall_ms") or 0.0)
                                       for c in rig.link_counters.values())
    n_rec, n_ev = int(ctl[CTL_N_REC]), int(ctl[CTL_N_EV])
    summary["pose_to_drive_us"] = pose_to_drive(rec.frame[:n_rec], rec.dac_ns[:n_rec],
                                                send_np)
    summary["faults"] = [{"fault": f, "onset_tick": k, "t_s": k * dt}
                         for f, k in injected(sched)]
    summary["world_report"] = rig.world_report
    if summary["cutoff"] is not None:
        summary["cutoff"].update(attribute(sched, summary["cutoff"]["cause"],
                                           summary["cutoff"]["tick"]) or {})
        # the world's tick at the latch's wall-clock time (a stalled tick k ends late)
        cut_world = int((ctl[CTL_CUT_NS] - rig.t0_ns) // period) if ctl[CTL_CUT_NS] else \
            summary["cutoff"]["tick"]
        summary["cutoff"]["world_tick"] = cut_world
        summary["cutoff"].update(_safe_after_cut(cfg, truth_np, max(0, cut_world)))
    recording = {"tick": rec.tick[:n_rec].copy(), "len": rec.len[:n_rec].copy(),
                 "bytes": rec.bytes[:n_rec, : int(rec.len[:n_rec].max(initial=0))].copy(),
                 "events": rec.events[:n_ev].copy()}
    return RealtimeResult(rows=rows, summary=summary, recording=recording, truth=truth_np)


def _summary(cfg, flight, r, rows, truth, ctl, hists, ov, setup_report, jit_s, wall, sim_s,
             safe_check, world_counts, loop_result, estimates, plan) -> dict[str, Any]:
    from hil.rig.lockstep import eval_window, rms_in_window

    dt = cfg["sim"]["dt_s"]
    rec = flightlog.as_records(rows) if len(rows) else None
    scored = rows.copy()
    if rec is not None and len(truth):
        # the runtime does not know the truth: score it with the world's record
        ticks = np.rint(rec["t"] / dt).astype(np.int64)
        ok = ticks < len(truth)
        pos = np.full((len(rows), 3), np.nan)
        pos[ok] = truth[ticks[ok], TR_POS:TR_POS + 3]
        srec = flightlog.as_records(scored)
        srec["pos"][:] = pos
    window = eval_window(flight, sim_s)
    rms, max_err = rms_in_window(scored, window) if len(rows) else (np.full(3, np.nan), np.nan)
    cutoff, landed = split_touchdown(cutoff_dict(r["ss"], dt))
    for end in (cutoff, landed):
        if end is not None:
            end["outputs_safe"] = safe_check
    dt_ns = int(round(dt * 1e9))
    ovs = overload_summary(ov, dt_ns)
    e = cfg["executive"]
    pacing = plan.pacing if plan is not None else None
    return {
        "flight": flight.name, "controller": cfg["controller"]["kind"], "mode": "realtime",
        "actuators": "volts", "world": "loopback" if len(truth) else "none",
        "seed": int(cfg["sim"]["seed"]), "robot_seed": int(cfg["sim"]["robot_seed"]),
        "robot": cfg["robot"]["name"],
        "rms_cm": {ax: float(v * 100.0) for ax, v in zip("xyz", rms, strict=True)},
        "max_err_cm": float(max_err * 100.0),
        "eval_window_s": list(window),
        "paper_rms_cm": (dict(zip("xyz", flight.paper_rms_cm, strict=True))
                         if flight.paper_rms_cm else None),
        "cutoff": cutoff, "landed": landed, "outputs_safe": safe_check,
        "ticks": int(len(rows)), "last_tick": int(ctl[CTL_K]),
        "overruns": int(ovs.get("overruns", 0)), "skipped": int(ovs.get("skipped", 0)),
        "overrun_fraction": float(ovs.get("overrun_fraction", 0.0)),
        "wake_us": histogram.summary(hists["wake"]), "tet_us": histogram.summary(hists["tet"]),
        "pose_age_us": histogram.summary(hists["age"]),
        "overload": ovs,
        "pacing": {"strategy": pacing.strategy if pacing else None,
                   "margin_us": pacing.margin_us if pacing else None,
                   "fifo_priority": pacing.fifo_priority if pacing else None,
                   "configured": {"strategy": e["strategy"], "margin_us": e["margin_us"],
                                  "fifo_priority": e["fifo_priority"]},
                   "placement": plan.placement.as_dict() if plan else None,
                   "mlockall": e["mlockall"], "gc_freeze": e["gc_freeze"],
                   "overload_policy": e["overload_policy"], "applied": setup_report,
                   "throttle_warning": throttle_warning(
                       read_rt_throttling(), bool(pacing and pacing.fifo_priority > 0),
                       pacing.strategy if pacing else "hybrid",
                       int((pacing.margin_us if pacing else 0) * 1000), dt_ns)},
        "preflight": plan.check.as_dict() if plan and plan.check else None,
        "datagrams": {"received": int(ctl[CTL_RX]), "denied_source": int(ctl[CTL_RX_DENIED]),
                      "recorded": int(ctl[CTL_N_REC]), "recorder_full": int(ctl[CTL_REC_FULL])},
        "world_process": world_counts,
        "signal": loop_result.get("signal"), "world_died": loop_result.get("world_died"),
        "sim_s": float(len(rows) * dt), "duration_s": float(sim_s), "wall_s": wall,
        "jit_s": jit_s,
        "digest": flightlog.digest(rows),
        "log_hash64": flightlog.log_hash64(rows),
        "estimates": estimates_dict(r["cs"]), "initial_estimates": estimates,
        "truth": unknowns_from_config(cfg).as_dict(),
    }


def save_recording(path: str | Path, cfg: RigConfig, flight: Flight, estimates: dict | None,
                   result: RealtimeResult, key: bytes | None = None) -> Path:
    """One file with everything replay needs: config, flight, rows, datagrams, events,
    sealed (format v3, ``hil.rig.recording_seal``): a sha256 over the arrays and the
    canonical metadata, stored in that form; signed with ``key`` (HMAC) when given."""
    from hil.rig.recording_seal import FORMAT_V3, canonical, digest_v3, sign

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"config": cfg, "flight": str(flight.source), "flight_name": flight.name,
            "flight_toml": read_text(flight.source, "flight"), "estimates": estimates,
            "summary": result.summary, "format": FORMAT_V3}
    arrays = (result.rows, result.recording["tick"], result.recording["len"],
              result.recording["bytes"], result.recording["events"])
    # what is hashed is what is stored: the canonical JSON reads back to the same bytes
    meta = json.loads(canonical(json.loads(json.dumps(meta, default=jsonsafe.default))))
    meta["sha256"] = digest_v3(arrays, meta)
    if key is not None:
        meta["hmac_sha256"] = sign(meta["sha256"], key)
    with atomic_output(p) as fh:  # whole or not at all (a full disk leaves nothing)
        np.savez(fh, rows=result.rows, rec_tick=result.recording["tick"],
                 rec_len=result.recording["len"], rec_bytes=result.recording["bytes"],
                 events=result.recording["events"], meta=np.frombuffer(canonical(meta),
                                                                       np.uint8))
    return p

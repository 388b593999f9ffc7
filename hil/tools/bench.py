"""``hil-bench`` measurements: kernel cost, pacing, pose->drive, closed loop, lockstep RTF.

Why one module: lab users compare our loop with their old rig, so every number must
be measured the same way on every machine, in one run, with its method stated next
to it. Each ``bench_*`` function returns a JSON-ready dict; ``hil.cli.bench`` only
sequences them, prints the table and writes the file.

Kernel cost (``bench_kernel``) is the heart of it. The tick measured is
``hil.runtime.tick.runtime_tick`` in volts mode (estimator, reference, controller, safety,
drive synthesis and the DAC write into an in-process armed loopback ring), fed with
recorded inputs: the parsed poses, at the ticks they were accepted, of a lockstep
hover (``record_kernel_inputs``). Parsing and the network are *not* in this number
(see ``benchmarks/bench_vicon_parse.py``). The reference implementation is the very
same source run by the interpreter: a subprocess with ``NUMBA_DISABLE_JIT=1``, where
numba hands back every ``@njit`` function undecorated, so it is plain Python on NumPy
arrays. There is no second code base that could drift, and the reference's output
rows, DAC codes and causes are compared bit for bit with the compiled run's.
"""

from __future__ import annotations

import inspect
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivers.dac.drive_signal import ACT_VOLTS
from hil.core.config import RigConfig
from hil.rig.loop_stages import ParsedPoses, new_playback
from hil.rig.rig_loop import UNBOUNDED, Stages, new_loop_control, rig_loop
from hil.runtime.tick import RT_FRAME, runtime_bundle

KERNEL_FLIGHT = "hover"
_REF_ENV = "NUMBA_DISABLE_JIT"
ROW_RTOL = 1e-9  # of each log column's largest magnitude; see TOLERANCE_WHY
TOLERANCE_WHY = (
    "DAC codes and causes must be identical; log rows agree to 1e-9 of each column's "
    "scale, not bit for bit, because numba compiles x**2 with an integer exponent to "
    "x*x while the interpreter calls libm pow(), which differs by 1 ulp for ~0.1 % "
    "of inputs (first seen in measured_thrust's sqrt(a0**2 + a1**2 + (a2 + g)**2)); "
    "the ulp then propagates through the filter and adaptation states (~1e-13 relative "
    "after 1 s), far below one DAC LSB (3 V / 65536)")

Progress = Callable[[str], None]


def _quiet(_msg: str) -> None:
    """Default progress sink: say nothing."""


# --------------------------------------------------------------------------- kernel


def kernel_config(overrides: list[str] | None = None) -> dict:
    """The default rig config in volts mode (the path the real-time rig runs)."""
    from hil.core.config import load_config

    return load_config(overrides=["sim.actuators=\"volts\"", *(overrides or [])])


def record_kernel_inputs(cfg: RigConfig, flight_name: str, n_ticks: int) -> dict[str, np.ndarray]:
    """Fly ``n_ticks`` of a lockstep flight one tick at a time and record its inputs.

    Per tick: the parsed pose the runtime held (``pose``, 12 floats), whether it was
    fresh this tick (``pose_new``), its frame number, and the lockstep log row (to
    check that playing the inputs back through the rig's loop gives the same outputs).
    Why lockstep: real poses from the closed loop (noise, the controller's own
    corrections, adaptation kicking in after 0.2 s), deterministic for a given seed.
    """
    from firmware_sim.plant import unknowns_from_config
    from hil.rig import lockstep
    from hil.runtime import flightlog
    from hil.runtime.flight import load_flight

    flight = load_flight(flight_name)
    lockstep.warm_up(cfg, flight)
    a = lockstep.build(cfg, flight, unknowns_from_config(cfg), None)
    log = np.zeros((n_ticks, flightlog.LOG_N))
    poses = np.zeros((n_ticks, a["pose"].shape[0]))
    frames = np.zeros(n_ticks, np.int64)
    try:
        for k in range(n_ticks):
            if lockstep.run(a, k, 1, log) != k + 1:
                raise RuntimeError(f"lockstep stopped at tick {k} (cut-off?)")
            poses[k] = a["pose"]
            frames[k] = a["rt"][RT_FRAME]
    finally:
        a["driver"].close()
    pose_new = log[:, flightlog.L_POSE_NEW] != 0.0
    return {"poses": poses, "pose_new": pose_new, "frames": frames, "lockstep_rows": log}


def _fresh_runtime(cfg: RigConfig, flight_name: str):
    """A runtime at t = 0 writing into an armed in-process loopback ring; (arrays, driver)."""
    from drivers.dac.base import DacCapabilities
    from drivers.dac.loopback import LoopbackDac
    from hil.rig.assembly import build_runtime
    from hil.runtime.flight import load_flight
    from hil.runtime.safety import safety_inputs

    caps = DacCapabilities.from_section(cfg["dac"])
    drv = LoopbackDac(caps, n_slots=int(cfg["dac"]["ring_slots"])).configure().arm()
    r = build_runtime(cfg, load_flight(flight_name), None, drv.out_buf)
    r["si"] = safety_inputs()
    return r, drv


def run_kernel(cfg: RigConfig, flight_name: str, inputs: dict[str, np.ndarray],
               n_ticks: int | None = None) -> tuple[dict[str, np.ndarray], int]:
    """Play the inputs through ``rig_loop`` once from a fresh runtime; (outputs, wall ns
    of the loop call).

    Works compiled or, with ``NUMBA_DISABLE_JIT=1`` set before numba is imported,
    interpreted: the caller decides, the code is the same.
    """
    from firmware_sim.plant import PX_N
    from hil.runtime import flightlog

    n = inputs["poses"].shape[0] if n_ticks is None else n_ticks
    r, drv = _fresh_runtime(cfg, flight_name)
    if r["mode"] != ACT_VOLTS:
        raise ValueError("the kernel benchmark runs the voltage path")
    rows = np.zeros((n, flightlog.LOG_N))
    parsed = ParsedPoses(np.ascontiguousarray(inputs["poses"][:n]),
                         np.ascontiguousarray(inputs["pose_new"][:n]),
                         np.ascontiguousarray(inputs["frames"][:n], np.int64))
    player = new_playback(np.arange(n), parsed=parsed, n_codes=n,
                          channels=r["codes"].shape[0])
    args = ((0, n, UNBOUNDED), new_loop_control(), runtime_bundle(r),
            (r["coef"], r["knots"], 0), (rows, np.zeros(PX_N)), *Stages(player=player))
    try:
        t0 = time.perf_counter_ns()
        rig_loop(*args)
        wall = time.perf_counter_ns() - t0
    finally:
        drv.close()
    causes = rows[:, flightlog.L_CUTOFF].astype(np.int64)  # the tick's cause, as logged
    codes_out = player.codes
    return {"rows": rows, "codes": codes_out, "causes": causes}, wall


def _reference_main(in_path: str, out_path: str) -> int:
    """Subprocess entry: run the kernel interpreted over the saved inputs, save outputs."""
    if os.environ.get(_REF_ENV) != "1":
        raise SystemExit(f"the reference must run with {_REF_ENV}=1")
    with np.load(in_path, allow_pickle=False) as z:
        inputs = {k: z[k] for k in ("poses", "pose_new", "frames")}
        meta = json.loads(bytes(z["meta"]).decode())
    cfg = kernel_config(meta["overrides"])
    out, wall = run_kernel(cfg, meta["flight"], inputs)
    np.savez(out_path, wall_ns=np.array([wall]), **out)
    return 0


def run_reference(inputs: dict[str, np.ndarray], n_ticks: int, flight_name: str = KERNEL_FLIGHT,
                  overrides: list[str] | None = None, timeout_s: float = 300.0
                  ) -> tuple[dict[str, np.ndarray], int]:
    """Run the first ``n_ticks`` inputs through the interpreted kernel in a subprocess.

    Returns (outputs, wall ns of the interpreted loop as timed inside the subprocess,
    so interpreter start-up and imports are not counted).
    """
    env = dict(os.environ)
    env[_REF_ENV] = "1"
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        src, dst = Path(tmp) / "inputs.npz", Path(tmp) / "outputs.npz"
        meta = json.dumps({"flight": flight_name, "overrides": overrides or []}).encode()
        np.savez(src, poses=inputs["poses"][:n_ticks], pose_new=inputs["pose_new"][:n_ticks],
                 frames=inputs["frames"][:n_ticks], meta=np.frombuffer(meta, np.uint8))
        proc = subprocess.run(
            [sys.executable, "-c",
             "import sys; from hil.tools.bench import _reference_main; "
             "sys.exit(_reference_main(sys.argv[1], sys.argv[2]))", str(src), str(dst)],
            env=env, capture_output=True, text=True, timeout=timeout_s, check=False)
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            raise RuntimeError(f"interpreted reference failed (rc={proc.returncode}):\n{tail}")
        with np.load(dst) as z:
            out = {k: z[k].copy() for k in ("rows", "codes", "causes")}
            wall = int(z["wall_ns"][0])
    return out, wall


def compare_outputs(a: dict[str, np.ndarray], b: dict[str, np.ndarray],
                    rtol: float = ROW_RTOL) -> dict[str, Any]:
    """Compare two kernel runs: DAC codes and causes exactly, log rows bit for bit.

    Floats are compared as their 64-bit patterns (so -0.0 vs 0.0 or two NaNs with
    different payloads count as different). Where rows are not bit-identical they
    must agree to ``rtol`` of each column's largest magnitude (``max_rel_diff``);
    ``TOLERANCE_WHY`` says why an exact match is not to be expected of floats.
    ``same_outputs`` is the verdict: codes and causes identical, rows within tolerance.
    """
    n = min(a["rows"].shape[0], b["rows"].shape[0])
    ra, rb = a["rows"][:n], b["rows"][:n]
    same_codes = np.all(a["codes"][:n] == b["codes"][:n], axis=1)
    same_causes = a["causes"][:n] == b["causes"][:n]
    same = np.all(ra.view(np.int64) == rb.view(np.int64), axis=1) & same_codes & same_causes
    bad = np.flatnonzero(~same)
    with np.errstate(invalid="ignore"):
        diff = np.abs(ra - rb)
        scale = np.nanmax(np.abs(ra), axis=0) if n else np.ones(ra.shape[1])
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    nan_same = np.array_equal(np.isnan(ra), np.isnan(rb))
    max_abs = float(np.nanmax(diff)) if n else 0.0
    max_rel = float(np.nanmax(diff / scale)) if n else 0.0
    codes_ok = bool(np.all(same_codes))
    causes_ok = bool(np.all(same_causes))
    return {
        "ticks": int(n),
        "bit_identical": bool(bad.size == 0),
        "first_diff_tick": int(bad[0]) if bad.size else None,
        "ticks_differing": int(bad.size),
        "max_abs_diff": max_abs,
        "max_rel_diff": max_rel,
        "rtol": rtol,
        "codes_identical": codes_ok,
        "causes_identical": causes_ok,
        "same_outputs": bool(codes_ok and causes_ok and nan_same and max_rel <= rtol),
    }


def bench_kernel(quick: bool = True, progress: Progress = _quiet,
                 flight_name: str = KERNEL_FLIGHT, n_ticks: int | None = None,
                 repeats: int | None = None) -> dict[str, Any]:
    """Kernel cost per tick, compiled vs interpreted, and proof they compute the same.

    Ticks: 1 s of hover (``--quick``: 0.5 s) so the adaptation (from 0.2 s on) is in
    the mix. Compiled: the whole recording, ``repeats`` times from a fresh state,
    median and min of ns/tick. Interpreted: the same recording once in the subprocess.
    """
    from hil.runtime import flightlog

    n_ticks = n_ticks or (5000 if quick else 10000)
    repeats = repeats or (5 if quick else 11)
    cfg = kernel_config()
    progress(f"kernel: recording {n_ticks} ticks of lockstep {flight_name} ...")
    t_rec = time.perf_counter()
    inputs = record_kernel_inputs(cfg, flight_name, n_ticks)
    record_s = time.perf_counter() - t_rec
    t_jit = time.perf_counter()
    run_kernel(cfg, flight_name, inputs, 4)  # compile (callees from their caches)
    jit_s = time.perf_counter() - t_jit
    per_tick = []
    out: dict[str, np.ndarray] = {}
    for _ in range(repeats):
        out, wall = run_kernel(cfg, flight_name, inputs)
        per_tick.append(wall / n_ticks)
    # the recorded inputs must reproduce the lockstep flight (same controller outputs)
    ls = inputs["lockstep_rows"]
    cols = [c for c in range(flightlog.LOG_N)
            if not (flightlog.L_POS <= c < flightlog.L_POS + 3
                    or flightlog.L_ZAXIS <= c < flightlog.L_ZAXIS + 3)]  # true state: n/a
    replays_lockstep = bool(np.array_equal(out["rows"][:, cols].view(np.int64),
                                           ls[:, cols].view(np.int64)))
    progress(f"kernel: interpreted reference ({_REF_ENV}=1) over {n_ticks} ticks ...")
    ref, ref_wall = run_reference(inputs, n_ticks, flight_name)
    cmp = compare_outputs(out, ref)
    compiled_ns = float(np.median(per_tick))
    numpy_ns = ref_wall / n_ticks
    return {
        "compiled_ns": round(compiled_ns, 1),
        "numpy_ns": round(numpy_ns, 1),
        "speedup": round(numpy_ns / compiled_ns, 1),
        "compiled_ns_min": round(float(np.min(per_tick)), 1),
        "repeats": repeats,
        "ticks": n_ticks,
        "flight": flight_name,
        "controller": cfg["controller"]["kind"],
        "poses_accepted": int(np.count_nonzero(inputs["pose_new"])),
        "reference": f"same source, interpreted ({_REF_ENV}=1 subprocess)",
        "outputs": cmp,
        "tolerance_why": TOLERANCE_WHY,
        "replays_lockstep": replays_lockstep,
        "record_s": round(record_s, 2),
        "jit_s": round(jit_s, 2),
    }


# --------------------------------------------------------------------------- pacing


def bench_pacing(quick: bool = True, progress: Progress = _quiet, **kwargs: Any
                 ) -> dict[str, Any]:
    """Wake latency per strategy x SCHED_FIFO beside cyclictest (``hil.core.pacing_bench``).

    Why a pass-through: one implementation, shared with ``benchmarks/bench_pacing.py``.
    cyclictest is never apt-installed from here: a benchmark must not change the
    machine it measures; when it is missing, ``cyclictest_us`` is null with the reason
    in ``pacing_settings.cyclictest``.
    """
    from hil.core.pacing_bench import run_pacing_bench

    kwargs.setdefault("install_cyclictest", False)
    res = run_pacing_bench(quick, progress=progress, **kwargs)
    res["pacing_jit"] = res.pop("jit")  # top-level "jit" would read as the kernel's
    return res


def bench_preflight(progress: Progress = _quiet) -> dict[str, Any]:
    """The pre-flight check's verdict, as ``hil-run`` would see it, in the same run as the
    pacing rows and cyclictest (compare the chosen pacing's missed fraction with
    cyclictest's fraction of wakes later than the period minus the tick's work)."""
    from hil.core.config import load_config
    from hil.rig.preflight import check_machine

    res, where = check_machine(load_config(), progress=progress)
    return {"preflight": {**res.as_dict(), "placement": where.as_dict()}}


# --------------------------------------------------------------------------- real time


def _pct(d: dict[str, Any] | None) -> dict[str, Any] | None:
    """The percentile keys of a histogram summary (None stays None)."""
    if not d:
        return None
    return {k: d.get(k) for k in ("p50", "p99", "p999", "max", "count")}


def bench_realtime(quick: bool = True, progress: Progress = _quiet,
                   flight_name: str = KERNEL_FLIGHT, duration_s: float | None = None
                   ) -> dict[str, Any]:
    """A short real-time hover against the loopback world: pose->drive over real UDP.

    ``pose_to_drive_us`` (emulator ``sendto`` -> the DAC write that used the pose) is
    taken from ``fly_realtime``'s summary when the runtime provides it. It is never
    replaced by ``pose_age_us`` (receive -> DAC write, which leaves out the kernel's
    UDP path): that one is always reported under its own key, and when
    ``pose_to_drive_us`` is missing the result says so in ``pose_to_drive_unavailable``.
    """
    from hil.core.config import load_config
    from hil.rig.preflight import PreflightRefused
    from hil.rig.realtime import fly_realtime
    from hil.runtime.flight import load_flight

    duration = duration_s or (2.0 if quick else 5.0)
    # its own loopback world: an ephemeral port, so a daemon holding the lab's Vicon
    # port (or another bench) does not stop the benchmark
    cfg = load_config(overrides=["vicon.port=0"])
    flight = load_flight(flight_name)
    progress(f"realtime: {duration:g} s {flight_name} against the loopback world ...")
    try:
        s = fly_realtime(cfg, flight, None, duration_s=duration).summary
    except PreflightRefused as exc:
        return {"pose_to_drive_us": None, "pose_age_us": None, "realtime_flight": None,
                "pose_to_drive_unavailable": f"pre-flight check refused: {exc}"}
    p2d = s.get("pose_to_drive_us")
    out: dict[str, Any] = {
        "pose_to_drive_us": _pct(p2d) if p2d else None,
        "pose_age_us": _pct(s.get("pose_age_us")),
        "realtime_flight": {
            "flight": flight_name, "duration_s": duration, "ticks": s["ticks"],
            "wake_us": _pct(s["wake_us"]), "tet_us": _pct(s["tet_us"]),
            "overrun_fraction": s["overrun_fraction"], "overruns": s["overruns"],
            "skipped": s["skipped"], "cutoff": s["cutoff"], "outputs_safe": s["outputs_safe"],
            "rms_cm": s["rms_cm"], "datagrams": s["datagrams"],
            "pacing": {k: s["pacing"][k] for k in ("strategy", "margin_us", "fifo_priority",
                                                   "placement", "throttle_warning")},
            "overload": s.get("overload"),
            "fifo_applied": bool(s["pacing"]["applied"].get("fifo", {}).get("applied", False)),
        },
    }
    if not p2d:
        out["pose_to_drive_unavailable"] = (
            "fly_realtime's summary has no pose_to_drive_us in this build; pose_age_us "
            "(datagram receive -> DAC write) is reported instead under its own key")
    return out


def bench_closed_loop(quick: bool = True, progress: Progress = _quiet,
                      flight_name: str = KERNEL_FLIGHT) -> dict[str, Any]:
    """Closed-loop latency through the loopback world via ``hil.rig.realtime.measure_closed_loop``.

    Why optional: the function is being added to ``hil.rig.realtime`` separately; until it
    exists (or if it fails) ``closed_loop_ms`` is null with the reason next to it, so
    the JSON never carries a number that was not measured.
    """
    from hil.rig import realtime

    fn = getattr(realtime, "measure_closed_loop", None)
    if fn is None:
        return {"closed_loop_ms": None,
                "closed_loop_reason": "hil.rig.realtime.measure_closed_loop is not in this build"}
    from hil.core.config import load_config
    from hil.runtime.flight import load_flight

    params = inspect.signature(fn).parameters
    kwargs: dict[str, Any] = {}
    if "quick" in params:
        kwargs["quick"] = quick
    if "progress" in params:
        kwargs["progress"] = progress
    # the flight by name or as a loaded Flight, whichever the implementation takes
    second = list(params)[1] if len(params) > 1 else ""
    flight: Any = flight_name if second == "flight_name" else load_flight(flight_name)
    progress("closed loop: position step through the loopback world ...")
    try:
        res = fn(load_config(overrides=["vicon.port=0"]), flight, **kwargs)
    except Exception as exc:  # noqa: BLE001 - a failed measurement is reported, not fatal
        return {"closed_loop_ms": None,
                "closed_loop_reason": f"measure_closed_loop failed: {type(exc).__name__}: {exc}"}
    value = res.get("closed_loop_ms") if isinstance(res, dict) else None
    out: dict[str, Any] = {"closed_loop_ms": value, "closed_loop": res}
    if value is None:
        out["closed_loop_reason"] = "measure_closed_loop returned no closed_loop_ms"
    return out


# --------------------------------------------------------------------------- lockstep


def bench_lockstep_rtf(progress: Progress = _quiet, duration_s: float = 10.0,
                       repeats: int = 3, flight_name: str = KERNEL_FLIGHT) -> dict[str, Any]:
    """Lockstep real-time factor (simulated s per wall s) of a hover, best of ``repeats``.

    Both actuator modes: ``wrench`` (ideal actuators) and ``volts`` (drive synthesis,
    DAC ring, amplifier and actuator models). Best, not mean: on a shared machine the
    slow runs measure the neighbours. All runs are kept in the result.
    """
    from hil.core.config import load_config
    from hil.rig.lockstep import fly
    from hil.runtime.flight import load_flight

    flight = load_flight(flight_name)
    out: dict[str, Any] = {"flight": flight_name, "duration_s": duration_s}
    for mode in ("wrench", "volts"):
        cfg = load_config(overrides=[f"sim.actuators=\"{mode}\""])
        progress(f"lockstep: {repeats} x {duration_s:g} s {flight_name}, {mode} ...")
        fly(cfg, flight, None, duration_s=0.05)  # JIT (cache) warm-up outside the timing
        runs = [fly(cfg, flight, None, duration_s=duration_s).summary["rtf"]
                for _ in range(repeats)]
        out[mode] = round(max(runs), 1)
        out[f"runs_{mode}"] = [round(r, 1) for r in runs]
    return out


# --------------------------------------------------------------------------- machine


def _read(path: str) -> str | None:
    """Contents of a small /proc or /sys file, stripped; None if unreadable."""
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def machine_info() -> dict[str, Any]:
    """What the numbers depend on: CPU, cores, kernel, RT throttling, VM, clock source."""
    import numba

    from hil.core.cyclictest import find_cyclictest
    from hil.core.sched import read_rt_throttling

    cpuinfo = _read("/proc/cpuinfo") or ""
    model, flags = None, ""
    for line in cpuinfo.splitlines():
        if line.startswith("model name") and model is None:
            model = line.split(":", 1)[1].strip()
        elif line.startswith("flags") and not flags:
            flags = line.split(":", 1)[1]
    virt: dict[str, str | None] = {"vm": None, "container": None}
    for kind in virt:
        try:
            proc = subprocess.run(["systemd-detect-virt", f"--{kind}"], capture_output=True,
                                  text=True, timeout=5, check=False)
            found = proc.stdout.strip()
            virt[kind] = found if found and found != "none" else None
        except (OSError, subprocess.TimeoutExpired):
            pass
    if virt["vm"] is None and " hypervisor" in f" {flags} ":
        virt["vm"] = "yes (cpuinfo hypervisor flag)"
    rt = read_rt_throttling()
    ct_path, ct_reason = find_cyclictest(install=False)
    load = os.getloadavg()
    return {
        "cpu_model": model or platform.processor() or None,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "kernel": platform.release(),
        "kernel_version": platform.version(),
        "sched_rt_runtime_us": rt.get("runtime_us"),
        "sched_rt_period_us": rt.get("period_us"),
        "rt_throttled": rt.get("throttled"),
        "virtualization": virt["vm"] or "none detected",
        "container": virt["container"],
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        "loadavg_at_start": [round(x, 2) for x in load],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "cyclictest": ct_path or ct_reason,
    }


# --------------------------------------------------------------------------- all of it


def targets(res: dict[str, Any]) -> dict[str, Any]:
    """The issue's benchmark targets, evaluated on one run (benchmarks, not tests).

    Each entry has the measured value, the target and ``met`` (None when the number
    was not measured). "Best strategy" is the pacing row with the lowest wake p99.9;
    it is compared with cyclictest's best p99.9 of the same run (whichever class),
    the stricter reading: cyclictest under SCHED_OTHER carries the 50 µs default timer
    slack, and comparing against that alone would flatter us.
    """
    out: dict[str, Any] = {}
    k = res.get("kernel") or {}
    if k.get("speedup") is not None:
        out["kernel_speedup_ge_50"] = {"value": k["speedup"], "met": k["speedup"] >= 50}
    rows = [r for r in res.get("pacing") or [] if r["wake_us"].get("p999") is not None]
    if rows:
        best = min(rows, key=lambda r: r["wake_us"]["p999"])
        cts = [r["cyclictest_us"] for r in rows if r.get("cyclictest_us")]
        ct_best = min((c["p999"] for c in cts), default=None)
        out["best_wake_p999_le_cyclictest"] = {
            "strategy": best["strategy"], "fifo": best["fifo"],
            "value": best["wake_us"]["p999"],
            "cyclictest_best_p999": ct_best,
            "met": None if ct_best is None else best["wake_us"]["p999"] <= ct_best,
        }
        out["best_overrun_fraction_le_1e-3"] = {
            "value": best["overrun_fraction"], "met": best["overrun_fraction"] <= 1e-3}
    flight = res.get("realtime_flight")
    if flight:
        out["realtime_overrun_fraction_le_1e-3"] = {
            "value": flight["overrun_fraction"], "met": flight["overrun_fraction"] <= 1e-3}
    p2d = res.get("pose_to_drive_us")
    out["pose_to_drive_p99_le_150us"] = {
        "value": p2d["p99"] if p2d else None,
        "met": None if not p2d or p2d.get("p99") is None else p2d["p99"] <= 150.0,
    }
    return out


def run_all(quick: bool = True, progress: Progress = _quiet,
            skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Every measurement in one run, in an order that keeps them from disturbing each other.

    CPU-bound, single-process parts first (kernel, lockstep), then the paced runs and
    the two-process real-time flight. ``skip`` names parts to leave out (their keys are
    then null with a reason), for tests and partial runs.
    """
    t0 = time.perf_counter()
    res: dict[str, Any] = {"quick": quick, "machine": machine_info()}
    timings: dict[str, float] = {}

    def part(name: str, fn: Callable[[], dict[str, Any]]) -> None:
        if name in skip:
            res.setdefault("skipped", []).append(name)
            return
        t = time.perf_counter()
        res.update(fn())
        timings[name] = round(time.perf_counter() - t, 2)

    res["kernel"] = None
    part("kernel", lambda: {"kernel": bench_kernel(quick, progress)})
    res["lockstep_rtf"] = None
    part("lockstep", lambda: {"lockstep_rtf": bench_lockstep_rtf(progress)})
    res["pacing"] = []
    part("pacing", lambda: bench_pacing(quick, progress))
    res["preflight"] = None
    part("preflight", lambda: bench_preflight(progress))
    res["pose_to_drive_us"] = None
    res["pose_age_us"] = None
    part("realtime", lambda: bench_realtime(quick, progress))
    res["closed_loop_ms"] = None
    part("closed_loop", lambda: bench_closed_loop(quick, progress))
    if "closed_loop" in skip:
        res["closed_loop_reason"] = "skipped"
    res["targets"] = targets(res)
    res["seconds"] = {**timings, "total": round(time.perf_counter() - t0, 2)}
    return res

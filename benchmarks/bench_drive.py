"""Benchmark: drive synthesis + DAC write per tick, compiled vs. the same code interpreted.

Runtime side (what the 10 kHz tick pays): ``drive_tick`` + ``dac_write`` into a
loopback ring, called from a compiled loop as the kernel will. The reference is the
very same functions run by the Python interpreter on NumPy arrays (``.py_func``).
World side (lockstep cost, not in the tick budget): ``amp_step`` + ``actuation_step``.
Also the latency the chain adds: a thrust step 7 -> 12 m/s^2 at every phase of the
wingbeat, ticks until the recovered thrust covers 10/50/90 % of it.

    python benchmarks/bench_drive.py [--ticks N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
from numba import njit

from drivers.dac import drive_signal as DS
from drivers.dac.base import DacCapabilities
from drivers.dac.loopback import LoopbackDac
from drivers.dac.ring import dac_write
from firmware_sim import actuation as X
from firmware_sim import amplifier as A
from hil.core.config import load_config
from hil.runtime import drive as D

# the shipped config; this benchmark's drive latches at wingbeat boundaries unless asked
CFG = load_config(overrides=['drive.update="wingbeat"'])
GATE = CFG["actuation"]["bias_gate_frac"]


@njit(cache=True)
def _runtime_loop(p, s, w, buf, volts, codes, n):
    acc = 0
    for k in range(n):
        w[0] = 9.0 + 1e-6 * (k & 1023)  # a command that changes every tick
        acc += D.drive_tick(p, s, w, k, 1, volts, codes)
        dac_write(buf, codes, k)
    return acc


@njit(cache=True)
def _world_loop(ap, ast, xp, xs, codes, vo, wr, rec, n):
    for m in range(n):
        A.amp_step(ap, ast, codes, 1, vo)
        X.actuation_step(xp, xs, vo, m, wr, rec)
    return wr[0]


def _setup(update="wingbeat"):
    cfg = dict(CFG, drive={**CFG["drive"], "update": update})
    dp = DS.DriveParams.from_config(cfg)
    p, s = dp.to_array(), D.init_drive_state()
    drv = LoopbackDac(DacCapabilities(channels=3)).configure().arm()
    return dp, p, s, drv


def bench_runtime(n: int, repeats: int = 5) -> dict[str, float]:
    dp, p, s, drv = _setup()
    w, volts, codes = np.array([9.81, 0.3e-6, 0.2e-6, 0.1e-6]), np.zeros(3), np.zeros(3, np.int64)
    _runtime_loop(p, s, w, drv.out_buf, volts, codes, 1000)  # compile / load cache
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        _runtime_loop(p, s, w, drv.out_buf, volts, codes, n)
        best.append((time.perf_counter_ns() - t0) / n)
    # per call from Python (dispatch overhead included), for reference
    t0 = time.perf_counter_ns()
    m = 20_000
    for k in range(m):
        D.drive_tick(p, s, w, k, 1, volts, codes)
        dac_write(drv.out_buf, codes, k)
    per_call = (time.perf_counter_ns() - t0) / m
    # interpreted: the same code, no numba
    py_tick, py_write = D.drive_tick.py_func, dac_write.py_func
    m = 20_000
    t0 = time.perf_counter_ns()
    for k in range(m):
        w[0] = 9.0 + 1e-6 * (k & 1023)
        py_tick(p, s, w, k, 1, volts, codes)
        py_write(drv.out_buf, codes, k)
    py = (time.perf_counter_ns() - t0) / m
    drv.close()
    return {
        "compiled_loop_ns_min": min(best),
        "compiled_loop_ns_median": float(np.median(best)),
        "compiled_called_from_python_ns": per_call,
        "python_numpy_ns": py,
    }


def bench_world(n: int) -> float:
    dp = DS.DriveParams.from_config(CFG)
    ap = A.amplifier_params_from_config(CFG)
    xp = X.actuation_params((dp.c_T, dp.c_r, dp.c_p, dp.c_y), dp.mass_kg, dp.period_ticks, 250.0,
                            bias_gate_frac=GATE)
    ast, xs = A.init_amplifier_state(), X.init_actuation_state(xp)
    codes = np.array([54613, 30000, 30000], np.int64)
    args = (ap, ast, xp, xs, codes, np.zeros(3), np.zeros(4), np.zeros(X.R_LEN))
    _world_loop(*args, 1000)
    t0 = time.perf_counter_ns()
    _world_loop(*args, n)
    return (time.perf_counter_ns() - t0) / n


def step_latency(update: str) -> dict[str, float]:
    """Thrust step 7 -> 12 m/s^2 at each phase: ms to 10/50/90 % of the recovered step."""
    dp, p0, _, _ = _setup(update)
    n_per = dp.period_ticks
    res = []
    for ph in range(0, n_per, 2):
        p, s = p0.copy(), D.init_drive_state()
        s[D.S_BIAS] = s[D.S_V_BIAS] = 250.0
        s[D.S_V_LEFT] = s[D.S_V_RIGHT] = 125.0
        ap = A.amplifier_params_from_config(CFG)
        xp = X.actuation_params((dp.c_T, dp.c_r, dp.c_p, dp.c_y), dp.mass_kg, n_per, 250.0,
                                bias_gate_frac=GATE)
        ast, xs = A.init_amplifier_state(), X.init_actuation_state(xp)
        volts, codes, vo = np.zeros(3), np.zeros(3, np.int64), np.zeros(3)
        wr, rec = np.zeros(4), np.zeros(X.R_LEN)
        pre, post = 4 * n_per + ph, 3 * n_per
        T = np.zeros(pre + post)
        for k in range(pre + post):
            w = np.array([7.0 if k < pre else 12.0, 0.0, 0.0, 0.0])
            D.drive_tick(p, s, w, k, 1, volts, codes)
            A.amp_step(ap, ast, codes, 1, vo)
            X.actuation_step(xp, xs, vo, k, wr, rec)
            T[k] = wr[0]
        seg = T[pre - 1 :]
        lo, hi = seg[0], T[-1]
        res.append([np.argmax(seg >= lo + q * (hi - lo)) * dp.dt * 1e3 for q in (0.1, 0.5, 0.9)])
    r = np.array(res)
    return {
        "t10_ms_mean": r[:, 0].mean(),
        "t50_ms_mean": r[:, 1].mean(),
        "t50_ms_max": r[:, 1].max(),
        "t90_ms_mean": r[:, 2].mean(),
        "t90_ms_max": r[:, 2].max(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1_000_000)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    rt = bench_runtime(args.ticks)
    world = bench_world(args.ticks // 4)
    lat = {u: step_latency(u) for u in ("wingbeat", "smooth")}
    target = 500.0
    print(f"drive synthesis + DAC write, per tick ({args.ticks} ticks, best of 5)")
    print(f"  {'implementation':34s} {'ns/tick':>10s}")
    print(f"  {'compiled (njit loop, as the kernel)':34s} {rt['compiled_loop_ns_min']:10.1f}")
    print(f"  {'compiled, called from Python':34s} {rt['compiled_called_from_python_ns']:10.1f}")
    print(f"  {'plain Python/NumPy (same code)':34s} {rt['python_numpy_ns']:10.1f}")
    ok = rt["compiled_loop_ns_min"] <= target
    print(f"  target <= {target:.0f} ns: {'met' if ok else 'MISSED'}; "
          f"speed-up {rt['python_numpy_ns'] / rt['compiled_loop_ns_min']:.0f}x")  # fmt: skip
    print(f"world side (amplifier + actuation recovery), compiled: {world:.1f} ns/sample")
    print("thrust step 7 -> 12 m/s^2, recovered thrust (ms after the command step)")
    print(f"  {'update':10s} {'t10 mean':>9s} {'t50 mean':>9s} {'t50 max':>8s} "
          f"{'t90 mean':>9s} {'t90 max':>8s}")  # fmt: skip
    for u, d in lat.items():
        print(f"  {u:10s} {d['t10_ms_mean']:9.2f} {d['t50_ms_mean']:9.2f} {d['t50_ms_max']:8.2f} "
              f"{d['t90_ms_mean']:9.2f} {d['t90_ms_max']:8.2f}")  # fmt: skip
    if args.json:
        out = {
            "machine": platform.platform(),
            "python": platform.python_version(),
            "ticks": args.ticks,
            "runtime_ns_per_tick": rt,
            "target_ns": target,
            "target_met": ok,
            "world_ns_per_sample": world,
            "thrust_step_latency": lat,
        }
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

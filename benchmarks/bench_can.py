"""Benchmark: what the CAN path adds over the loopback path, side by side.

1. Command -> actuator latency (deterministic, lockstep chunking of 1 ms): a thrust
   step 9.81 -> 11.81 m/s^2 at many phases of the wingbeat and of the 1 ms chunk;
   time until the thrust the robot's actuators recover from the amplifier output
   covers 10/50/90 % of it, loopback vs CAN (drive synthesis -> setpoint ring ->
   CanDac.poll -> virtual bus -> CanBoard.step -> board ring -> amplifier -> actuation).
2. Transport latency in real time (threads, wall clock, this machine): publish of a
   setpoint by the tick -> the board has applied it (drain thread every ``poll_s``,
   board thread every 0.5 ms) vs publish of a sample into the loopback ring -> a reader
   polling it at the same 0.5 ms (the world process's read is per tick, 0.1 ms).
3. Cost: CanDac.poll and CanBoard.step(10) per 1 ms chunk (what lockstep pays).

    python benchmarks/bench_can.py [--seconds S] [--json PATH]
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import threading
import time

import numpy as np

from drivers.dac import can_protocol as P
from drivers.dac import drive_signal as DS
from drivers.dac import ring
from drivers.dac.can import CanDac
from drivers.dac.waveform import publish_params
from firmware_sim import actuation as X
from firmware_sim import amplifier as A
from firmware_sim.can_board import CanBoard
from hil.core.config import load_config
from hil.runtime import drive as D

CFG = load_config()  # the shipped config (drive.update = "smooth")
DP = DS.DriveParams.from_config(CFG)
N = DP.period_ticks
G = 9.81
_chan = itertools.count()
# The figures quoted in the README were measured with the setpoints carrying the drive's
# active (already smoothed) parameters; the shipped smooth rule sends its targets
# (CanConfig.setpoint_source = "target"), which removes most of the added delay.
SOURCE = "active"


def _world():
    ap = A.amplifier_params_from_config(CFG)
    xp = X.actuation_params((DP.c_T, DP.c_r, DP.c_p, DP.c_y), DP.mass_kg, N, DP.bias_V,
                            bias_gate_frac=CFG["actuation"]["bias_gate_frac"])
    return ap, A.init_amplifier_state(), xp, X.init_actuation_state(xp)


def step_response(k_step: int, n: int, chunk: int = 10) -> np.ndarray:
    """Recovered thrust per tick, [loopback, can], for a step at tick ``k_step``."""
    ch = f"bench-{next(_chan)}"
    board = CanBoard(DP, channel=ch)
    drv = CanDac.from_config(CFG, channel=ch, threaded=False, setpoint_source=SOURCE)
    drv.configure().arm()
    board.step(0)
    board.airborne_start()
    p = DP.to_array()
    s = [D.init_drive_state(), D.init_drive_state()]
    for x in s:
        x[D.S_BIAS] = x[D.S_V_BIAS] = DP.bias_V
    worlds = [_world(), _world()]
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    raw, got, vo = np.zeros(P.N_RAW, np.int64), np.zeros(3, np.int64), np.zeros(3)
    wr, rec = np.zeros(4), np.zeros(X.R_LEN)
    cursor = ring.new_cursor()
    lo, hi = np.array([G, 0, 0, 0.0]), np.array([G + 2.0, 0, 0, 0.0])
    out = np.zeros((2, n))
    for c in range(n // chunk):
        board.step(chunk)
        for j in range(chunk):
            k = c * chunk + j
            w = hi if k >= k_step else lo
            D.drive_tick(p, s[0], w, k, 1, volts, codes)
            ap, ast, xp, xs = worlds[0]
            A.amp_step(ap, ast, codes, 1, vo)
            X.actuation_step(xp, xs, vo, k, wr, rec)
            out[0, k] = wr[0]
            D.drive_tick(p, s[1], w, k, 1, volts, codes)
            ring.dac_write(drv.out_buf, codes, k)
            publish_params(drv.param_buf, s[1], k, raw)
            r = ring.ring_read(board.out_buf, cursor, got)
            ap, ast, xp, xs = worlds[1]
            A.amp_step(ap, ast, got, 0 if r == -1 else 1, vo)
            X.actuation_step(xp, xs, vo, k, wr, rec)
            out[1, k] = wr[0]
        drv.poll()
    drv.close()
    board.close()
    return out


def latency_table() -> dict:
    """10/50/90 % crossing times (ms) over step phases, per path."""
    res: dict[str, dict[str, list[float]]] = {"loopback": {}, "can": {}}
    for off in range(0, N, 7):
        k_step = 4 * N + off
        out = step_response(k_step, k_step + 5 * N + 10 - (k_step + 5 * N) % 10)
        for f in (0.1, 0.5, 0.9):
            for i, path in enumerate(("loopback", "can")):
                x = out[i, k_step:]
                t = float(np.argmax(x >= G + 2.0 * f)) * DP.dt * 1e3
                res[path].setdefault(f"{int(f * 100)}%", []).append(t)
    return {p: {q: {"mean_ms": float(np.mean(v)), "max_ms": float(np.max(v))}
                for q, v in d.items()} for p, d in res.items()}


def rt_transport(seconds: float, poll_s: float = 2e-4, board_period_s: float = 5e-4) -> dict:
    """Wall-clock publish -> applied latency, CAN (threads) and loopback (reader thread)."""
    ch = f"bench-rt-{next(_chan)}"
    board = CanBoard(DP, channel=ch, trace=True)
    drv = CanDac.from_config(CFG, channel=ch, threaded=True, poll_s=poll_s, trace=True,
                             setpoint_source=SOURCE)
    s = D.init_drive_state()
    s[D.S_BIAS] = DP.bias_V
    raw = np.zeros(P.N_RAW, np.int64)
    codes = np.zeros(3, np.int64)
    pub: dict[int, int] = {}
    board.start(period_s=board_period_s)
    drv.configure().arm()
    t0 = time.perf_counter()
    k = 0
    while (el := time.perf_counter() - t0) < seconds:  # the tick, at 10 kHz on average
        while k < el / DP.dt:
            s[D.S_VAMP] = 60.0 + (k // 10) % 20
            ring.dac_write(drv.out_buf, codes, k)
            if publish_params(drv.param_buf, s, k, raw) >= 0:
                pub[k] = time.perf_counter_ns()
            k += 1
        time.sleep(1e-4)
    drv.close()
    board.stop()
    sent, got = list(drv.trace), list(board.trace)
    board.close()
    can_lat = []
    bi = 0
    for seq, tick, _t_send in sent:  # match in order by SEQ (no losses on a virtual bus)
        if tick not in pub:
            continue  # the zero setpoint of safe() at configure: the board was disarmed
        while bi < len(got) and got[bi][0] != seq:
            bi += 1
        if bi < len(got):
            can_lat.append((got[bi][2] - pub[tick]) * 1e-6)
            bi += 1
    # loopback: the same publication pattern, a reader thread polling at board_period_s
    buf = ring.new_ring(3, 1024, [0, 0, 0])
    buf[ring.H_ARMED] = 1
    stamps: dict[int, int] = {}
    lb_lat: list[float] = []
    stop = threading.Event()

    def reader() -> None:
        cur, out = ring.new_cursor(), np.zeros(3, np.int64)
        while not stop.is_set():
            while (t := ring.ring_read(buf, cur, out)) >= 0:
                if t in stamps:
                    lb_lat.append((time.perf_counter_ns() - stamps[t]) * 1e-6)
            stop.wait(board_period_s)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    t0 = time.perf_counter()
    k = 0
    while (el := time.perf_counter() - t0) < seconds:
        while k < el / DP.dt:
            if k % 10 == 9:
                stamps[k] = time.perf_counter_ns()
                ring.dac_write(buf, codes, k)
            k += 1
        time.sleep(1e-4)
    stop.set()
    th.join()

    def stats(x: list[float]) -> dict:
        a = np.asarray(x)
        return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)),
                "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}

    return {"loopback": stats(lb_lat), "can": stats(can_lat), "poll_s": poll_s,
            "board_period_s": board_period_s}


def cost() -> dict:
    """Microseconds per 1 ms chunk of CanDac.poll and CanBoard.step(10) (lockstep)."""
    ch = f"bench-cost-{next(_chan)}"
    board = CanBoard(DP, channel=ch)
    drv = CanDac.from_config(CFG, channel=ch, threaded=False, setpoint_source=SOURCE)
    drv.configure().arm()
    board.step(0)
    s = D.init_drive_state()
    raw = np.zeros(P.N_RAW, np.int64)
    t_poll = t_step = 0.0
    n = 2000
    for c in range(n):
        t = time.perf_counter()
        board.step(10)
        t_step += time.perf_counter() - t
        s[D.S_VAMP] = 60.0 + c % 20
        publish_params(drv.param_buf, s, c * 10 + 9, raw)
        t = time.perf_counter()
        drv.poll()
        t_poll += time.perf_counter() - t
    drv.close()
    board.close()
    return {"poll_us": t_poll / n * 1e6, "board_step10_us": t_step / n * 1e6}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="real-time run length per path")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args(argv)
    step_response(4 * N, 5 * N)  # JIT warm-up
    lat = latency_table()
    rt = rt_transport(args.seconds)
    c = cost()
    print("command -> recovered thrust (step 9.81 -> 11.81 m/s^2, 12 step phases), ms")
    print(f"{'path':10} {'10% mean/max':>14} {'50% mean/max':>14} {'90% mean/max':>14}")
    for path in ("loopback", "can"):
        cells = [f"{lat[path][q]['mean_ms']:5.2f}/{lat[path][q]['max_ms']:5.2f}"
                 for q in ("10%", "50%", "90%")]
        print(f"{path:10} " + " ".join(f"{x:>14}" for x in cells))
    added = {q: lat["can"][q]["mean_ms"] - lat["loopback"][q]["mean_ms"]
             for q in ("10%", "50%", "90%")}
    print("added (mean) " + "  ".join(f"{q} {v:+.2f}" for q, v in added.items()))
    print(f"\npublish -> applied, wall clock ({args.seconds:.1f} s each, threads), ms")
    print(f"{'path':10} {'n':>6} {'p50':>7} {'p99':>7} {'max':>7}")
    for path in ("loopback", "can"):
        r = rt[path]
        print(f"{path:10} {r['n']:6d} {r['p50_ms']:7.3f} {r['p99_ms']:7.3f} {r['max_ms']:7.3f}")
    print(f"\nlockstep cost per 1 ms chunk: CanDac.poll {c['poll_us']:.1f} us, "
          f"CanBoard.step(10) {c['board_step10_us']:.1f} us")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"step_latency_ms": lat, "added_mean_ms": added, "rt_transport": rt,
                       "cost": c, "python": platform.python_version(),
                       "machine": platform.machine()}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

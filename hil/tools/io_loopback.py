"""The bring-up test: a step and the drive waveform out through the DAC, read back.

Why: before its first flight a lab wires one output back to an analog input and times
what it wrote against what came back (LinuxCNC's latency test plays this role for its
hosts; the seed's rig found "the closed-loop latency was found to be 12 ms" this way).
``hil-bench --io-loopback`` makes it one command. A paced compiled loop
(``write_pattern``, on the rig's loop thread with the flight's pacing and scheduling)
writes, one sample per tick into the DAC ring, on the test channel:

- ``STEPS`` steps between the channel's safe code and a code a quarter of the range
  above it, each held ``STEP_TICKS`` ticks: latency and jitter per edge;
- then ``WAVE_TICKS`` ticks of the drive waveform at hover, synthesised by the drive
  itself (``drive_tick``): the read-back against what the tick wrote (the codes), and
  against what the drive commanded before quantisation (the volts).

On the loopback world the analog input is the world's: at each of its ticks it records
the codes it fed its amplifier (``hil.rig.world`` ``TR_DAC``), sampled at its tick's
time ``t0 + k*P + P/2``, so the DAC's configured delay is half a period and the
waveform error is the DAC's quantisation, both predicted and checked. A card's own
analog input (NI-DAQmx, Comedi) is not read yet: the command refuses a hardware
backend in one line (docs/lab.md, "Bring-up").
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numba import njit

from drivers.dac.ring import dac_write
from hil.core.clock import monotonic_ns
from hil.core.pacing import STRATEGIES, tick_start_ns, wait_until
from hil.rig.assembly import build_runtime
from hil.rig.rig import Rig, RigError
from hil.rig.world import TR_DAC
from hil.runtime.drive import drive_tick
from hil.runtime.flight import flight_from_dict

CHANNELS = {"bias": 0, "left": 1, "right": 2}
STEPS = 20
STEP_TICKS = 50  # 5 ms high, 5 ms low
LEAD_TICKS = 2000  # 0.2 s of the safe codes first (the world and the pacing settle)
WAVE_TICKS = 3000  # 0.3 s of the drive waveform


@njit(cache=True, nogil=True)
def write_pattern(ring: np.ndarray, pattern: np.ndarray, t0_ns: int, period_ns: int,
                  strategy: int, margin_ns: int, wrote_ns: np.ndarray) -> None:
    """One row of ``pattern`` per tick into the DAC ring, paced; when each was written."""
    for k in range(pattern.shape[0]):
        wait_until(tick_start_ns(t0_ns, k, period_ns), strategy, margin_ns)
        dac_write(ring, pattern[k], k)
        wrote_ns[k] = monotonic_ns()


def build_pattern(cfg: dict, channel: int, safe: np.ndarray, code_max: int
                  ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(codes per tick, the drive's commanded DAC volts per tick (NaN off the
    waveform), the step's code, the first waveform tick)."""
    n = LEAD_TICKS + 2 * STEPS * STEP_TICKS + WAVE_TICKS
    pat = np.tile(np.asarray(safe, np.int64), (n, 1))
    high = int(min(code_max, safe[channel] + (code_max + 1) // 4))
    k = LEAD_TICKS
    for _ in range(STEPS):
        pat[k:k + STEP_TICKS, channel] = high
        k += 2 * STEP_TICKS
    # the drive at hover, trimmed as a flight starts (build_runtime), one sample a tick
    pad = flight_from_dict({"waypoints_m": [[0.0, 0.0, 0.1]], "segment_times_s": [],
                            "hover_before_s": 0.0, "hover_after_s": 1.0}, "io-loopback")
    r = build_runtime(cfg, pad, None, np.zeros(64, np.int64))
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    gain = float(cfg["amplifier"]["gain_V_per_V"])
    commanded = np.full(n, np.nan)
    for j in range(WAVE_TICKS):
        drive_tick(r["dp"], r["dstate"], r["wrench"], k + j, 1, volts, codes)
        pat[k + j] = codes
        commanded[k + j] = volts[channel] / gain  # DAC volts before quantisation
    return pat, commanded, high, k


def _edges(pattern: np.ndarray, channel: int, start: int, stop: int) -> list[int]:
    c = pattern[start:stop, channel]
    return [start + i for i in np.flatnonzero(np.diff(c) != 0) + 1]


def analyse(cfg: dict, pattern: np.ndarray, commanded: np.ndarray, wave_k0: int,
            channel: int, wrote_ns: np.ndarray, read: np.ndarray, t0_ns: int
            ) -> dict[str, Any]:
    """Latency and jitter per step edge, the waveform's read-back errors."""
    dt = float(cfg["sim"]["dt_s"])
    period = int(round(dt * 1e9))
    lo, hi = (float(v) for v in cfg["dac"]["range_V"])
    code_max = (1 << int(cfg["dac"]["resolution_bits"])) - 1
    lsb = (hi - lo) / code_max
    lat = []
    for k in _edges(pattern, channel, LEAD_TICKS - 1, wave_k0):
        want = pattern[k, channel]
        seen = np.flatnonzero(read[k:k + STEP_TICKS, channel] == want)
        if len(seen):  # the analog input's sample time of the first tick showing it
            j = k + int(seen[0])
            lat.append((t0_ns + j * period + period // 2) - int(wrote_ns[k]))
    lat_us = np.asarray(lat, np.float64) / 1e3
    late_us = (wrote_ns - (t0_ns + np.arange(len(wrote_ns)) * period)) / 1e3
    # the waveform's samples written before the analog input sampled them (a sample a
    # stalled writer wrote later is rightly read as the one before it: not the DAC's)
    w = np.arange(wave_k0, wave_k0 + WAVE_TICKS)
    w = w[late_us[w] * 1e3 < period // 2]
    got_v = lo + (hi - lo) * read[w, channel] / code_max
    wrote_v = lo + (hi - lo) * pattern[w, channel] / code_max
    quant_pred = lsb / np.sqrt(12.0)
    out = {
        "channel": channel, "channel_name": next(n for n, c in CHANNELS.items() if c == channel),
        "ticks": int(pattern.shape[0]),
        # how late the writer wrote (a stalled host writes late: its edges read late)
        "writer_late_us": {"p50": float(np.median(late_us)), "max": float(late_us.max())},
        "edges": int(len(_edges(pattern, channel, LEAD_TICKS - 1, wave_k0))),
        "edges_seen": int(len(lat)),
        "latency_us": ({"median": float(np.median(lat_us)), "mean": float(lat_us.mean()),
                        "min": float(lat_us.min()), "max": float(lat_us.max()),
                        "jitter_std": float(lat_us.std())} if len(lat) else None),
        "configured_delay_us": period / 2 / 1e3,  # the world samples half a tick late
        "waveform": {
            "samples": int(len(w)), "written_late": int(WAVE_TICKS - len(w)),
            "mismatched_samples": int(np.count_nonzero(read[w, channel]
                                                       != pattern[w, channel])),
            "rms_vs_written_V": float(np.sqrt(np.mean((got_v - wrote_v) ** 2))),
            "rms_vs_commanded_V": float(np.sqrt(np.mean((got_v - commanded[w]) ** 2))),
            "predicted_quantisation_V": float(quant_pred),
            "amplitude_V": float(np.ptp(wrote_v) / 2.0)},
    }
    lat_ok = out["latency_us"] is not None and \
        abs(out["latency_us"]["median"] - out["configured_delay_us"]) < dt * 1e6
    out["verdict"] = {"latency_within_one_tick": bool(lat_ok),
                      "every_edge_seen": out["edges_seen"] == out["edges"]}
    return out


def run_io_loopback(cfg: dict, channel: str = "left", progress=None) -> dict[str, Any]:
    """The whole test on the loopback world, with the flight's pacing; the result dict."""
    say = progress or (lambda m: None)
    if channel not in CHANNELS:
        raise ValueError(f"--channel {channel!r}: one of {', '.join(CHANNELS)}")
    ch = CHANNELS[channel]
    cfg = {**cfg, "sim": {**cfg["sim"], "actuators": "volts"}}
    dt = float(cfg["sim"]["dt_s"])
    period = int(round(dt * 1e9))
    pad = flight_from_dict({"waypoints_m": [[0.0, 0.0, 0.0]], "segment_times_s": [],
                            "hover_before_s": 0.0, "hover_after_s": 1.0}, "pad")
    rig = Rig(cfg, "loopback", progress=say, sim_board=False)
    with rig:
        try:
            rig.configure(pad, None, truth_rows=LEAD_TICKS + 2 * STEPS * STEP_TICKS
                          + WAVE_TICKS + 4000,
                          world_flight={"flight_dict": {"waypoints_m": [[0.0, 0.0, 0.0]],
                                                        "segment_times_s": [],
                                                        "hover_before_s": 0.0,
                                                        "hover_after_s": 1.0},
                                        "flight_name": "pad"})
        except RigError as exc:
            raise RigError(f"io-loopback: {exc}") from None
        caps = rig.driver.capabilities
        pattern, commanded, _, wave_k0 = build_pattern(
            cfg, ch, np.asarray(caps.safe_codes, np.int64), caps.code_max)
        wrote = np.zeros(pattern.shape[0], np.int64)
        write_pattern(rig.driver.out_buf, pattern[:1], 0, period, STRATEGIES["sleep"], 0,
                      wrote[:1])  # compile (or load) before the clock starts
        rig.activate()
        rig.arm()
        plan = rig.plan
        say(f"io-loopback: {pattern.shape[0]} ticks on channel {channel} ...")
        rig.start_loop(lambda t0: write_pattern(rig.driver.out_buf, pattern, t0, period,
                                                plan.strategy_code, plan.margin_ns, wrote),
                       "hil-io-loopback")
        t0 = rig.wait_started()
        rig.thread.join(pattern.shape[0] * dt + 30.0)
        time.sleep(0.05)  # the world's last ticks
        read = np.array(rig.truth[:pattern.shape[0], TR_DAC:TR_DAC + 3]).astype(np.int64)
        rig.deactivate()
    if rig.loop_error is not None:
        raise rig.loop_error
    res = analyse(cfg, pattern, commanded, wave_k0, ch, wrote, read, t0)
    res["pacing"] = {"strategy": plan.pacing.strategy, "margin_us": plan.pacing.margin_us,
                     "fifo_priority": plan.pacing.fifo_priority}
    res["world"] = "loopback"
    return res


def format_report(res: dict[str, Any]) -> str:
    """The table ``hil-bench --io-loopback`` prints."""
    lat, wf = res["latency_us"], res["waveform"]
    v = res["verdict"]
    lines = [f"io-loopback on the {res['world']} world, channel {res['channel_name']} "
             f"({res['ticks']} ticks, pacing {res['pacing']['strategy']}; the writer wrote "
             f"{res['writer_late_us']['p50']:.1f} us after each tick's start, at most "
             f"{res['writer_late_us']['max']:.1f} us):"]
    if lat:
        lines.append(f"  step latency  median {lat['median']:.1f} us  mean {lat['mean']:.1f}  "
                     f"min {lat['min']:.1f}  max "
                     f"{lat['max']:.1f}  jitter (std) {lat['jitter_std']:.1f} us over "
                     f"{res['edges_seen']}/{res['edges']} edges; configured delay "
                     f"{res['configured_delay_us']:.1f} us "
                     f"({'within' if v['latency_within_one_tick'] else 'NOT within'} one tick)")
    else:
        lines.append(f"  step latency  no edge seen of {res['edges']}")
    lines.append(f"  waveform      {wf['samples']} samples (+{wf['written_late']} written "
                 f"after their sample time), amplitude {wf['amplitude_V']:.3f} V: "
                 f"{wf['mismatched_samples']} read back other than written, RMS "
                 f"{wf['rms_vs_written_V'] * 1e6:.1f} uV against the codes, "
                 f"{wf['rms_vs_commanded_V'] * 1e6:.1f} uV against the drive's volts "
                 f"(quantisation predicts {wf['predicted_quantisation_V'] * 1e6:.1f} uV)")
    return "\n".join(lines)

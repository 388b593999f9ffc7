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
waveform error is the DAC's quantisation, both predicted and checked.

On a card (a hardware backend, NI-DAQmx or Comedi, with no simulated world: the rig's
world ``none``) the output is wired back to one of the card's analog inputs, which the
backend hands over (``DacDriver.loopback_input``: ``[nidaq]``/``[comedi]``
``loopback_input``; a config naming none is refused in one line naming that key). The
paced loop (``write_read_pattern``) then, every tick, publishes the pattern's row into
the DAC ring, writes the card (``device_output``, as the flight loop does) and reads the
input once (``analog_read``), recording the volts and the read's CLOCK_MONOTONIC time.
The analysis is in volts with a threshold (``analyse_readback``): an edge is seen at the
first read past the midpoint between the old and the new level, its latency that read's
time minus the write's; judged against the backend's predicted output delay
(``DacDriver.output_delay_s``: 0 for a write the card outputs at once, one period for
NI's hardware-timed single point, the queue for write-ahead). The waveform's read-back
is compared with what the tick wrote (aligned by the ticks the edges took), where the
prediction is the DAC's quantisation plus the input's own (both ``LSB / sqrt(12)``,
added in quadrature; a card's noise and its offset and gain errors come on top).
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from drivers.dac import registry as dac_registry
from drivers.dac.analog_in import AnalogIn, analog_in_counters, analog_in_none, analog_read
from drivers.dac.base import BackendConfigError
from drivers.dac.device_io import (
    DIO_PACE,
    PACE_DEVICE,
    DeviceIO,
    device_io_none,
    device_output,
    device_wait,
)
from drivers.dac.ring import dac_write
from hil.core.clock import monotonic_ns
from hil.core.config import RigConfig
from hil.core.pacing import STRATEGIES, tick_start_ns, wait_until
from hil.rig.assembly import build_runtime
from hil.rig.loop_stages import Pacing
from hil.rig.rig import Rig, RigError
from hil.rig.world import TR_DAC
from hil.runtime.drive import drive_tick
from hil.runtime.flight import flight_from_dict

CHANNELS = {"bias": 0, "left": 1, "right": 2}
STEPS = 20
STEP_TICKS = 50  # 5 ms high, 5 ms low
LEAD_TICKS = 2000  # 0.2 s of the safe codes first (the world and the pacing settle)
WAVE_TICKS = 3000  # 0.3 s of the drive waveform
TAIL_TICKS = STEP_TICKS  # a card: the safe codes after the waveform (its delayed read-back)
MAX_DELAY_TICKS = STEP_TICKS - 5  # a card: a longer predicted delay would blur the steps


@njit(cache=True, nogil=True)
def write_pattern(ring: np.ndarray, pattern: np.ndarray, t0_ns: int, period_ns: int,
                  strategy: int, margin_ns: int, wrote_ns: np.ndarray) -> None:
    """One row of ``pattern`` per tick into the DAC ring, paced; when each was written."""
    for k in range(pattern.shape[0]):
        wait_until(tick_start_ns(t0_ns, k, period_ns), strategy, margin_ns)
        dac_write(ring, pattern[k], k)
        wrote_ns[k] = monotonic_ns()


class Readback(NamedTuple):
    """What the card's paced loop records, one entry per tick (all preallocated)."""

    due_ns: np.ndarray  # int64: when the tick was due (the card's sample clock's wake
    #                     when the card paces the loop)
    wrote_ns: np.ndarray  # int64: when the tick published its sample into the DAC ring
    read_v: np.ndarray  # float64: the analog input's reading after the card write (NaN:
    #                     the read failed)
    read_ns: np.ndarray  # int64: the read call's midpoint, CLOCK_MONOTONIC
    read_cost_ns: np.ndarray  # int64: how long the read call took


def readback_new(n: int) -> Readback:
    """A :class:`Readback` of ``n`` ticks (NaN readings until read)."""
    z = lambda: np.zeros(n, np.int64)  # noqa: E731
    return Readback(z(), z(), np.full(n, np.nan), z(), z())


@njit(cache=True, nogil=True)
def write_read_pattern(ring: np.ndarray, pattern: np.ndarray, pace: Pacing, dev: DeviceIO,
                       ai: AnalogIn, rb: Readback) -> None:
    """One row of ``pattern`` per tick into the DAC ring, the card written, the wired
    input read: paced by the host's clock, or by the card's sample clock when it paces
    the loop (as the flight loop is, ``hil.rig.loop_stages.wait_for_clock``)."""
    for k in range(pattern.shape[0]):
        if dev.words[DIO_PACE] == PACE_DEVICE:
            device_wait(dev, ring)
            rb.due_ns[k] = monotonic_ns()
        else:
            due = tick_start_ns(pace.t0_ns, k, pace.period_ns)
            rb.due_ns[k] = due
            wait_until(due, pace.strategy, pace.margin_ns)
        dac_write(ring, pattern[k], k)
        rb.wrote_ns[k] = monotonic_ns()
        device_output(dev, ring)
        t = monotonic_ns()
        rb.read_v[k] = analog_read(ai)
        t1 = monotonic_ns()
        rb.read_ns[k] = t + (t1 - t) // 2
        rb.read_cost_ns[k] = t1 - t


def build_pattern(cfg: RigConfig, channel: int, safe: np.ndarray, code_max: int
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


def _dac_volts(cfg: RigConfig, codes: np.ndarray) -> np.ndarray:
    lo, hi = (float(v) for v in cfg["dac"]["range_V"])
    code_max = (1 << int(cfg["dac"]["resolution_bits"])) - 1
    return lo + (hi - lo) * np.asarray(codes, np.float64) / code_max


def _edge_latencies(pattern: np.ndarray, channel: int, wrote_v: np.ndarray,
                    read_v: np.ndarray, read_ns: np.ndarray, wrote_ns: np.ndarray,
                    wave_k0: int) -> tuple[list[int], list[int]]:
    """Per step edge seen: (latency ns, ticks after the write). An edge is seen at the
    first read within the step's hold that crossed the midpoint between the old and the
    new level (a NaN reading crosses nothing)."""
    lat, ticks = [], []
    for k in _edges(pattern, channel, LEAD_TICKS - 1, wave_k0):
        old, new = wrote_v[k - 1], wrote_v[k]
        mid = 0.5 * (old + new)
        win = read_v[k:k + STEP_TICKS]
        seen = np.flatnonzero(win >= mid if new > old else win <= mid)
        if len(seen):
            j = k + int(seen[0])
            lat.append(int(read_ns[j]) - int(wrote_ns[k]))
            ticks.append(int(seen[0]))
    return lat, ticks


def _analyse(cfg: RigConfig, pattern: np.ndarray, commanded: np.ndarray, wave_k0: int,
             channel: int, *, due_ns: np.ndarray, wrote_ns: np.ndarray, read_v: np.ndarray,
             read_ns: np.ndarray, delay_ns: float, align: int | None, keep: np.ndarray
             ) -> dict[str, Any]:
    """Both paths' analysis, in volts: latency and jitter per step edge against the
    expected ``delay_ns``, the waveform's read-back (shifted by ``align`` ticks, None:
    by the median ticks the edges took; only where ``keep`` over the waveform's ticks)
    against what the tick wrote and what the drive commanded."""
    dt = float(cfg["sim"]["dt_s"])
    lo, hi = (float(v) for v in cfg["dac"]["range_V"])
    code_max = (1 << int(cfg["dac"]["resolution_bits"])) - 1
    lsb = (hi - lo) / code_max
    wrote_v = _dac_volts(cfg, pattern[:, channel])
    lat, ticks = _edge_latencies(pattern, channel, wrote_v, read_v, read_ns, wrote_ns, wave_k0)
    lat_us = np.asarray(lat, np.float64) / 1e3
    n = len(wrote_ns)
    late_us = (wrote_ns - due_ns[:n]) / 1e3
    shift = int(np.median(ticks)) if align is None and ticks else int(align or 0)
    w = np.arange(wave_k0, wave_k0 + WAVE_TICKS)
    w = w[keep & (w + shift < len(read_v))]
    got_v = read_v[w + shift]
    ok = np.isfinite(got_v)
    w, got_v = w[ok], got_v[ok]
    want_v = wrote_v[w]
    err = got_v - want_v
    n_edges = len(_edges(pattern, channel, LEAD_TICKS - 1, wave_k0))
    rms = (lambda x: float(np.sqrt(np.mean(x ** 2))) if len(x) else None)  # noqa: E731
    out = {
        "channel": channel, "channel_name": next(n for n, c in CHANNELS.items() if c == channel),
        "ticks": int(pattern.shape[0]),
        # how late the writer wrote (a stalled host writes late: its edges read late)
        "writer_late_us": {"p50": float(np.median(late_us)), "max": float(late_us.max()),
                           # written after half a period: the world's sample missed it
                           "over_half_period": float(np.mean(late_us > 0.5e6 * dt))},
        "edges": int(n_edges),
        "edges_seen": int(len(lat)),
        "latency_us": ({"median": float(np.median(lat_us)), "mean": float(lat_us.mean()),
                        "min": float(lat_us.min()), "max": float(lat_us.max()),
                        "jitter_std": float(lat_us.std())} if len(lat) else None),
        "configured_delay_us": delay_ns / 1e3,
        "waveform": {
            "samples": int(len(w)), "aligned_ticks": shift,
            "rms_vs_written_V": rms(err),
            "offset_V": float(np.mean(err)) if len(err) else None,
            "rms_vs_commanded_V": rms(got_v - commanded[w]),
            "predicted_quantisation_V": float(lsb / np.sqrt(12.0)),
            "amplitude_V": float(np.ptp(want_v) / 2.0) if len(w) else None},
    }
    lat_ok = out["latency_us"] is not None and \
        abs(out["latency_us"]["median"] - out["configured_delay_us"]) < dt * 1e6
    out["verdict"] = {"latency_within_one_tick": bool(lat_ok),
                      "every_edge_seen": out["edges_seen"] == out["edges"]}
    return out


def analyse(cfg: RigConfig, pattern: np.ndarray, commanded: np.ndarray, wave_k0: int,
            channel: int, wrote_ns: np.ndarray, read: np.ndarray, t0_ns: int
            ) -> dict[str, Any]:
    """The loopback world's read-back (``read``: the codes the world fed its amplifier,
    sampled at ``t0 + k*P + P/2``): latency and jitter per step edge, the waveform's
    read-back errors."""
    period = int(round(float(cfg["sim"]["dt_s"]) * 1e9))
    n = pattern.shape[0]
    due = t0_ns + np.arange(n, dtype=np.int64) * period
    late_ns = wrote_ns - due
    # the waveform's samples written before the analog input sampled them (a sample a
    # stalled writer wrote later is rightly read as the one before it: not the DAC's)
    w = np.arange(wave_k0, wave_k0 + WAVE_TICKS)
    keep = late_ns[w] < period // 2
    out = _analyse(cfg, pattern, commanded, wave_k0, channel, due_ns=due, wrote_ns=wrote_ns,
                   read_v=_dac_volts(cfg, read[:, channel]), read_ns=due + period // 2,
                   delay_ns=period / 2,  # the world samples half a tick late
                   align=0, keep=keep)
    wf = out["waveform"]
    wk = w[keep]
    wf["written_late"] = int(WAVE_TICKS - len(wk))
    wf["mismatched_samples"] = int(np.count_nonzero(read[wk, channel] != pattern[wk, channel]))
    return out


def analyse_readback(cfg: RigConfig, pattern: np.ndarray, commanded: np.ndarray, wave_k0: int,
                     channel: int, rb: Readback, delay_s: float, input_lsb_v: float
                     ) -> dict[str, Any]:
    """A card's read-back (``rb``, from ``write_read_pattern``) in volts: the latency of
    each step edge (the midpoint rule) judged against the backend's predicted output
    delay ``delay_s``, the waveform's read-back aligned by the ticks the edges took, its
    prediction the DAC's quantisation plus the input's (``input_lsb_v``)."""
    w = np.arange(wave_k0, wave_k0 + WAVE_TICKS)
    out = _analyse(cfg, pattern, commanded, wave_k0, channel, due_ns=rb.due_ns,
                   wrote_ns=rb.wrote_ns, read_v=rb.read_v, read_ns=rb.read_ns,
                   delay_ns=delay_s * 1e9, align=None, keep=np.ones(len(w), bool))
    wf = out["waveform"]
    wf["read_failed"] = int(np.count_nonzero(~np.isfinite(rb.read_v)))
    q_in = float(input_lsb_v) / np.sqrt(12.0)
    wf["predicted_input_quantisation_V"] = q_in
    # what reading a written code back should differ by, and the drive's volts: each
    # converter's rounding, independent, added in quadrature (noise, offset and gain
    # errors of a real card come on top)
    wf["predicted_vs_written_V"] = q_in
    wf["predicted_vs_commanded_V"] = float(np.hypot(wf["predicted_quantisation_V"], q_in))
    cost = rb.read_cost_ns / 1e3
    out["read_cost_us"] = {"p50": float(np.median(cost)), "max": float(cost.max())}
    return out


def _first_line(exc: BaseException) -> str:
    return next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)


def _pad() -> Any:
    return flight_from_dict({"waypoints_m": [[0.0, 0.0, 0.0]], "segment_times_s": [],
                             "hover_before_s": 0.0, "hover_after_s": 1.0}, "pad")


def run_io_loopback(cfg: RigConfig, channel: str = "left", progress=None) -> dict[str, Any]:
    """The whole test, with the flight's pacing: through a hardware backend's card and
    its wired analog input, or else on the loopback world; the result dict. A card whose
    config names no input is refused (:class:`RigError`, one line naming the key)."""
    say = progress or (lambda m: None)
    if channel not in CHANNELS:
        raise ValueError(f"--channel {channel!r}: one of {', '.join(CHANNELS)}")
    ch = CHANNELS[channel]
    cfg = cfg.replace({"sim.actuators": "volts"})
    cls = dac_registry.driver_class(cfg["dac"]["backend"])
    if not cls.hardware:
        return _on_the_loopback_world(cfg, ch, channel, say)
    try:
        cls.check_loopback_input(cfg)  # before anything is opened
    except BackendConfigError as exc:
        raise RigError(f"io-loopback: {exc}") from None
    return _on_a_card(cfg, ch, channel, say)


def _on_a_card(cfg: RigConfig, ch: int, channel: str, say) -> dict[str, Any]:
    """The card written by the paced loop and its wired input read after each write (no
    simulated world: the rig's world ``none``)."""
    dt = float(cfg["sim"]["dt_s"])
    period = int(round(dt * 1e9))
    rig = Rig(cfg, "none", progress=say)
    with rig:
        try:
            rig.configure(_pad(), None)
            drv = rig.driver
            ai = drv.loopback_input()
        # what the card or its input lacks, its library missing: the backends' one line
        except (BackendConfigError, RuntimeError, OSError) as exc:
            raise RigError(f"io-loopback: {_first_line(exc)}") from None
        if ai is None:
            raise RigError(f"io-loopback: dac.backend {drv.name!r} hands no analog input to "
                           "read back")
        delay_s = float(drv.output_delay_s())
        if not 0 <= delay_s <= MAX_DELAY_TICKS * dt:
            raise RigError(f"io-loopback: {drv.name} predicts its outputs show a write "
                           f"{delay_s * 1e3:.2f} ms later; the steps (held "
                           f"{STEP_TICKS * dt * 1e3:.1f} ms) time delays up to "
                           f"{MAX_DELAY_TICKS * dt * 1e3:.1f} ms (a shorter write-ahead?)")
        caps = drv.capabilities
        safe = np.asarray(caps.safe_codes, np.int64)
        pattern, commanded, _, wave_k0 = build_pattern(cfg, ch, safe, caps.code_max)
        # the safe codes after the waveform: its delayed read-back, and the card left safe
        pattern = np.vstack([pattern, np.tile(safe, (TAIL_TICKS, 1))])
        commanded = np.concatenate([commanded, np.full(TAIL_TICKS, np.nan)])
        n = pattern.shape[0]
        rb = readback_new(n)
        dev = drv.device_io()
        # compile (or load) before the clock starts, touching no card: a stage of the
        # same types that does nothing, one tick (the ring is not armed yet)
        write_read_pattern(drv.out_buf, pattern[:1], Pacing(period, 0, STRATEGIES["sleep"], 0),
                           device_io_none(), analog_in_none(), readback_new(1))
        rig.activate()
        rig.arm()
        plan = rig.plan
        say(f"io-loopback: {n} ticks on channel {channel} through {drv.name}, read back on "
            "its analog input ...")
        rig.start_loop(lambda t0: write_read_pattern(
            drv.out_buf, pattern, Pacing(period, t0, plan.strategy_code, plan.margin_ns), dev,
            ai, rb), "hil-io-loopback")
        rig.wait_started()
        rig.thread.join(n * dt + 30.0)
        device = drv.counters()
        inp = analog_in_counters(ai)
        rig.deactivate()
    if rig.loop_error is not None:
        raise rig.loop_error
    res = analyse_readback(cfg, pattern, commanded, wave_k0, ch, rb, delay_s, inp["lsb_V"])
    res["pacing"] = {"strategy": plan.pacing.strategy, "margin_us": plan.pacing.margin_us,
                     "fifo_priority": plan.pacing.fifo_priority,
                     "paced_by": "card" if dev.words[DIO_PACE] == PACE_DEVICE else "host"}
    res["world"] = "none"
    res["backend"] = drv.name
    res["input"] = inp
    res["device"] = device
    write_errors = int(device.get("errors", 0) or 0)
    res["verdict"]["no_failed_io"] = inp["errors"] == 0 and write_errors == 0
    return res


def _on_the_loopback_world(cfg: RigConfig, ch: int, channel: str, say) -> dict[str, Any]:
    """The loopback world's simulated analog input (what it fed its amplifier)."""
    dt = float(cfg["sim"]["dt_s"])
    period = int(round(dt * 1e9))
    pad = _pad()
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
    card = res["world"] == "none"
    where = (f"through {res['backend']}, read back on its analog input" if card else
             f"on the {res['world']} world")
    paced = f", paced by the {res['pacing']['paced_by']}" if card else ""
    lines = [f"io-loopback {where}, channel {res['channel_name']} "
             f"({res['ticks']} ticks, pacing {res['pacing']['strategy']}{paced}; the writer "
             f"wrote {res['writer_late_us']['p50']:.1f} us after each tick's start, at most "
             f"{res['writer_late_us']['max']:.1f} us):"]
    expected = "predicted output delay" if card else "configured delay"
    if lat:
        lines.append(f"  step latency  median {lat['median']:.1f} us  mean {lat['mean']:.1f}  "
                     f"min {lat['min']:.1f}  max "
                     f"{lat['max']:.1f}  jitter (std) {lat['jitter_std']:.1f} us over "
                     f"{res['edges_seen']}/{res['edges']} edges; {expected} "
                     f"{res['configured_delay_us']:.1f} us "
                     f"({'within' if v['latency_within_one_tick'] else 'NOT within'} one tick)")
    else:
        lines.append(f"  step latency  no edge seen of {res['edges']}")
    uv = (lambda x: "-" if x is None else f"{x * 1e6:.1f}")  # noqa: E731
    if card:
        inp = res["input"]
        lines.append(f"  waveform      {wf['samples']} samples read back {wf['aligned_ticks']} "
                     f"ticks after their write ({wf['read_failed']} reads failed), amplitude "
                     f"{_f3(wf['amplitude_V'])} V: RMS {uv(wf['rms_vs_written_V'])} uV against "
                     f"what the tick wrote (offset {uv(wf['offset_V'])} uV; the input's "
                     f"quantisation predicts {uv(wf['predicted_vs_written_V'])} uV), "
                     f"{uv(wf['rms_vs_commanded_V'])} uV against the drive's volts (the DAC's "
                     f"and the input's quantisation predict {uv(wf['predicted_vs_commanded_V'])}"
                     " uV; the card's noise and offset come on top)")
        lines.append(f"  input         {inp['reads']} reads of [{inp['range_V'][0]:g}, "
                     f"{inp['range_V'][1]:g}] V (LSB {uv(inp['lsb_V'])} uV), {inp['errors']} "
                     f"failed (last code {inp['last_error']}), {inp['clipped']} at the range's "
                     f"ends; a read takes {res['read_cost_us']['p50']:.1f} us (p50), "
                     f"{res['read_cost_us']['max']:.1f} us (max)"
                     + ("" if v["no_failed_io"] else "; FAILED CALLS (reads or card writes)"))
    else:
        lines.append(f"  waveform      {wf['samples']} samples (+{wf['written_late']} written "
                     f"after their sample time), amplitude {_f3(wf['amplitude_V'])} V: "
                     f"{wf['mismatched_samples']} read back other than written, RMS "
                     f"{uv(wf['rms_vs_written_V'])} uV against the codes, "
                     f"{uv(wf['rms_vs_commanded_V'])} uV against the drive's volts "
                     f"(quantisation predicts {uv(wf['predicted_quantisation_V'])} uV)")
    return "\n".join(lines)


def _f3(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"

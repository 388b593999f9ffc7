"""hil-bench --io-loopback on the loopback world: the bring-up test measures what the
world's simulated analog input is configured to do (it samples the DAC half a period
after each tick), and the waveform comes back as written, within the DAC's
quantisation of what the drive commanded.

On a card the analysis is in volts with a threshold (the midpoint rule), checked here
on synthetic read-backs (a delayed, noisy, offset copy of the pattern), and the
compiled write-then-read loop is run against C doubles of Comedi's write and read
joined by a simulated wire (a test tool, not a device). The card itself is in the
``hardware`` test at the end (``HIL_COMEDI_DEVICE`` / ``HIL_NIDAQ_DEVICE`` with
``HIL_*_LOOPBACK_INPUT``).
"""

from __future__ import annotations

import ctypes
import os

import numpy as np
import pytest

from hil.core.config import load_config
from hil.tools.io_loopback import (
    LEAD_TICKS,
    STEP_TICKS,
    STEPS,
    TAIL_TICKS,
    WAVE_TICKS,
    Readback,
    analyse,
    analyse_readback,
    build_pattern,
    readback_new,
)
from tests.support.realtime import rt_config

P_NS = 100_000  # the shipped tick


@pytest.mark.rt  # the world process and the paced writer
def test_the_loopback_world_reads_back_the_step_after_its_configured_delay():
    from hil.rig.preflight import PreflightRefused
    from hil.tools.io_loopback import run_io_loopback

    try:
        res = run_io_loopback(rt_config(), "left")
    except PreflightRefused as exc:
        pytest.skip(f"pre-flight check refused on this machine: {exc}")
    late = res["writer_late_us"]
    if late["max"] > 4000.0:  # the overload rule's hold: a stalled host
        pytest.skip(f"this machine stalled the writer ({late['max']:.0f} us "
                    "late at most): the read-back shows the stall, not the DAC's delay")
    # a starved writer (its samples miss their reads) while its typical write is prompt:
    # the host's tail, not a slow writer of ours (that shows in the median, and fails)
    if late["over_half_period"] > 0.1 and late["p50"] < 0.5 * P_NS / 1e3:
        share = 100 * late["over_half_period"]
        pytest.skip(f"this machine held the writer off its CPU: {share:.0f} % of its writes "
                    f"came after half a period (p50 {late['p50']:.0f} us)")
    lat = res["latency_us"]
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    # the world samples at t0 + k P + P/2: 50 us after the tick's start, less how long
    # after its start the writer wrote (a few us). A write later than P/2 (a host's
    # jitter: a fresh-clone run saw one 96 us late) is read at the next tick's midpoint,
    # 50-150 us less its lateness: never more than one period after the write
    assert abs(lat["median"] - res["configured_delay_us"]) < 100.0
    assert lat["median"] <= 50.0 + 1.0
    assert lat["max"] <= 100.0 + 1.0
    wf = res["waveform"]
    assert wf["samples"] > 0.9 * 3000  # written before their sample time
    assert wf["mismatched_samples"] == 0 and wf["rms_vs_written_V"] == 0.0
    q = wf["predicted_quantisation_V"]
    assert 0.7 * q < wf["rms_vs_commanded_V"] < 1.3 * q  # uniform rounding, 3000 samples
    assert res["verdict"] == {"latency_within_one_tick": True, "every_edge_seen": True}


def test_the_analysis_finds_a_delay_that_is_there():
    """The judge can fail: a read-back delayed by three ticks reads three ticks late."""
    import numpy as np

    from hil.core.config import load_config

    cfg = load_config()
    safe = np.array([0, 0, 0])
    pat, commanded, _, wave_k0 = build_pattern(cfg, 1, safe, 65535)
    read = np.roll(pat, 3, axis=0)
    read[:3] = safe
    wrote = np.arange(len(pat)) * 100_000 + 2_000  # 2 us into each tick
    res = analyse(cfg, pat, commanded, wave_k0, 1, wrote, read, 0)
    assert res["latency_us"]["median"] == pytest.approx(3 * 100 + 50 - 2, abs=0.01)
    assert res["verdict"]["latency_within_one_tick"] is False
    assert res["waveform"]["mismatched_samples"] > 0


# -- a card: the volts-domain analysis ---------------------------------------------------
def _synthetic(cfg: dict, delay_ticks: int, offset_v: float, noise_v: float
               ) -> tuple[np.ndarray, np.ndarray, int, Readback]:
    """The card path's pattern (with its tail of safe codes) and a read-back of it: the
    written volts ``delay_ticks`` later, offset and noisy; each tick written 3 us after
    it was due and read 8 us after that."""
    safe = np.zeros(3, np.int64)
    pat, commanded, _, wave_k0 = build_pattern(cfg, 1, safe, 65535)
    pat = np.vstack([pat, np.tile(safe, (TAIL_TICKS, 1))])
    commanded = np.concatenate([commanded, np.full(TAIL_TICKS, np.nan)])
    n = len(pat)
    lo, hi = cfg["dac"]["range_V"]
    v = lo + (hi - lo) * pat[:, 1] / 65535
    rb = readback_new(n)
    rb.due_ns[:] = 1_000_000 + np.arange(n) * P_NS
    rb.wrote_ns[:] = rb.due_ns + 3_000
    rb.read_ns[:] = rb.wrote_ns + 8_000
    rb.read_cost_ns[:] = 4_000
    late = np.concatenate([np.full(delay_ticks, v[0]), v[:n - delay_ticks]])
    rb.read_v[:] = late + offset_v + np.random.default_rng(1).normal(0.0, noise_v, n)
    return pat, commanded, wave_k0, rb


def test_the_volts_analysis_recovers_a_delayed_noisy_offset_copy():
    cfg = load_config()
    pat, commanded, wave_k0, rb = _synthetic(cfg, 3, 0.004, 0.002)
    res = analyse_readback(cfg, pat, commanded, wave_k0, 1, rb, 3 * P_NS * 1e-9, 20.0 / 65536)
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    lat = res["latency_us"]
    # the third read after each write is the first past the midpoint: 3 ticks + 8 us
    assert lat["median"] == pytest.approx(3 * 100 + 8, abs=1e-6)
    assert abs(lat["median"] - 300) < 100 and lat["jitter_std"] < 1e-6
    assert res["verdict"] == {"latency_within_one_tick": True, "every_edge_seen": True}
    wf = res["waveform"]
    assert wf["aligned_ticks"] == 3 and wf["samples"] == WAVE_TICKS and wf["read_failed"] == 0
    assert wf["offset_V"] == pytest.approx(0.004, abs=2e-4)
    assert wf["rms_vs_written_V"] == pytest.approx(np.hypot(0.004, 0.002), rel=0.05)
    q_dac = 3.0 / 65535 / np.sqrt(12)
    assert wf["predicted_quantisation_V"] == pytest.approx(q_dac)
    assert wf["predicted_vs_commanded_V"] == pytest.approx(np.hypot(q_dac, 20 / 65536 / 12**.5))
    assert res["read_cost_us"] == {"p50": 4.0, "max": 4.0}
    # the judge can fail: the same read-back against a card that predicts no delay
    res0 = analyse_readback(cfg, pat, commanded, wave_k0, 1, rb, 0.0, 20.0 / 65536)
    assert res0["verdict"]["latency_within_one_tick"] is False


def test_an_edge_is_seen_at_the_first_read_past_the_midpoint():
    cfg = load_config()
    pat, commanded, wave_k0, rb = _synthetic(cfg, 0, 0.0, 0.0)
    up, down = LEAD_TICKS, LEAD_TICKS + STEP_TICKS  # the first rising and falling edges
    step = 0.75  # a quarter of the shipped 0..3 V range
    rb.read_v[up:up + 4] = step * np.array([0.2, 0.45, 0.55, 0.9])  # a slow rise
    rb.read_v[down:down + 3] = step * np.array([0.7, 0.5, 0.1])  # at the midpoint: crossed
    res = analyse_readback(cfg, pat, commanded, wave_k0, 1, rb, 0.0, 20.0 / 65536)
    lat = res["latency_us"]
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    assert (lat["min"], lat["median"], lat["max"]) == pytest.approx((8.0, 8.0, 208.0))
    assert lat["mean"] == pytest.approx((38 * 8 + 208 + 108) / 40)


def test_failed_reads_see_no_edge_and_leave_the_waveform():
    cfg = load_config()
    pat, commanded, wave_k0, rb = _synthetic(cfg, 0, 0.0, 0.0)
    rb.read_v[LEAD_TICKS:LEAD_TICKS + STEP_TICKS] = np.nan  # the first edge's hold
    rb.read_v[wave_k0 + 10:wave_k0 + 20] = np.nan
    res = analyse_readback(cfg, pat, commanded, wave_k0, 1, rb, 0.0, 20.0 / 65536)
    assert res["edges_seen"] == res["edges"] - 1
    assert res["verdict"]["every_edge_seen"] is False
    wf = res["waveform"]
    assert wf["samples"] == WAVE_TICKS - 10 and wf["read_failed"] == STEP_TICKS + 10
    assert wf["rms_vs_written_V"] == 0.0


def test_a_card_without_its_input_is_refused_before_anything_opens():
    from hil.rig.rig import RigError
    from hil.tools.io_loopback import run_io_loopback

    for backend in ("comedi", "nidaq"):
        with pytest.raises(RigError, match=rf"^io-loopback: config key '{backend}"
                           r"\.loopback_input': names no "):
            run_io_loopback(load_config(overrides=[f'dac.backend="{backend}"']))


# -- a card: the compiled loop against C doubles joined by a wire ------------------------
HANDLE = 0x5EED0000
C_WRITE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint,
                           ctypes.c_uint, ctypes.c_uint, ctypes.c_uint)
C_READ = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint,
                          ctypes.c_uint, ctypes.c_uint, ctypes.POINTER(ctypes.c_uint))


class Wire:
    """comedi_data_write and comedi_data_read as C callbacks joined by a wire from AO
    channel 1 to AI channel 0 (a test tool, not a device): a read sees the last code
    written to channel 1."""

    def __init__(self) -> None:
        self.level = 0
        self.calls: list[tuple] = []
        self._w = C_WRITE(self._write)
        self._r = C_READ(self._read)

    def _write(self, h, s, ch, r, aref, data):
        if len(self.calls) < 40:
            self.calls.append(("write", ch, data))
        if ch == 1:
            self.level = data
        return 1

    def _read(self, h, s, ch, r, aref, out):
        if len(self.calls) < 40:
            self.calls.append(("read", ch))
        out[0] = self.level
        return 1

    def addresses(self) -> tuple[int, int]:
        return (ctypes.cast(self._w, ctypes.c_void_p).value,
                ctypes.cast(self._r, ctypes.c_void_p).value)


@pytest.mark.rt  # the paced loop, 0.7 s on the host's clock
def test_the_compiled_loop_writes_the_card_then_reads_the_wire():
    import time

    from drivers.dac import ring as R
    from drivers.dac.analog_in import analog_in_counters, analog_in_none, comedi_input
    from drivers.dac.device_io import (
        DIO_CHAN,
        DIO_FN_WRITE,
        DIO_HANDLE,
        DIO_SUBDEVICE,
        IO_COMEDI,
        device_io_new,
        device_io_none,
    )
    from hil.core.pacing import STRATEGIES
    from hil.rig.loop_stages import Pacing
    from hil.tools.io_loopback import write_read_pattern

    cfg = load_config()
    safe = np.zeros(3, np.int64)
    pat, commanded, _, wave_k0 = build_pattern(cfg, 1, safe, 65535)
    pat = np.vstack([pat, np.tile(safe, (TAIL_TICKS, 1))])
    commanded = np.concatenate([commanded, np.full(TAIL_TICKS, np.nan)])
    wire = Wire()
    fn_write, fn_read = wire.addresses()
    dev = device_io_new(IO_COMEDI, 3, (0.0, 3.0), 65535)
    dev.words[DIO_FN_WRITE], dev.words[DIO_HANDLE], dev.words[DIO_SUBDEVICE] = (
        fn_write, HANDLE, 1)
    dev.words[DIO_CHAN:DIO_CHAN + 3] = [0, 1, 2]
    ai = comedi_input(fn_read, HANDLE, 0, 0, 0, 0, 65535, (0.0, 3.0))
    ring = R.new_ring(3, 64, [0, 0, 0])
    rb = readback_new(len(pat))
    # compiled (or loaded) first, with stages of the same types that do nothing (the ring
    # not armed yet: its write refused)
    write_read_pattern(ring, pat[:1], Pacing(P_NS, 0, STRATEGIES["sleep"], 0), device_io_none(),
                       analog_in_none(), readback_new(1))
    ring[R.H_ARMED] = 1
    t0 = time.monotonic_ns() + 2_000_000
    write_read_pattern(ring, pat, Pacing(P_NS, t0, STRATEGIES["sleep"], 0), dev, ai, rb)
    # each tick: the card written (three channels), then the wire read once
    assert wire.calls[:8] == [("write", 0, 0), ("write", 1, 0), ("write", 2, 0), ("read", 0),
                              ("write", 0, 0), ("write", 1, 0), ("write", 2, 0), ("read", 0)]
    assert np.all(rb.wrote_ns >= rb.due_ns) and np.all(rb.read_ns > rb.wrote_ns)
    assert analog_in_counters(ai)["reads"] == len(pat)
    res = analyse_readback(cfg, pat, commanded, wave_k0, 1, rb, 0.0, 3.0 / 65535)
    if res["writer_late_us"]["max"] > 4000.0:
        pytest.skip(f"this machine stalled the loop ({res['writer_late_us']['max']:.0f} us)")
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    assert res["verdict"] == {"latency_within_one_tick": True, "every_edge_seen": True}
    assert 0 < res["latency_us"]["median"] < 100  # read in the tick it was written
    wf = res["waveform"]
    assert wf["aligned_ticks"] == 0 and wf["samples"] == WAVE_TICKS
    assert wf["rms_vs_written_V"] < 1e-12  # the wire carries the code exactly
    q = wf["predicted_vs_commanded_V"]
    assert 0.5 * q < wf["rms_vs_commanded_V"] < 1.3 * q  # the DAC's rounding; the input's is 0


class WiredBoard:
    """libcomedi's function table as a board whose AO channel 1 (0..3 V, 16 bits) is
    wired to its AI channel 0 (+-10 V, 16 bits): a test tool standing in for the library
    and a card, never a device. The two calls the loop makes by address are C callbacks;
    the rest, called from Python, are plain functions of the same names."""

    AI, AO = 1, 2
    HANDLE = 0x5EED0000

    def __init__(self) -> None:
        from drivers.dac.comedi import ComediRange

        self.volts = 0.0  # on the wire
        self.writes = self.reads = 0
        self._ranges = {self.AO: ComediRange(0.0, 3.0, 0), self.AI: ComediRange(-10.0, 10.0, 0)}
        self._types = [self.AI, self.AO]
        self._text = ctypes.create_string_buffer(b"wired")
        self.comedi_data_write = C_WRITE(self._write)
        self.comedi_data_read = C_READ(self._read)
        self.comedi_open = lambda path: self.HANDLE
        self.comedi_close = lambda h: 0
        self.comedi_errno = lambda: 0
        self.comedi_strerror = lambda n: ctypes.addressof(self._text)
        self.comedi_get_driver_name = self.comedi_get_board_name = \
            lambda h: ctypes.addressof(self._text)
        self.comedi_get_n_subdevices = lambda h: len(self._types)
        self.comedi_get_subdevice_type = lambda h, s: self._types[s]
        self.comedi_find_subdevice_by_type = lambda h, t, start: self._types.index(t)
        self.comedi_get_n_channels = lambda h, s: 4
        self.comedi_get_maxdata = lambda h, s, ch: 65535
        self.comedi_get_n_ranges = lambda h, s, ch: 1
        self.comedi_get_range = lambda h, s, ch, r: ctypes.addressof(
            self._ranges[self._types[s]])

    def _write(self, h, s, ch, r, aref, data):
        self.writes += 1
        if ch == 1:
            self.volts = 3.0 * data / 65535
        return 1

    def _read(self, h, s, ch, r, aref, out):
        self.reads += 1
        out[0] = min(65535, max(0, round((self.volts + 10.0) / 20.0 * 65535)))
        return 1


@pytest.mark.rt  # the real-time rig's loop, 0.7 s
def test_run_io_loopback_through_a_comedi_card_double(monkeypatch):
    """The card path end to end (world none, the pre-flight and device checks, the
    compiled loop, the analysis, the report) with libcomedi and the card replaced by
    :class:`WiredBoard`."""
    from drivers.dac import comedi
    from hil.rig.preflight import PreflightRefused
    from hil.tools.io_loopback import format_report, run_io_loopback

    board = WiredBoard()
    monkeypatch.setattr(comedi, "load_library", lambda: board)
    cfg = rt_config('dac.backend="comedi"', "comedi.loopback_input=0")
    try:
        res = run_io_loopback(cfg, "left")
    except PreflightRefused as exc:
        pytest.skip(f"pre-flight check refused on this machine: {exc}")
    assert res["world"] == "none" and res["backend"] == "comedi"
    n = res["ticks"]
    assert n == LEAD_TICKS + 2 * STEPS * STEP_TICKS + WAVE_TICKS + TAIL_TICKS
    assert res["input"]["reads"] == n == board.reads and res["input"]["errors"] == 0
    assert res["input"]["range_V"] == [-10.0, 10.0]
    assert res["device"]["errors"] == 0 and res["pacing"]["paced_by"] == "host"
    if res["writer_late_us"]["max"] > 4000.0:
        pytest.skip(f"this machine stalled the loop ({res['writer_late_us']['max']:.0f} us)")
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    assert res["configured_delay_us"] == 0.0 and res["latency_us"]["median"] < 100.0
    assert res["verdict"] == {"latency_within_one_tick": True, "every_edge_seen": True,
                              "no_failed_io": True}
    wf = res["waveform"]
    assert wf["aligned_ticks"] == 0 and wf["samples"] == WAVE_TICKS
    q_in = 20.0 / 65535 / np.sqrt(12)  # the input's rounding of the wire's volts
    assert wf["predicted_vs_written_V"] == pytest.approx(q_in)
    # each reading rounded to the input's grid: off by at most half its LSB (the hover
    # waveform repeats every wingbeat, 73 distinct codes here: its rounding errors are a
    # few dozen fixed values, not LSB / sqrt(12)'s uniform spread)
    assert 0 < wf["rms_vs_written_V"] <= 0.5 * 20.0 / 65535
    report = format_report(res)
    assert report.startswith("io-loopback through comedi, read back on its analog input")
    assert "0 failed" in report and len(report.splitlines()) == 4


# -- on a card ---------------------------------------------------------------------------
CARDS = {"comedi": ("HIL_COMEDI_DEVICE", "HIL_COMEDI_LOOPBACK_INPUT"),
         "nidaq": ("HIL_NIDAQ_DEVICE", "HIL_NIDAQ_LOOPBACK_INPUT")}


@pytest.mark.hardware
@pytest.mark.rt
@pytest.mark.parametrize("backend", sorted(CARDS))
def test_on_a_card_the_wired_input_reads_back_the_pattern(backend):
    """The bring-up test itself on a card whose left output is wired to the input the
    variable names (``HIL_LAB_CONFIG``: the lab's config overlay, e.g. its [dac] range;
    the amplifier off)."""
    from hil.tools.io_loopback import run_io_loopback

    dev_var, in_var = CARDS[backend]
    device, wired = os.environ.get(dev_var, ""), os.environ.get(in_var, "")
    if not (device and wired):
        pytest.skip(f"{dev_var} and {in_var} name no card and no input wired back from its "
                    "left output")
    sets = [f'dac.backend="{backend}"', f'{backend}.device="{device}"']
    if backend == "comedi":
        sets.append(f"comedi.loopback_input={int(wired)}")
    else:
        chans = os.environ.get("HIL_NIDAQ_CHANNELS", "") or ",".join(
            f"{device}/ao{i}" for i in range(3))
        sets += ["nidaq.channels=[" + ", ".join(f'"{c.strip()}"' for c in chans.split(","))
                 + "]", f'nidaq.loopback_input="{wired}"']
    lab = os.environ.get("HIL_LAB_CONFIG", "")
    cfg = load_config([lab] if lab else None, overrides=sets)
    res = run_io_loopback(cfg, "left")
    assert res["world"] == "none" and res["backend"] == backend
    assert res["verdict"]["no_failed_io"], (res["input"], res["device"])
    assert res["edges_seen"] == res["edges"], res["latency_us"]
    assert res["verdict"]["latency_within_one_tick"], (res["latency_us"],
                                                       res["configured_delay_us"])
    lo, hi = cfg["dac"]["range_V"]
    assert res["waveform"]["rms_vs_written_V"] < 0.01 * (hi - lo), res["waveform"]

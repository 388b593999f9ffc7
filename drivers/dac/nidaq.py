"""The ``nidaq`` DAC backend: an NI-DAQmx analog-output card, written by the loop itself.

NI's own Python package ``nidaqmx`` (``pip install 'robobee-hil[nidaq]'``, with the
NI-DAQmx driver for Linux from NI) sets the card up at ``configure``; every tick the
compiled loop then calls NI's C library by address (``drivers.dac.device_io``, IO_NIDAQ:
``DAQmxWriteAnalogF64`` with one sample per channel and, when the card paces the loop,
``DAQmxWaitForNextSampleClock``), with no Python between the tick and the card.

Three timings (``[nidaq] timing``):

- ``hw_single_point``: a sample clock at the loop's rate (1 / ``sim.dt_s``) in NI's
  hardware-timed single-point mode; the card paces the loop (``PACE_DEVICE``: the loop
  waits for the card's sample clock, and the card's late flag is an overrun: late errors
  are made warnings, ``DAQmxSetRealTimeConvLateErrorsToWarnings``). One value per tick,
  no buffer: a stopped host stops the wings (``host_pause_tolerance_s`` 0).
- ``on_demand``: no sample clock; each write goes out when it is made (software timed,
  ``autoStart`` on the write; the task is started at configure, so no write pays for an
  implicit start), the host's clock paces the loop.
- ``write_ahead``: a continuous sample clock and a buffer of ``write_ahead_samples``,
  regeneration disallowed, prefilled with the safe volts at arm; the host's clock paces
  the loop, the card plays what was written ahead, so a host that pauses up to
  ``write_ahead_samples * sim.dt_s`` loses nothing, and every value reaches the outputs
  that much later (``latency_s``; safe() too). Two clocks: the host writes at its rate,
  the card plays at its own, so the queue drifts by their difference (tens of ppm: a
  sample every few seconds at 10 kHz); nothing here servoes it yet. The loop must not
  write before arm (the queue is filled with safe volts there).

The output range is ``[dac] range_V``; each channel's device must report an AO range
that contains it (``Device.ao_voltage_rngs``), or configure refuses in one line.

Safety: ``configure`` leaves the outputs at the safe volts (an on-demand write before
any timing is set). Where ``watchdog_s`` > 0 and the device has a watchdog that sets
analog-output expiration states, a watchdog task is armed with the safe volts
(0 V unless the safe codes say otherwise), and a thread of this backend resets it every
``watchdog_s / 4``: a dead host leaves the safe volts. Where there is none, the fact is
in :meth:`NidaqDac.arm_notes` for the rig to print at arm.

The bring-up test (``hil-bench --io-loopback``) reads back the analog input wired from
an output (``[nidaq] loopback_input``, e.g. "Dev1/ai0"): :meth:`NidaqDac.loopback_input`
adds a second task, one AI voltage channel at ``loopback_range_V`` with no sample clock
(on demand, started once, so each read is one conversion), which the loop reads through
``DAQmxReadAnalogF64`` by address (``drivers.dac.analog_in``); it is closed with the
backend. The device must have an AI range containing ``loopback_range_V``.

Errors: every ``nidaqmx`` error is one line naming the device or channel and the DAQmx
code (:class:`NidaqError`), a missing driver or package one line each, all raised at
configure; a failed call in the loop sets ``ERR_DEVICE`` in the ring's health word.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import importlib.util
import math
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.dac import ring
from drivers.dac.analog_in import AnalogIn, disable, nidaq_input
from drivers.dac.base import (
    BackendConfigError,
    DacCapabilities,
    DacDriver,
    DriverStateError,
    LifecycleState,
)
from drivers.dac.device_io import (
    DIO_AUTO_START,
    DIO_FN_WAIT,
    DIO_FN_WRITE,
    DIO_HANDLE,
    ERR_DEVICE,
    IO_NIDAQ,
    PACE_DEVICE,
    PACE_HOST,
    DeviceIO,
    device_counters,
    device_io_new,
    device_io_none,
)
from hil.core.config import RigConfig, require, section, shipped
from hil.core.sched import RealtimeSetup

__all__ = ["NidaqConfig", "NidaqDac", "NidaqError", "c_function_addresses",
           "c_late_errors_to_warnings", "c_read_address"]

TIMINGS = ("hw_single_point", "on_demand", "write_ahead")
# [nidaq] terminal_config -> the member of nidaqmx.constants.TerminalConfiguration (None:
# leave the channel's default)
TERMINALS = {"default": None, "RSE": "RSE", "differential": "DIFF",
             "pseudo-differential": "PSEUDO_DIFF"}
SAFE_TIMEOUT_S = 0.01  # the safe write waits at most this (write_ahead: one sample's room)
PREFILL_TIMEOUT_S = 1.0  # the write-ahead prefill, to a task that is not running
READ_TIMEOUT_S = 0.01  # the loopback input's on-demand read waits at most this
WATCHDOG_KICKS = 4  # watchdog resets per watchdog_s
WATCHDOG_NOT_SUPPORTED = -200662  # nidaqmx.error_codes.DAQmxErrors.WATCHDOG_TIMER_NOT_SUPPORTED
# nidaqmx.error_codes.DAQmxErrors: a write-ahead queue that ran dry (GEN_STOPPED_TO_PREVENT_
# [INTERMEDIATE_BUFFER_]REGEN_OF_OLD_SAMPLES, OUTPUT_FIFO_UNDERFLOW[_2], DAC_UNDERFLOW); at
# stop, after the host stopped writing, that is how a write-ahead flight ends
RAN_DRY = frozenset((-200290, -200291, -200621, -200016, -200018))
INSTALL_DRIVER = "install NI-DAQmx for Linux from NI (ni.com/downloads)"
INSTALL_PACKAGE = "pip install 'robobee-hil[nidaq]'"


class NidaqError(RuntimeError):
    """An NI-DAQmx failure, in one line naming the device or channel and the DAQmx code."""


@dataclass(frozen=True)
class NidaqConfig:
    """The ``[nidaq]`` table, with the tick period (the sample clock's rate)."""

    device: str  # the card's NI-DAQmx name: its watchdog, and the errors name it
    channels: tuple[str, ...]  # physical AO channels, drive order: bias, left, right
    terminal_config: str  # a key of TERMINALS
    timing: str  # one of TIMINGS
    write_ahead_samples: int  # timing = "write_ahead": samples per channel queued ahead
    watchdog_s: float  # the card's watchdog timeout; 0 = not armed
    dt_s: float  # sim.dt_s
    loopback_input: str  # the physical AI channel wired back (hil-bench --io-loopback); "": none
    loopback_range_v: tuple[float, float]  # its range, V
    loopback_terminal_config: str  # its terminal configuration, a key of TERMINALS

    def __post_init__(self) -> None:
        if self.timing not in TIMINGS:
            raise BackendConfigError("nidaq.timing", f"must be one of {', '.join(TIMINGS)}; "
                                     f"got {self.timing!r}")
        if self.terminal_config not in TERMINALS:
            raise BackendConfigError("nidaq.terminal_config", "must be one of "
                                     f"{', '.join(TERMINALS)}; got {self.terminal_config!r}")
        for ch in self.channels:
            if not ch or any(s in ch for s in ",:"):
                raise BackendConfigError("nidaq.channels", f"one physical channel per entry "
                                         f"(\"Dev1/ao0\"), got {ch!r}")
        if len(set(self.channels)) != len(self.channels):
            raise BackendConfigError("nidaq.channels", f"a channel appears twice in "
                                     f"{list(self.channels)}")
        if self.write_ahead_samples < 1 or self.watchdog_s < 0 or not self.dt_s > 0:
            raise BackendConfigError("nidaq.write_ahead_samples", "write_ahead_samples >= 1, "
                                     "watchdog_s >= 0 and sim.dt_s > 0 needed")
        ai = self.loopback_input
        if len(ai) > 128 or any(s in ai for s in ",:") or any(ord(x) < 32 for x in ai):
            raise BackendConfigError("nidaq.loopback_input", f"one physical AI channel "
                                     f"(\"Dev1/ai0\") or \"\" for none, got {ai!r:.80}")
        lo, hi = self.loopback_range_v
        if not (math.isfinite(lo) and math.isfinite(hi) and -1000 <= lo < hi <= 1000):
            raise BackendConfigError("nidaq.loopback_range_V", f"needs [lo, hi] volts with "
                                     f"-1000 <= lo < hi <= 1000, got {[lo, hi]}")
        if self.loopback_terminal_config not in TERMINALS:
            raise BackendConfigError("nidaq.loopback_terminal_config", "must be one of "
                                     f"{', '.join(TERMINALS)}; got "
                                     f"{self.loopback_terminal_config!r}")

    @classmethod
    def from_config(cls, cfg: RigConfig) -> NidaqConfig:
        """From a full loaded config (``[nidaq]``, ``sim.dt_s``); a missing key is a
        ``ConfigError`` naming it."""
        c = section(cfg, "nidaq")
        return cls(
            device=str(c["device"]),
            channels=tuple(str(ch) for ch in c["channels"]),
            terminal_config=str(c["terminal_config"]),
            timing=str(c["timing"]),
            write_ahead_samples=int(c["write_ahead_samples"]),
            watchdog_s=float(c["watchdog_s"]),
            dt_s=float(require(cfg, "sim.dt_s")),
            loopback_input=str(c["loopback_input"]),
            loopback_range_v=tuple(float(v) for v in c["loopback_range_V"]),
            loopback_terminal_config=str(c["loopback_terminal_config"]),
        )

    @classmethod
    def shipped(cls) -> NidaqConfig:
        """The shipped defaults (configs/default.toml), for callers without a config."""
        return cls.from_config(shipped())

    @property
    def rate_hz(self) -> float:
        """The sample clock's rate: the loop's."""
        return 1.0 / self.dt_s

    @property
    def latency_s(self) -> float:
        """What write-ahead adds between a tick's write and the outputs (0 otherwise)."""
        return self.write_ahead_samples * self.dt_s if self.timing == "write_ahead" else 0.0


# -- nidaqmx and NI's C library ----------------------------------------------------------
def _nidaqmx() -> Any:
    """The ``nidaqmx`` package, or one line saying how to install it."""
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.stream_writers
        import nidaqmx.system
        import nidaqmx.system.watchdog
        import nidaqmx.types
    except ImportError as exc:
        raise NidaqError(f"nidaq: the Python package nidaqmx is not installed ({exc}); "
                         f"{INSTALL_PACKAGE}") from None
    return nidaqmx


def c_function_addresses() -> tuple[int, int]:
    """The addresses of ``DAQmxWriteAnalogF64`` and ``DAQmxWaitForNextSampleClock`` in NI's
    C library, as nidaqmx loads it (``nidaqmx._lib.lib_importer``); the compiled device
    stage calls them (``hil.core.ccall``). The seam a test replaces with its doubles'."""
    from nidaqmx._lib import lib_importer

    lib = lib_importer.cdll  # raises DaqNotFoundError without the driver
    return (int(ctypes.cast(lib.DAQmxWriteAnalogF64, ctypes.c_void_p).value or 0),
            int(ctypes.cast(lib.DAQmxWaitForNextSampleClock, ctypes.c_void_p).value or 0))


def c_read_address() -> int:
    """The address of ``DAQmxReadAnalogF64`` in NI's C library, as nidaqmx loads it; the
    compiled loopback input calls it (``drivers.dac.analog_in``). A test seam."""
    from nidaqmx._lib import lib_importer

    lib = lib_importer.cdll  # raises DaqNotFoundError without the driver
    return int(ctypes.cast(lib.DAQmxReadAnalogF64, ctypes.c_void_p).value or 0)


def c_late_errors_to_warnings(handle: int) -> int:
    """``DAQmxSetRealTimeConvLateErrorsToWarnings(task, 1)`` in NI's C library (nidaqmx has
    no property for it): in hardware-timed single point a sample clock the loop missed is
    then a warning and the wait's ``isLate`` flag (an overrun the overload rule judges),
    not an error that fails the wait. Returns the DAQmx code (< 0 failed). A test seam."""
    from nidaqmx._lib import lib_importer

    fn = lib_importer.cdll.DAQmxSetRealTimeConvLateErrorsToWarnings
    return int(fn(ctypes.c_void_p(handle), ctypes.c_uint32(1)))


def handle_value(handle: Any) -> int:
    """The integer value of a task's ``TaskHandle`` (a ``ctypes.c_void_p`` from NI's C
    library interpreter), for the compiled path."""
    if isinstance(handle, ctypes.c_void_p):
        return int(handle.value or 0)
    if isinstance(handle, int) and not isinstance(handle, bool):
        return handle
    raise NidaqError(f"nidaq: the task's handle is {type(handle).__name__}, not a C "
                     "TaskHandle (a gRPC session?): the loop calls NI's C library directly")


def _first_line(text: str) -> str:
    return next((ln.strip() for ln in str(text).splitlines() if ln.strip()), "")


# what DAQmx's extended error information names, most precise first
_WHERE = tuple(re.compile(rf"^\s*{label}:\s*(\S.*?)\s*$", re.M) for label in (
    "Physical Channel Name", "Channel Name", "Physical Channel", "Device"))


def daq_line(exc: BaseException, where: str) -> str:
    """One line for a ``nidaqmx.errors.DaqError``: where (the channel the message names
    when we know none better), the DAQmx code and the message's first line."""
    if "/" not in where:  # the device was all we knew: the message may name more
        for pattern in _WHERE:
            m = pattern.search(str(exc))
            if m:
                where = m.group(1)
                break
    return f"nidaq: {where}: DAQmx error {getattr(exc, 'error_code', '?')}: {_first_line(exc)}"


class NidaqDac(DacDriver):
    """DAC backend whose hardware is an NI-DAQmx analog-output card (one task, 3 channels)."""

    name = "nidaq"
    needs_voltage_path = True  # the drive's volts, sample by sample
    hardware = True

    def __init__(
        self,
        capabilities: DacCapabilities | None = None,
        n_slots: int = 1024,
        config: NidaqConfig | None = None,
        threaded: bool = True,
        **overrides: Any,
    ) -> None:
        """``config`` (default: the shipped one) with ``overrides`` of its fields.
        ``threaded``: the watchdog's resets run on a thread of this backend (else the
        caller calls :meth:`kick`)."""
        c = dataclasses.replace(config if config is not None else NidaqConfig.shipped(),
                                **overrides)
        super().__init__(capabilities, n_slots=n_slots)
        caps = self.capabilities
        if len(c.channels) != caps.channels:
            raise BackendConfigError("nidaq.channels", f"needs {caps.channels} channels in "
                                     f"the drive's order (bias, left, right), got "
                                     f"{list(c.channels)}")
        self.config = c
        self.threaded = bool(threaded)
        self.task: Any = None  # nidaqmx.Task
        self.watchdog: Any = None  # nidaqmx.system.watchdog.WatchdogTask, where armed
        self.ai_task: Any = None  # nidaqmx.Task of the loopback input, once asked for
        self._ai: AnalogIn | None = None
        self._ai_running = False
        self._writer: Any = None  # AnalogMultiChannelWriter of the task
        self._dev: DeviceIO = device_io_none()
        self._running = False
        self._live = False  # write_ahead: live samples queued since the last safe write
        self._notes: list[str] = []
        self._task_mode: Any = None  # nidaqmx.constants.TaskMode, once imported
        self._safe_volts = np.array([caps.code_to_volts(k) for k in caps.safe_codes],
                                    np.float64)
        self._prefill = np.empty((caps.channels, 0), np.float64)
        self._kicker: threading.Thread | None = None
        self._stop = threading.Event()
        self._watchdog_started = False
        self.kicks = 0
        self.max_kick_gap_ns = 0
        self.ran_dry = 0  # write_ahead: stops that found the queue run dry

    # -- config --------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: RigConfig, **overrides: Any) -> NidaqDac:
        """From a full config: ``[dac]`` capabilities and ring, ``[nidaq]`` the card."""
        caps = DacCapabilities.from_section(section(cfg, "dac"))
        return cls(caps, n_slots=int(require(cfg, "dac.ring_slots")),
                   config=NidaqConfig.from_config(cfg), **overrides)

    @classmethod
    def check_config(cls, cfg: RigConfig) -> None:
        """The voltage path, a ``[nidaq]`` table this backend can run (3 channels), and
        the ``nidaqmx`` package (refused before anything is built)."""
        super().check_config(cfg)
        c = NidaqConfig.from_config(cfg)
        if len(c.channels) != 3:
            raise BackendConfigError("nidaq.channels", "needs 3 channels in the drive's "
                                     f"order (bias, left, right), got {list(c.channels)}")
        if importlib.util.find_spec("nidaqmx") is None:
            raise BackendConfigError("dac.backend", "\"nidaq\" needs the Python package "
                                     f"nidaqmx: {INSTALL_PACKAGE}")

    @classmethod
    def check_loopback_input(cls, cfg: RigConfig) -> None:
        """``nidaq.loopback_input`` must name the AI channel wired back (nothing opened)."""
        if not NidaqConfig.from_config(cfg).loopback_input:
            raise BackendConfigError("nidaq.loopback_input", "names no analog input (\"\"): set "
                                     "it to the physical AI channel wired back from the test "
                                     "output, e.g. \"Dev1/ai0\"")

    @classmethod
    def describe(cls, link: dict[str, Any]) -> str | None:
        """The human summary line of a flight's ``{"driver": ..}`` counters."""
        d = link.get("driver") or {}
        if "writes" not in d:
            return None
        return (f"NI-DAQmx   {d['timing']}: {d['writes']} writes, {d['errors']} failed "
                f"(last DAQmx code {d['last_error']}), {d['late']} late sample clocks; "
                f"watchdog {d['watchdog']}")

    # -- what the rig asks -----------------------------------------------------------
    @property
    def latency_s(self) -> float:
        """What write-ahead adds between the loop's write and the outputs (0 otherwise)."""
        return self.config.latency_s

    def host_pause_tolerance_s(self) -> float:
        """write_ahead: the samples queued ahead keep the waveform going that long; the
        other timings hold one value (0)."""
        return self.config.latency_s

    def device_io(self) -> DeviceIO:
        """The compiled device stage built at configure (none before, or after close)."""
        return self._dev

    def output_delay_s(self) -> float:
        """hw_single_point: a sample written in a tick goes out at the next sample clock,
        one period later; write_ahead: after the samples queued ahead; on_demand: at the
        write."""
        c = self.config
        return c.dt_s if c.timing == "hw_single_point" else c.latency_s

    def loopback_input(self) -> AnalogIn | None:
        """The AI channel ``nidaq.loopback_input`` names, as an on-demand task of its
        own, built once after configure (None when it names none); closed with the
        backend, after which it reads NaN."""
        c = self.config
        if not c.loopback_input:
            return None
        if self._ai is not None:
            return self._ai
        if self.task is None:
            raise DriverStateError(f"nidaq: loopback_input() needs a configured driver "
                                   f"(state {self.state.name})")
        nidaqmx = _nidaqmx()
        const = nidaqmx.constants
        ch = c.loopback_input
        lo, hi = c.loopback_range_v
        name = ch.lstrip("/").split("/")[0]
        try:
            with self._daq(ch):
                flat = [float(v) for v in nidaqmx.system.Device(name).ai_voltage_rngs]
            pairs = list(zip(flat[0::2], flat[1::2], strict=False))
            if not any(a <= lo and hi <= b for a, b in pairs):
                have = ", ".join(f"[{a:g}, {b:g}]" for a, b in pairs) or "none"
                raise BackendConfigError("nidaq.loopback_range_V", f"nidaq: {ch}: device "
                                         f"{name} has no AI range containing [{lo:g}, {hi:g}] "
                                         f"V; its AI ranges: {have} V")
            term = TERMINALS[c.loopback_terminal_config]
            with self._daq(ch):
                self.ai_task = task = nidaqmx.Task()
                chan = task.ai_channels.add_ai_voltage_chan(
                    ch, min_val=lo, max_val=hi, units=const.VoltageUnits.VOLTS,
                    terminal_config=const.TerminalConfiguration[term or "DEFAULT"])
                a, b = float(chan.ai_rng_low), float(chan.ai_rng_high)  # what the card chose
                bits = float(chan.ai_resolution)
                # started now: each read is one conversion, no implicit start and stop
                task.start()
                self._ai_running = True
                if not b > a:
                    a, b = lo, hi
                lsb = (b - a) / 2.0 ** bits if 1 <= bits <= 32 else math.nan
                self._ai = nidaq_input(c_read_address(), handle_value(task._handle),
                                       READ_TIMEOUT_S, (a, b), lsb)
        except BaseException:
            with contextlib.suppress(Exception):  # the first error is the one to see
                self._release_input()
            raise
        return self._ai

    def arm_notes(self) -> list[str]:
        """Lines for the rig to print at arm: what this card does not protect against."""
        return list(self._notes)

    def counters(self) -> dict[str, Any]:
        """The device stage's counters, the timing and its latency, the watchdog."""
        wd = "armed" if self.watchdog is not None else (
            "off" if self.config.watchdog_s <= 0 else "none")
        return {
            "timing": self.config.timing,
            "latency_ms": self.latency_s * 1e3,
            "host_pause_tolerance_ms": self.host_pause_tolerance_s() * 1e3,
            **device_counters(self._dev),
            "watchdog": wd,
            "watchdog_kicks": self.kicks,
            "stall_ms": self.max_kick_gap_ns / 1e6,  # what the card's watchdog saw
            "ran_dry": self.ran_dry,
            "last_error_text": self.last_error,
        }

    # -- errors ----------------------------------------------------------------------
    @contextlib.contextmanager
    def _daq(self, where: str | None = None) -> Iterator[None]:
        """nidaqmx's exceptions, as one line each (:class:`NidaqError`)."""
        try:
            yield
        except (NidaqError, BackendConfigError):
            raise
        except Exception as exc:
            raise self._mapped(exc, where or self.config.device) from None

    @staticmethod
    def _mapped(exc: BaseException, where: str) -> Exception:
        kind = type(exc).__name__
        if kind == "DaqNotFoundError":
            return NidaqError(f"nidaq: the NI-DAQmx driver is not installed: "
                              f"{_first_line(exc).rstrip('.')}; {INSTALL_DRIVER}")
        if kind == "DaqNotSupportedError":
            return NidaqError(f"nidaq: {_first_line(exc)}")
        if kind == "DaqFunctionNotSupportedError":
            return NidaqError(f"nidaq: {where}: {_first_line(exc)}")
        if isinstance(getattr(exc, "error_code", None), int):  # DaqError and its kin
            return NidaqError(daq_line(exc, where))
        if isinstance(exc, OSError):  # ctypes could not load the library it found
            return NidaqError(f"nidaq: the NI-DAQmx driver cannot be loaded: {exc}; "
                              f"{INSTALL_DRIVER}")
        return exc

    # -- hooks ---------------------------------------------------------------------
    def _on_configure(self) -> None:
        nidaqmx = _nidaqmx()
        const = nidaqmx.constants
        self._task_mode = const.TaskMode
        c = self.config
        self.out_buf[ring.H_DRIVER_ERROR] = 0
        self._notes = []
        self.kicks = 0
        self.max_kick_gap_ns = 0
        try:
            with self._daq():
                self._check_device(nidaqmx)
                self.task = task = nidaqmx.Task()
            lo, hi = self.capabilities.range_v
            chans = []
            for ch in c.channels:
                with self._daq(ch):
                    chan = task.ao_channels.add_ao_voltage_chan(
                        ch, min_val=lo, max_val=hi, units=const.VoltageUnits.VOLTS)
                    term = TERMINALS[c.terminal_config]
                    if term is not None:
                        chan.ao_term_cfg = const.TerminalConfiguration[term]
                chans.append(chan)
            with self._daq():
                writer = nidaqmx.stream_writers.AnalogMultiChannelWriter(task.out_stream,
                                                                         auto_start=True)
                writer.verify_array_shape = False  # no channel-count query per write
                # no timing yet (on demand): the outputs are at the safe volts now
                writer.write_one_sample(self._safe_volts, timeout=SAFE_TIMEOUT_S)
                self._writer = writer
                if c.timing == "hw_single_point":
                    task.timing.cfg_samp_clk_timing(
                        c.rate_hz, sample_mode=const.AcquisitionType.HW_TIMED_SINGLE_POINT)
                    code = c_late_errors_to_warnings(handle_value(task._handle))
                    if code < 0:
                        raise NidaqError(f"nidaq: {c.device}: DAQmx error {code}: "
                                         "DAQmxSetRealTimeConvLateErrorsToWarnings failed")
                    writer.auto_start = False
                elif c.timing == "write_ahead":
                    n = c.write_ahead_samples
                    task.timing.cfg_samp_clk_timing(
                        c.rate_hz, sample_mode=const.AcquisitionType.CONTINUOUS,
                        samps_per_chan=n)
                    task.out_stream.regen_mode = const.RegenerationMode.DONT_ALLOW_REGENERATION
                    task.out_stream.output_buf_size = n
                    self._prefill = np.ascontiguousarray(
                        np.repeat(self._safe_volts[:, None], n, axis=1))
                    writer.auto_start = False
                    self._onboard_fifo_small(nidaqmx, chans)
                task.control(const.TaskMode.TASK_COMMIT)  # resources and timing checked now
            self._watchdog_configure(nidaqmx)
            with self._daq():
                self._dev = self._build_device_io(task)
                if c.timing == "on_demand":
                    # started now, so each write is one (no implicit start and stop per
                    # write): what the device check times before arm is what flies
                    task.start()
                    self._running = True
            if c.timing == "write_ahead":
                self._notes.append(
                    f"{c.device}: timing write_ahead: the outputs lag the loop by "
                    f"{c.latency_s * 1e3:.1f} ms ({c.write_ahead_samples} samples), safe() too")
        except BaseException:
            with contextlib.suppress(Exception):  # the configure error is the one to see
                self._release()
            raise

    def _check_device(self, nidaqmx: Any) -> None:
        """Each channel's device has an AO range containing ``dac.range_V`` and, for a
        clocked timing, an AO sample clock in the mode asked for."""
        c = self.config
        lo, hi = self.capabilities.range_v
        seen: dict[str, Any] = {}
        for ch in c.channels:
            name = ch.lstrip("/").split("/")[0]
            if name in seen:
                continue
            with self._daq(ch):
                dev = seen[name] = nidaqmx.system.Device(name)
                flat = [float(v) for v in dev.ao_voltage_rngs]
            pairs = list(zip(flat[0::2], flat[1::2], strict=False))
            if not any(a <= lo and hi <= b for a, b in pairs):
                have = ", ".join(f"[{a:g}, {b:g}]" for a, b in pairs) or "none"
                raise BackendConfigError("dac.range_V", f"nidaq: {ch}: device {name} has no AO "
                                         f"range containing [{lo:g}, {hi:g}] V; its AO "
                                         f"ranges: {have} V")
            if c.timing == "on_demand":
                continue
            mode = "HW_TIMED_SINGLE_POINT" if c.timing == "hw_single_point" else "CONTINUOUS"
            with self._daq(ch):
                clocked = bool(dev.ao_samp_clk_supported)
                modes = [m.name for m in dev.ao_samp_modes] if clocked else []
            if mode not in modes:
                raise BackendConfigError("nidaq.timing", f"nidaq: {ch}: device {name} has no "
                                         f"AO sample mode {mode} (it has "
                                         f"{', '.join(modes) or 'software timing only'}); "
                                         "choose another nidaq.timing")

    def _onboard_fifo_small(self, nidaqmx: Any, chans: list[Any]) -> None:
        """write_ahead: the card's onboard FIFO filled only when empty, so it adds
        little to the latency (best effort: a note where the card refuses)."""
        cond = nidaqmx.constants.OutputDataTransferCondition.ON_BOARD_MEMORY_EMPTY
        for ch, chan in zip(self.config.channels, chans, strict=True):
            try:
                chan.ao_data_xfer_req_cond = cond
            except nidaqmx.errors.DaqError as exc:
                self._notes.append(f"{ch}: the onboard FIFO's transfer condition stays the "
                                   f"card's (DAQmx error {exc.error_code}): the FIFO may add "
                                   "up to its size to the write-ahead latency")

    def _watchdog_configure(self, nidaqmx: Any) -> None:
        c = self.config
        no_wd = "a dead host leaves the last value on the outputs"
        if c.watchdog_s <= 0:
            self._notes.append(f"{c.device}: watchdog not armed (nidaq.watchdog_s = 0): {no_wd}")
            return
        DaqError = nidaqmx.errors.DaqError  # noqa: N806
        try:
            wd = nidaqmx.system.watchdog.WatchdogTask(c.device, timeout=c.watchdog_s)
        except DaqError as exc:
            if exc.error_code != WATCHDOG_NOT_SUPPORTED:
                raise self._mapped(exc, c.device) from None
            self._notes.append(f"{c.device}: no hardware watchdog: {no_wd}")
            return
        except Exception as exc:
            raise self._mapped(exc, c.device) from None
        self.watchdog = wd
        states = [nidaqmx.types.AOExpirationState(
            physical_channel=ch, expiration_state=float(v),
            output_type=nidaqmx.constants.WatchdogAOExpirState.VOLTAGE)
            for ch, v in zip(c.channels, self._safe_volts, strict=True)]
        try:
            wd.cfg_watchdog_ao_expir_states(states)
        except DaqError as exc:
            self.watchdog = None
            with contextlib.suppress(Exception):
                wd.close()
            self._notes.append(f"{c.device}: no hardware watchdog for analog output (DAQmx "
                               f"error {exc.error_code}: {_first_line(exc)}): {no_wd}")

    def _build_device_io(self, task: Any) -> DeviceIO:
        c = self.config
        caps = self.capabilities
        fn_write, fn_wait = c_function_addresses()
        dev = device_io_new(IO_NIDAQ, caps.channels, caps.range_v, caps.code_max,
                            pace=PACE_DEVICE if c.timing == "hw_single_point" else PACE_HOST)
        dev.words[DIO_FN_WRITE] = fn_write
        dev.words[DIO_FN_WAIT] = fn_wait
        dev.words[DIO_HANDLE] = handle_value(task._handle)  # nidaqmx keeps no public one
        dev.words[DIO_AUTO_START] = 1 if c.timing == "on_demand" else 0
        return dev

    def _on_arm(self) -> None:
        c = self.config
        with self._daq():
            if c.timing == "write_ahead":
                # start from a queue of safe volts only: what was written before arm (the
                # rig's device check, a disarmed loop) goes with the buffer it sat in
                if self._running:
                    self._stop_task()
                self.task.control(self._task_mode.TASK_UNRESERVE)
                self.task.control(self._task_mode.TASK_COMMIT)
                self._writer.write_many_sample(self._prefill, timeout=PREFILL_TIMEOUT_S)
            if not self._running:
                self.task.start()
                self._running = True
            if self.watchdog is not None and not self._watchdog_started:
                self.watchdog.start()  # after the output task, as NI's watchdog examples
                self._watchdog_started = True
                self._start_kicker()
        self._live = True

    def _on_safe(self) -> None:
        """The safe volts to the outputs, bounded by SAFE_TIMEOUT_S. on_demand: now;
        hw_single_point: at the next sample clock (a task not started holds the safe
        volts of configure); write_ahead: after the samples queued ahead (once: later
        writes of the disarmed loop are the safe codes)."""
        w = self._writer
        if w is None:
            return  # nothing configured
        timing = self.config.timing
        if timing != "on_demand" and not self._running:
            return
        if timing == "write_ahead" and not self._live:
            return
        try:
            w.write_one_sample(self._safe_volts, timeout=SAFE_TIMEOUT_S)
        except Exception as exc:
            raise self._mapped(exc, self.config.device) from None
        self._live = False

    def _on_close(self) -> None:
        self._release()

    def _release_input(self) -> None:
        """Stop and close the loopback input's task; a loop still holding its stage
        reads NaN from now. Raises the first failure (after trying both)."""
        if self._ai is not None:
            disable(self._ai)
        task, running = self.ai_task, self._ai_running
        self.ai_task, self._ai, self._ai_running = None, None, False
        if task is None:
            return
        try:
            if running:
                task.stop()
        finally:
            task.close()

    def _release(self) -> None:
        """Stop the watchdog's resets, then the loopback input's task, then stop and
        close the watchdog and the task; the first failure raised (as one line) once
        everything is released."""
        self._stop.set()
        t = self._kicker
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._kicker = None
        first: Exception | None = None
        try:
            self._release_input()
        except Exception as exc:
            first = self._mapped(exc, self.config.loopback_input or self.config.device)
        for obj, running in ((self.watchdog, self._watchdog_started), (self.task, self._running)):
            if obj is None:
                continue
            stop = self._stop_task if obj is self.task else obj.stop
            for step in ((stop, obj.close) if running else (obj.close,)):
                try:
                    step()
                except Exception as exc:
                    first = first or self._mapped(exc, self.config.device)
        self.watchdog = self.task = self._writer = None
        self._watchdog_started = self._running = self._live = False
        self._dev = device_io_none()
        if first is not None:
            raise first

    def _stop_task(self) -> None:
        """Stop the output task; in write_ahead, a queue that ran dry once the host
        stopped writing is how the generation ends, not a failure (counted)."""
        try:
            self.task.stop()
        except Exception as exc:
            if not (self.config.timing == "write_ahead"
                    and getattr(exc, "error_code", None) in RAN_DRY):
                raise
            self.ran_dry += 1
        self._running = False

    def reset(self) -> NidaqDac:
        """ERROR -> UNCONFIGURED: the tasks released, so configure can take the channels."""
        super().reset()
        with contextlib.suppress(Exception):
            self._release()
        self.out_buf[ring.H_DRIVER_ERROR] = 0
        return self

    # -- the watchdog ------------------------------------------------------------------
    def kick(self) -> bool:
        """One reset of the card's watchdog; a failure (it expired) raises ERR_DEVICE in
        the ring's health word and is kept in ``last_error``. False then."""
        wd = self.watchdog
        if wd is None:
            return False
        try:
            wd.reset_timer()
        except Exception as exc:
            self.out_buf[ring.H_DRIVER_ERROR] |= ERR_DEVICE
            self.last_error = f"watchdog: {self._mapped(exc, self.config.device)}"
            return False
        self.kicks += 1
        return True

    def _start_kicker(self) -> None:
        if not self.threaded:
            return
        self._stop.clear()
        self._kicker = threading.Thread(target=self._kick_loop, name="nidaq-watchdog",
                                        daemon=True)
        self._kicker.start()

    def _kick_loop(self) -> None:
        if self.thread_cpus or self.thread_fifo_priority:
            RealtimeSetup(cpus=self.thread_cpus,
                          fifo_priority=self.thread_fifo_priority or None).apply()
        period = self.config.watchdog_s / WATCHDOG_KICKS
        last = time.monotonic_ns()
        while not self._stop.wait(period):
            now = time.monotonic_ns()
            if self.state is LifecycleState.ACTIVE:
                self.max_kick_gap_ns = max(self.max_kick_gap_ns, now - last)
            last = now
            if not self.kick():
                return

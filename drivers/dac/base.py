"""DAC driver interface: lifecycle, capabilities, and the compiled write path.

Contract for a backend writer (modelled on ros2_control hardware interfaces)
---------------------------------------------------------------------------
Lifecycle::

    UNCONFIGURED --configure()/open()--> INACTIVE --arm()/activate()--> ACTIVE
    ACTIVE --safe()/deactivate()--> INACTIVE --close()/cleanup()--> FINALIZED
    any state --(a hook raises)--> ERROR --reset()--> UNCONFIGURED

- ``configure()`` connects to the hardware (``_on_configure``) and leaves every channel
  at its safe value. ``arm()`` enables output (``_on_arm``); only an ACTIVE driver
  accepts writes.
- ``write(codes)`` (Python path, for tools and tests) and the compiled path
  ``drivers.dac.ring.dac_write(driver.out_buf, codes, tick)`` (for the 10 kHz tick)
  both publish one sample into the driver's preallocated ring ``out_buf``. The
  Python ``write`` to a driver that is not ACTIVE raises :class:`DriverStateError`
  with the reason; the compiled path cannot raise, so it refuses (returns -1 and
  counts it in ``out_buf[H_REFUSED]``) unless ``out_buf[H_ARMED]`` is set.
- ``safe()`` is callable from every state, including ERROR, FINALIZED and from a
  signal handler: it clears ``H_ARMED``, publishes the safe codes, and calls
  ``_on_safe()`` so the hardware outputs them. It takes no lock, allocates nothing
  the interpreter could be holding, and never raises (a failing hook is recorded in
  ``last_error`` and moves the driver to ERROR). ``close()`` runs ``safe()`` first.
- The tick never waits on Python: a backend whose library is Python-only drains
  ``out_buf`` with ``ring_read`` in its own thread (single producer, single
  consumer per cursor). The loopback backend's ring lives in shared memory and is
  drained by the simulated world.

Capabilities (:class:`DacCapabilities`): channel count, output range in volts,
resolution in bits, maximum update rate, and the safe code per channel (the code for
0 V at the amplifier input unless the board says otherwise). Channel order used by
the drive synthesis: 0 = bias, 1 = left signal, 2 = right signal.

Hooks a backend overrides (all optional): ``_on_configure``, ``_on_arm``,
``_on_safe`` (must be signal-safe: bounded, no locks), ``_on_close``.

What a backend declares, so that nothing outside the registry branches on its name
(the rig, the executives and the CLIs ask these instead):

- ``needs_voltage_path``: the backend only makes sense with drive synthesis
  (``sim.actuators = "volts"``); :meth:`check_config` refuses other combinations with
  the config key to change, as does a backend's own override (the ``can`` backend's
  interface);
- ``param_buf``: a backend whose hardware synthesises the waveform itself takes the
  waveform's parameters, not samples: the tick publishes them into this second ring
  (``drivers.dac.waveform``; None for backends that take samples), and the backend's
  Python side (``poll``, every ``every_ticks`` ticks when the executive drives it, as
  lockstep does) sends them on. The ring's driver-health word
  (``drivers.dac.ring.H_DRIVER_ERROR``) is how any backend tells the tick it failed;
- ``sim_board``: ``"module:Class"`` of the simulated board that stands in for the
  backend's hardware in simulation (resolved by the rig, ``hil.rig.can_rig``, never
  imported by the driver layer), with :meth:`sim_link` the constructor arguments that
  connect driver and board (for ``can``: one python-can channel per flight); None
  when the world reads ``out_buf`` itself, or nothing;
- :meth:`counters` and :meth:`describe`: the backend's link counters for the flight
  summary and its one-line human form;
- ``hardware``: the backend drives a real device (a DAQ card): it is never opened for
  a simulated flight (lockstep), and a flight with it has no simulated world;
- :meth:`device_io`: a card written from the loop itself hands the paced loop its
  compiled device stage (``drivers.dac.device_io.DeviceIO``: the library's function
  addresses, handle and channels), built at configure; the rest hand
  ``device_io_none()`` and are drained through the ring;
- :meth:`host_pause_tolerance_s`: how long the device keeps the robot's waveform going
  when the host stops writing (0 for a backend that takes one sample per tick: the DAC
  holds one value and the wings stop); the overload rule judges a hold by it;
- :meth:`loopback_input`: for the bring-up test (``hil-bench --io-loopback``), the
  card's analog input wired back from an output, as a compiled read stage
  (``drivers.dac.analog_in.AnalogIn``), or None: this backend has no analog input to
  read back. :meth:`check_loopback_input` refuses, before anything is opened, a config
  that names no such input (with the key to set), and :meth:`output_delay_s` is how
  long after the tick's write the backend says its output shows it (what the test's
  measured latency is judged against).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from drivers.dac import ring
from drivers.dac.analog_in import AnalogIn
from drivers.dac.device_io import DeviceIO, device_io_none
from hil.core.config import RigConfig, shipped


class LifecycleState(enum.Enum):
    """ros2_control-style primary states."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    ERROR = "error"


class DriverStateError(RuntimeError):
    """An operation not allowed in the driver's current lifecycle state."""


class BackendConfigError(ValueError):
    """A configuration the backend cannot run, with the dotted key it concerns."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"config key '{key}': {message}")  # as hil.core.config.ConfigError
        self.key = key


@dataclass(frozen=True)
class DacCapabilities:
    """What the board can do; the drive synthesis quantizes to this.

    Left out, range, resolution and rate are the shipped ``[dac]`` ones
    (configs/default.toml); a configured rig builds them with :meth:`from_section`.
    """

    channels: int = 3
    range_v: tuple[float, float] = field(
        default_factory=lambda: tuple(float(v) for v in shipped("dac.range_V")))
    resolution_bits: int = field(default_factory=lambda: int(shipped("dac.resolution_bits")))
    max_rate_hz: float = field(default_factory=lambda: float(shipped("dac.max_rate_hz")))
    safe_codes: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.channels < 1:
            raise ValueError("channels must be >= 1")
        if not self.range_v[1] > self.range_v[0]:
            raise ValueError(f"range_v must be increasing, got {self.range_v}")
        if not 1 <= self.resolution_bits <= 32:
            raise ValueError(f"resolution_bits must be in [1, 32], got {self.resolution_bits}")
        if not self.safe_codes:
            object.__setattr__(self, "safe_codes", (self.volts_to_code(0.0),) * self.channels)
        if len(self.safe_codes) != self.channels:
            raise ValueError(f"need {self.channels} safe codes, got {len(self.safe_codes)}")
        for c in self.safe_codes:
            if not 0 <= c <= self.code_max:
                raise ValueError(f"safe code {c} outside [0, {self.code_max}]")

    @classmethod
    def from_section(cls, dac: dict, channels: int = 3) -> DacCapabilities:
        """From a ``[dac]`` config table (``range_V``, ``resolution_bits``, ``max_rate_hz``)."""
        return cls(
            channels=channels,
            range_v=(float(dac["range_V"][0]), float(dac["range_V"][1])),
            resolution_bits=int(dac["resolution_bits"]),
            max_rate_hz=float(dac["max_rate_hz"]),
        )

    @property
    def code_max(self) -> int:
        """Largest code."""
        return (1 << self.resolution_bits) - 1

    def volts_to_code(self, v: float) -> int:
        """Nearest code for DAC output ``v`` volts, clipped to the range."""
        lo, hi = self.range_v
        x = (min(max(v, lo), hi) - lo) / (hi - lo) * self.code_max
        return int(np.floor(x + 0.5))

    def code_to_volts(self, code: int) -> float:
        """DAC output volts for ``code``."""
        lo, hi = self.range_v
        return lo + (hi - lo) * code / self.code_max


class DacDriver:
    """Base class of every DAC backend; subclasses override the ``_on_*`` hooks."""

    name = "base"
    needs_voltage_path: bool = False
    param_buf: np.ndarray | None = None
    sim_board: str | None = None
    every_ticks: int = 1
    hardware: bool = False

    def __init__(self, capabilities: DacCapabilities | None = None, n_slots: int = 1024) -> None:
        self.capabilities = capabilities or DacCapabilities()
        self.state = LifecycleState.UNCONFIGURED
        self.thread_cpus: list[int] | None = None  # place_threads()
        self.thread_fifo_priority = 0
        self.last_error: str | None = None
        self._tick = 0
        self._write_codes = np.zeros(self.capabilities.channels, np.int64)
        self.out_buf = self._allocate_ring(n_slots)

    # -- config --------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: RigConfig, **overrides) -> DacDriver:
        """From a full config: ``[dac]`` capabilities and ring size; kwargs on top."""
        return cls(DacCapabilities.from_section(cfg["dac"]),
                   n_slots=int(cfg["dac"]["ring_slots"]), **overrides)

    @classmethod
    def check_config(cls, cfg: RigConfig) -> None:
        """Refuse a configuration this backend cannot run (:class:`BackendConfigError`)."""
        if cls.needs_voltage_path and cfg["sim"]["actuators"] != "volts":
            raise BackendConfigError(
                "dac.backend", f'"{cls.name}" drives the voltage path; needs '
                'sim.actuators = "volts"')

    @classmethod
    def sim_link(cls, cfg: RigConfig) -> dict:
        """Constructor kwargs shared by this driver and its simulated board (``sim_board``)."""
        return {}

    def place_threads(self, cpus: list[int] | None, fifo_priority: int = 0) -> None:
        """Where a backend's own threads (a drain) run, set before ``configure``: off the
        runtime loop's CPU, and at SCHED_FIFO ``fifo_priority`` (> 0) so a busy machine's
        ordinary threads cannot starve the link past the board's watchdog."""
        self.thread_cpus = list(cpus) if cpus else None
        self.thread_fifo_priority = max(0, int(fifo_priority))

    # -- buffer --------------------------------------------------------------------
    def _allocate_ring(self, n_slots: int) -> np.ndarray:
        """The preallocated ring; backends may place it elsewhere (shared memory)."""
        caps = self.capabilities
        return ring.new_ring(caps.channels, n_slots, caps.safe_codes)

    # -- hooks -----------------------------------------------------------------------
    def _on_configure(self) -> None:
        """Connect to the hardware."""

    def _on_arm(self) -> None:
        """Enable the hardware's outputs."""

    def _on_safe(self) -> None:
        """Make the hardware output ``capabilities.safe_codes`` now (signal-safe)."""

    def _on_close(self) -> None:
        """Release the hardware."""

    # -- lifecycle -------------------------------------------------------------------
    def _require(self, op: str, *allowed: LifecycleState) -> None:
        if self.state not in allowed:
            names = ", ".join(s.name for s in allowed)
            raise DriverStateError(
                f"{self.name}: cannot {op} in state {self.state.name} (needs {names})"
            )

    def _fail(self, op: str, exc: BaseException) -> None:
        self.last_error = f"{op}: {type(exc).__name__}: {exc}"
        self.state = LifecycleState.ERROR
        self.safe()

    def configure(self) -> DacDriver:
        """UNCONFIGURED -> INACTIVE; channels at their safe values."""
        self._require("configure", LifecycleState.UNCONFIGURED)
        try:
            self._on_configure()
        except Exception as exc:
            self._fail("configure", exc)
            raise
        self.state = LifecycleState.INACTIVE
        self.safe()
        return self

    open = configure

    def arm(self) -> DacDriver:
        """INACTIVE -> ACTIVE; writes are accepted from now on."""
        self._require("arm", LifecycleState.INACTIVE)
        try:
            self._on_arm()
        except Exception as exc:
            self._fail("arm", exc)
            raise
        self.out_buf[ring.H_ARMED] = 1
        self.state = LifecycleState.ACTIVE
        return self

    activate = arm

    def write(self, codes, tick: int | None = None) -> int:
        """Publish one sample (Python path); refused unless ACTIVE. Returns its sequence."""
        if self.state is not LifecycleState.ACTIVE:
            raise DriverStateError(
                f"{self.name}: write refused: driver is {self.state.name}, not ACTIVE (arm first)"
            )
        c = np.asarray(codes)
        caps = self.capabilities
        if c.shape != (caps.channels,):
            raise ValueError(f"{self.name}: expected {caps.channels} codes, got shape {c.shape}")
        if c.min() < 0 or c.max() > caps.code_max:
            raise ValueError(f"{self.name}: codes outside [0, {caps.code_max}]")
        self._write_codes[:] = c
        if tick is None:
            tick = self._tick
        self._tick = tick + 1
        return int(ring.dac_write(self.out_buf, self._write_codes, tick))

    def safe(self) -> None:
        """Every channel to its safe value, from any state; never raises."""
        buf = self.out_buf
        if buf is not None:
            buf[ring.H_ARMED] = 0
            ring.write_safe(buf, int(buf[ring.H_LAST_TICK]) + 1)
        if self.state in (LifecycleState.UNCONFIGURED, LifecycleState.FINALIZED):
            return  # no hardware connection to command
        try:
            self._on_safe()
        except Exception as exc:  # recorded, never raised: safe() runs on exit paths
            self.last_error = f"safe: {type(exc).__name__}: {exc}"
            self.state = LifecycleState.ERROR
            return
        if self.state is LifecycleState.ACTIVE:
            self.state = LifecycleState.INACTIVE

    deactivate = safe

    def close(self) -> None:
        """Any state -> FINALIZED, after driving every channel safe."""
        if self.state is LifecycleState.FINALIZED:
            return
        self.safe()
        try:
            self._on_close()
        except Exception as exc:
            self.last_error = f"close: {type(exc).__name__}: {exc}"
        self.state = LifecycleState.FINALIZED

    cleanup = close

    def reset(self) -> DacDriver:
        """ERROR -> UNCONFIGURED (after ``safe()``), so the driver can be configured again."""
        self._require("reset", LifecycleState.ERROR)
        self.safe()
        self.state = LifecycleState.UNCONFIGURED
        return self

    def clear_fault(self) -> bool:
        """An operator's reset of a latched hardware fault: clear the ring's health word
        (the amplifier clears its latch when it sees that). True if a fault was set."""
        was = int(self.out_buf[ring.H_DRIVER_ERROR]) != 0
        self.out_buf[ring.H_DRIVER_ERROR] = 0
        return was

    # -- observation -----------------------------------------------------------------
    def output_codes(self) -> np.ndarray:
        """Codes the channels hold now (safe codes when not armed)."""
        out = np.empty(self.capabilities.channels, np.int64)
        buf = self.out_buf
        if buf[ring.H_ARMED] == 0 or buf[ring.H_WSEQ] == 0:
            out[:] = buf[ring.HDR : ring.HDR + self.capabilities.channels]
            return out
        n_ch = self.capabilities.channels
        n = int(buf[ring.H_WSEQ]) - 1
        base = ring.HDR + n_ch + (n % int(buf[ring.H_NSLOTS])) * ring.slot_words(n_ch)
        out[:] = buf[base + ring.SL_CODES : base + ring.SL_CODES + n_ch]
        return out

    def device_io(self) -> DeviceIO:
        """The compiled device stage the paced loop writes every tick (after
        ``configure``); none by default: the ring's consumer is elsewhere."""
        return device_io_none()

    @classmethod
    def check_loopback_input(cls, cfg: RigConfig) -> None:
        """Refuse (:class:`BackendConfigError` naming the key to set) a config whose
        backend has no analog input wired back for the bring-up test, before anything is
        opened; by default a backend has none."""
        raise BackendConfigError("dac.backend", f'"{cls.name}" has no analog input to read '
                                 "back")

    def loopback_input(self) -> AnalogIn | None:
        """The analog input wired back from an output, for the bring-up test to read from
        the loop (after ``configure``; closed with the backend); None by default: this
        backend has no analog input to read back."""
        return None

    def output_delay_s(self) -> float:
        """How long after the tick's write the outputs show it, as the backend predicts
        (0: at the write; a card that outputs at its next sample clock, or plays a queue,
        later); what the bring-up test's measured latency is judged against."""
        return 0.0

    def arm_notes(self) -> list[str]:
        """What the operator should know at arm about the device's own safety net (no
        hardware watchdog, ...), one line each; none by default."""
        return []

    def host_pause_tolerance_s(self) -> float:
        """How long the device rides through a host that stopped writing, keeping the
        waveform going (0: one sample per tick, the DAC holds a value)."""
        return 0.0

    def poll(self) -> int:
        """One step of the backend's Python side, when the executive drives it (lockstep).

        Never blocks. The base backends have none: 0.
        """
        return 0

    def counters(self) -> dict:
        """The backend's link counters for the flight summary (none here). A backend
        with threads of its own reports ``stall_ms``: the longest time, while armed,
        the machine did not run them (what a board's watchdog sees as silence)."""
        return {}

    @classmethod
    def describe(cls, link: dict) -> str | None:
        """One line for the human flight summary from ``{"driver": .., "board": ..}``."""
        return None

    @property
    def write_count(self) -> int:
        """Samples published (compiled and Python writes, plus safe samples)."""
        return int(self.out_buf[ring.H_WSEQ])

    def __enter__(self) -> DacDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        c = self.capabilities
        return (
            f"<{type(self).__name__} {self.name!r} {self.state.name} {c.channels} ch "
            f"{c.range_v[0]}-{c.range_v[1]} V {c.resolution_bits} bit>"
        )

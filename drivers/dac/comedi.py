"""The ``comedi`` DAC backend: a Linux Comedi analog-output board, written by the tick.

The board takes one sample per channel per tick, written from the paced loop itself
with no Python between the tick and the card: at configure this backend opens the
device with libcomedi, checks that the board has what the config asks for, and hands
the loop a :class:`drivers.dac.device_io.DeviceIO` (``IO_COMEDI``) holding the address
of ``comedi_data_write``, the ``comedi_t *`` handle, the subdevice, range, analog
reference and the channels (bias, left, right). Every tick the loop calls
``device_output``, which writes the ring's newest sample, or the safe codes whenever
the ring is disarmed; a failed write raises ``ERR_DEVICE`` in the ring's health word
(the safety supervisor cuts off with ``driver-error``). The DAC holds the last value
when the host stops writing, so ``host_pause_tolerance_s()`` is 0.

libcomedi is reached through ctypes (``load_library``), so the backend runs from any
virtual environment (the python3-comedilib binding is the system Python's only); a test
hands the constructor a function table of its own (``lib=``). Setting up a machine
(Debian/Ubuntu; no pip extra, libcomedi is a system library)::

    apt-get install libcomedi0        # the library; comedi_board_info comes with it
    modprobe ni_pcimio                # the kernel's driver: NI PCI-6259, PCI-6713, PCI-6733
    comedi_board_info /dev/comedi0    # subdevices, channels, maxdata, ranges

then ``dac.backend = "comedi"``, ``[comedi]`` naming the device, channels and range,
and ``[dac]`` saying what that range is (``range_V``, ``resolution_bits``): configure
refuses, in one line naming the key, the device and what it has, a board that does not
match (no analog-output subdevice, too few channels, a range index past the channel's
ranges, maxdata other than ``2**resolution_bits - 1``, a range other than ``range_V``
volts). ``check_config`` runs the same checks and closes the device again, so the CLI
refuses before it builds anything. A range with an external reference (``RF_EXTERNAL``)
reads as its multiplier in volts (comedilib keeps only the unit), e.g. [-1, 1].

The C names and signatures are comedilib.h's (libcomedi-dev 0.11): ``comedi_open``,
``comedi_close``, ``comedi_errno``, ``comedi_strerror``, ``comedi_get_driver_name``,
``comedi_get_board_name``, ``comedi_get_n_subdevices``, ``comedi_get_subdevice_type``,
``comedi_find_subdevice_by_type``, ``comedi_get_n_channels``, ``comedi_get_maxdata``,
``comedi_get_n_ranges``, ``comedi_get_range``, ``comedi_data_write`` and
``comedi_data_read``.

For the bring-up test (``hil-bench --io-loopback``) the board's analog input wired back
from an output is read by the loop too (:meth:`ComediDac.loopback_input`:
``comedi_data_read``'s address in a :class:`drivers.dac.analog_in.AnalogIn`), the channel,
subdevice (-1: the board's first analog-input one), range and reference being
``[comedi] loopback_*``; it is checked as the outputs are (a channel past the
subdevice's, a range past the channel's or not in volts: one line naming the key).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from drivers.dac import ring
from drivers.dac.analog_in import AnalogIn, comedi_input, disable
from drivers.dac.base import (
    BackendConfigError,
    DacCapabilities,
    DacDriver,
    DriverStateError,
    LifecycleState,
)
from drivers.dac.device_io import (
    DIO_AREF,
    DIO_CHAN,
    DIO_ERRORS,
    DIO_FN_WRITE,
    DIO_HANDLE,
    DIO_KIND,
    DIO_LAST_ERROR,
    DIO_RANGE,
    DIO_SUBDEVICE,
    DIO_WRITES,
    ERR_DEVICE,
    IO_COMEDI,
    IO_NONE,
    DeviceIO,
    device_io_new,
)
from hil.core.config import ConfigError, RigConfig, require, section, shipped

__all__ = ["ComediConfig", "ComediDac", "ComediLibrary", "ComediLibraryError",
           "ComediLibraryMissing", "load_library"]

# comedi.h
AREF_GROUND = 0x00  # analog ref = analog ground
AREF_COMMON = 0x01  # analog ref = analog common
AREF_DIFF = 0x02  # analog ref = differential
AREF_OTHER = 0x03  # analog ref = other (undefined)
AREF_CODES = {"ground": AREF_GROUND, "common": AREF_COMMON, "diff": AREF_DIFF,
              "other": AREF_OTHER}
COMEDI_SUBD_AI = 1  # enum comedi_subdevice_type: UNUSED, AI, AO, DI, DO, DIO, ...
COMEDI_SUBD_AO = 2
SUBDEVICE_TYPES = ("unused", "AI", "AO", "DI", "DO", "DIO", "counter", "timer", "memory",
                   "calib", "proc", "serial", "PWM")
UNIT_VOLT = 0  # UNIT_volt (UNIT_mA 1, UNIT_none 2)
UNIT_NAMES = ("V", "mA", "(no unit)")

lsampl_t = ctypes.c_uint  # comedi.h: typedef unsigned int lsampl_t
_DEV = ctypes.c_void_p  # comedi_t * (opaque)
_U = ctypes.c_uint
_I = ctypes.c_int


class ComediRange(ctypes.Structure):
    """comedilib.h's ``comedi_range``: ``{double min; double max; unsigned int unit;}``."""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


# name -> (restype, argtypes), from comedilib.h. Pointers the library returns (a
# comedi_range *, a const char *) are taken as addresses (c_void_p) and read here, so a
# test's CFUNCTYPE function table, which cannot return those types, has the same ones.
SIGNATURES: dict[str, tuple[Any, tuple[Any, ...]]] = {
    "comedi_open": (_DEV, (ctypes.c_char_p,)),  # comedi_t *comedi_open(const char *fn)
    "comedi_close": (_I, (_DEV,)),
    "comedi_errno": (_I, ()),
    "comedi_strerror": (ctypes.c_void_p, (_I,)),  # const char *
    "comedi_get_driver_name": (ctypes.c_void_p, (_DEV,)),  # const char *
    "comedi_get_board_name": (ctypes.c_void_p, (_DEV,)),  # const char *
    "comedi_get_n_subdevices": (_I, (_DEV,)),
    "comedi_get_subdevice_type": (_I, (_DEV, _U)),
    "comedi_find_subdevice_by_type": (_I, (_DEV, _I, _U)),
    "comedi_get_n_channels": (_I, (_DEV, _U)),
    "comedi_get_maxdata": (lsampl_t, (_DEV, _U, _U)),
    "comedi_get_n_ranges": (_I, (_DEV, _U, _U)),
    "comedi_get_range": (ctypes.c_void_p, (_DEV, _U, _U, _U)),  # comedi_range *
    # int comedi_data_write(comedi_t *it, unsigned int subd, unsigned int chan,
    #                       unsigned int range, unsigned int aref, lsampl_t data)
    "comedi_data_write": (_I, (_DEV, _U, _U, _U, _U, lsampl_t)),
    # int comedi_data_read(comedi_t *it, unsigned int subd, unsigned int chan,
    #                      unsigned int range, unsigned int aref, lsampl_t *data)
    "comedi_data_read": (_I, (_DEV, _U, _U, _U, _U, ctypes.POINTER(lsampl_t))),
}
SONAME = "libcomedi.so.0"  # Debian's libcomedi0
INSTALL = "apt-get install libcomedi0"


class ComediLibraryMissing(OSError):
    """libcomedi cannot be loaded (not installed, or too old for a function we call)."""


class ComediLibraryError(OSError):
    """A libcomedi call failed on an open device (one line: device, call, strerror)."""


class ComediLibrary:
    """libcomedi's functions this backend calls, each with its C signature declared; the
    attributes are named as the C functions (a test's double has the same ones)."""

    def __init__(self, cdll: ctypes.CDLL, path: str) -> None:
        self.path = path
        self._cdll = cdll
        for name, (restype, argtypes) in SIGNATURES.items():
            try:
                fn = getattr(cdll, name)
            except AttributeError:
                raise ComediLibraryMissing(f"{path} has no {name}") from None
            fn.restype = restype
            fn.argtypes = list(argtypes)
            setattr(self, name, fn)


def library_path() -> str:
    """Where the dynamic linker finds libcomedi (its soname when ldconfig does not say)."""
    return ctypes.util.find_library("comedi") or SONAME


def load_library(path: str | None = None) -> ComediLibrary:
    """libcomedi through ctypes (:class:`ComediLibraryMissing` when it is not there)."""
    path = path or library_path()
    try:
        cdll = ctypes.CDLL(path)
    except OSError as exc:
        raise ComediLibraryMissing(str(exc)) from None
    return ComediLibrary(cdll, path)


def _library(lib: Any) -> Any:
    """``lib``, or libcomedi loaded; a missing library is one line naming the package."""
    if lib is not None:
        return lib
    try:
        return load_library()
    except ComediLibraryMissing as exc:
        raise BackendConfigError("dac.backend", f"comedi: libcomedi is not installed "
                                 f"({INSTALL}): {exc}") from None


# -- config ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ComediConfig:
    """The ``[comedi]`` table: which device, subdevice, channels, range and reference."""

    device: str  # the device file, /dev/comediN
    subdevice: int  # the analog-output subdevice; -1: the board's first one
    channels: tuple[int, ...]  # the board's channel per drive output: bias, left, right
    range: int  # the range index (comedi_get_range), the same on every channel
    aref: str  # analog reference: "ground" | "common" | "diff" | "other"
    loopback_input: int  # the AI channel wired back (hil-bench --io-loopback); -1: none
    loopback_subdevice: int  # its analog-input subdevice; -1: the board's first
    loopback_range: int  # its range index
    loopback_aref: str  # its analog reference, as ``aref``

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(ch) for ch in self.channels))

    @classmethod
    def from_config(cls, cfg: RigConfig) -> ComediConfig:
        """From a full loaded config; a missing key is a ``ConfigError`` naming it."""
        c = section(cfg, "comedi")
        device, subdevice = str(c["device"]), int(c["subdevice"])
        channels = tuple(int(ch) for ch in c["channels"])
        rng, aref = int(c["range"]), str(c["aref"])
        if len(set(channels)) != len(channels):
            raise ConfigError("comedi.channels", f"the drive's outputs need a channel each, "
                              f"got {list(channels)}")
        if aref not in AREF_CODES:
            raise ConfigError("comedi.aref", f"must be one of {', '.join(AREF_CODES)}; "
                              f"got {aref!r}")
        lb = {k: c[f"loopback_{k}"] for k in ("input", "subdevice", "range", "aref")}
        for k, lo, hi in (("input", -1, 65535), ("subdevice", -1, 255), ("range", 0, 255)):
            v = lb[k]  # CR_CHAN is 16 bits, CR_RANGE 8
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ConfigError(f"comedi.loopback_{k}", f"must be a whole number in "
                                  f"[{lo}, {hi}], got {v!r}")
        if lb["aref"] not in AREF_CODES:
            raise ConfigError("comedi.loopback_aref", f"must be one of "
                              f"{', '.join(AREF_CODES)}; got {lb['aref']!r}")
        return cls(device=device, subdevice=subdevice, channels=channels, range=rng,
                   aref=aref, loopback_input=lb["input"], loopback_subdevice=lb["subdevice"],
                   loopback_range=lb["range"], loopback_aref=str(lb["aref"]))

    @classmethod
    def shipped(cls) -> ComediConfig:
        """The shipped defaults (configs/default.toml), for callers without a config."""
        return cls.from_config(shipped())

    @property
    def aref_code(self) -> int:
        """comedi.h's ``AREF_*`` value of ``aref``."""
        return AREF_CODES[self.aref]


# -- the board -------------------------------------------------------------------------
class Board(NamedTuple):
    """An open device that has what the config asks for."""

    handle: int  # comedi_t *
    subdevice: int
    where: str  # "/dev/comedi0 (ni_pcimio pci-6259)", for messages


def _text(addr: int | None) -> str:
    """A C string the library returned (its address), or '?' for NULL."""
    return ctypes.string_at(addr).decode(errors="replace") if addr else "?"


def _strerror(lib: Any) -> str:
    """comedi_strerror(comedi_errno()): the library's most recent error."""
    return _text(lib.comedi_strerror(lib.comedi_errno()))


def _subdevices(lib: Any, h: int, n: int) -> str:
    """'0 AI, 1 AO, 2 DIO, ...' (comedi_get_subdevice_type of each, n of them)."""
    out = []
    for i in range(n):
        t = lib.comedi_get_subdevice_type(h, i)
        out.append(f"{i} {SUBDEVICE_TYPES[t] if 0 <= t < len(SUBDEVICE_TYPES) else t}")
    return ", ".join(out) or "none"


def _range_text(lib: Any, h: int, s: int, ch: int, r: int) -> str:
    p = lib.comedi_get_range(h, s, ch, r)
    if not p:
        return f"{r} ?"
    rng = ctypes.cast(p, ctypes.POINTER(ComediRange)).contents
    unit = UNIT_NAMES[rng.unit] if rng.unit < len(UNIT_NAMES) else f"unit {rng.unit}"
    return f"{r} [{rng.min:g}, {rng.max:g}] {unit}"


def _ranges(lib: Any, h: int, s: int, ch: int, n: int) -> str:
    """'0 [-10, 10] V, 1 [-5, 5] V' (the first 16 of the channel's n ranges)."""
    text = ", ".join(_range_text(lib, h, s, ch, r) for r in range(min(n, 16)))
    return text + (f", ... ({n} in all)" if n > 16 else "")


def _bits(maxdata: int) -> str:
    if maxdata > 0 and maxdata & (maxdata + 1) == 0:
        return f"{maxdata.bit_length()} bits"
    return "not a whole number of bits"


def _volt_range(lib: Any, h: int, s: int, ch: int, r: int, key: str,
                where: str) -> tuple[ComediRange, int]:
    """Range ``r`` of a channel, checked to exist and to be in volts (``key`` names the
    config key a refusal is about); with the channel's number of ranges."""
    n_r = lib.comedi_get_n_ranges(h, s, ch)
    if not 0 <= r < n_r:
        raise BackendConfigError(key, f"comedi: {where} subdevice {s} channel {ch} has "
                                      f"{max(n_r, 0)} ranges ({_ranges(lib, h, s, ch, n_r)}); "
                                      f"{key} = {r}")
    p = lib.comedi_get_range(h, s, ch, r)
    if not p:
        raise BackendConfigError(key, f"comedi: {where} subdevice {s} channel {ch} range {r}: "
                                      f"{_strerror(lib)}")
    rng = ctypes.cast(p, ctypes.POINTER(ComediRange)).contents
    if rng.unit != UNIT_VOLT:
        raise BackendConfigError(key, f"comedi: {where} subdevice {s} channel {ch} range "
                                      f"{_range_text(lib, h, s, ch, r)} is not in volts "
                                      f"(ranges: {_ranges(lib, h, s, ch, n_r)})")
    return rng, n_r


def open_board(lib: Any, config: ComediConfig, caps: DacCapabilities) -> Board:
    """Open ``config.device`` and check the board against ``config`` and ``caps``; a
    refusal is a :class:`BackendConfigError` naming the key, the device and what it has
    (the device closed again)."""
    h = lib.comedi_open(config.device.encode())
    if not h:
        raise BackendConfigError("comedi.device", f"comedi: cannot open {config.device}: "
                                 f"{_strerror(lib)} (is the board's kernel driver loaded, "
                                 "e.g. modprobe ni_pcimio?)")
    try:
        return _check_board(lib, int(h), config, caps)
    except BaseException:
        lib.comedi_close(h)
        raise


def _check_board(lib: Any, h: int, config: ComediConfig, caps: DacCapabilities) -> Board:
    where = (f"{config.device} ({_text(lib.comedi_get_driver_name(h))} "
             f"{_text(lib.comedi_get_board_name(h))})")
    n_sub = lib.comedi_get_n_subdevices(h)
    if n_sub < 0:
        raise BackendConfigError("comedi.device", f"comedi: {where}: cannot list its "
                                 f"subdevices: {_strerror(lib)}")
    s = config.subdevice
    if s < 0:
        s = lib.comedi_find_subdevice_by_type(h, COMEDI_SUBD_AO, 0)
        if s < 0:
            raise BackendConfigError("comedi.subdevice", f"comedi: {where} has no analog-"
                                     f"output subdevice (subdevices: "
                                     f"{_subdevices(lib, h, n_sub)})")
    elif s >= n_sub:  # comedi_get_subdevice_type does not check the index itself
        raise BackendConfigError("comedi.subdevice", f"comedi: {where} has {n_sub} "
                                 f"subdevices ({_subdevices(lib, h, n_sub)}); "
                                 f"comedi.subdevice = {s}")
    elif lib.comedi_get_subdevice_type(h, s) != COMEDI_SUBD_AO:
        raise BackendConfigError("comedi.subdevice", f"comedi: {where} subdevice {s} is not "
                                 f"analog output (subdevices: {_subdevices(lib, h, n_sub)})")
    n_ch = lib.comedi_get_n_channels(h, s)
    if n_ch < 0:
        raise BackendConfigError("comedi.subdevice", f"comedi: {where} subdevice {s}: "
                                 f"cannot count its channels: {_strerror(lib)}")
    chans = list(config.channels)
    if len(chans) != caps.channels:
        raise BackendConfigError("comedi.channels", f"comedi: the drive has {caps.channels} "
                                 f"outputs, comedi.channels names {len(chans)}")
    if any(ch >= n_ch for ch in chans):
        raise BackendConfigError("comedi.channels", f"comedi: {where} analog-output "
                                 f"subdevice {s} has {n_ch} channels (0..{n_ch - 1}); "
                                 f"comedi.channels = {chans}")
    lo, hi = caps.range_v
    r = config.range
    for ch in chans:  # maxdata and ranges may differ per channel (SDF_MAXDATA, SDF_RANGETYPE)
        maxdata = lib.comedi_get_maxdata(h, s, ch)
        if maxdata != caps.code_max:
            raise BackendConfigError("dac.resolution_bits", f"comedi: {where} subdevice {s} "
                                     f"channel {ch} has maxdata {maxdata} ({_bits(maxdata)}); "
                                     f"dac.resolution_bits = {caps.resolution_bits} needs "
                                     f"{caps.code_max}")
        rng, n_r = _volt_range(lib, h, s, ch, r, "comedi.range", where)
        if not (math.isclose(rng.min, lo, abs_tol=1e-6)
                and math.isclose(rng.max, hi, abs_tol=1e-6)):
            raise BackendConfigError("dac.range_V", f"comedi: {where} subdevice {s} channel "
                                     f"{ch} range {r} is [{rng.min:g}, {rng.max:g}] V, "
                                     f"dac.range_V is [{lo:g}, {hi:g}] (ranges: "
                                     f"{_ranges(lib, h, s, ch, n_r)}; comedi.range picks one)")
    return Board(h, int(s), where)


def open_input(lib: Any, board: Board, config: ComediConfig) -> AnalogIn:
    """The analog input ``config.loopback_*`` names on the open ``board``, checked (a
    refusal is a :class:`BackendConfigError` naming the key, the device and what it
    has), as the loop's read stage (``comedi_data_read``'s address)."""
    h, where = board.handle, board.where
    n_sub = lib.comedi_get_n_subdevices(h)
    s, ch, r = config.loopback_subdevice, config.loopback_input, config.loopback_range
    key = "comedi.loopback_subdevice"
    if s < 0:
        s = lib.comedi_find_subdevice_by_type(h, COMEDI_SUBD_AI, 0)
        if s < 0:
            raise BackendConfigError(key, f"comedi: {where} has no analog-input subdevice "
                                     f"(subdevices: {_subdevices(lib, h, n_sub)})")
    elif s >= n_sub:
        raise BackendConfigError(key, f"comedi: {where} has {n_sub} subdevices "
                                 f"({_subdevices(lib, h, n_sub)}); {key} = {s}")
    elif lib.comedi_get_subdevice_type(h, s) != COMEDI_SUBD_AI:
        raise BackendConfigError(key, f"comedi: {where} subdevice {s} is not analog input "
                                 f"(subdevices: {_subdevices(lib, h, n_sub)})")
    n_ch = lib.comedi_get_n_channels(h, s)
    if not 0 <= ch < n_ch:
        raise BackendConfigError("comedi.loopback_input", f"comedi: {where} analog-input "
                                 f"subdevice {s} has {max(n_ch, 0)} channels (0..{n_ch - 1}); "
                                 f"comedi.loopback_input = {ch}")
    maxdata = int(lib.comedi_get_maxdata(h, s, ch))
    if maxdata <= 0:
        raise BackendConfigError("comedi.loopback_input", f"comedi: {where} subdevice {s} "
                                 f"channel {ch} reports maxdata {maxdata}: {_strerror(lib)}")
    rng, _ = _volt_range(lib, h, s, ch, r, "comedi.loopback_range", where)
    if not rng.max > rng.min:
        raise BackendConfigError("comedi.loopback_range", f"comedi: {where} subdevice {s} "
                                 f"channel {ch} range {_range_text(lib, h, s, ch, r)} is empty")
    fn = ctypes.cast(lib.comedi_data_read, ctypes.c_void_p).value or 0
    return comedi_input(fn, h, int(s), ch, r, AREF_CODES[config.loopback_aref], maxdata,
                        (float(rng.min), float(rng.max)))


# -- the backend -------------------------------------------------------------------------
class ComediDac(DacDriver):
    """DAC backend whose hardware is a Comedi analog-output subdevice, written per tick."""

    name = "comedi"
    needs_voltage_path = True  # it outputs the drive's sampled waveform, in volts
    hardware = True  # a real card: never opened for a simulated flight

    def __init__(
        self,
        capabilities: DacCapabilities | None = None,
        n_slots: int = 1024,
        config: ComediConfig | None = None,
        lib: Any = None,
        **overrides: Any,
    ) -> None:
        """``config`` (default: the shipped one) with ``overrides`` of its fields
        (``device=``, ...); ``lib``: libcomedi's function table (default: loaded at
        configure, :func:`load_library`)."""
        c = dataclasses.replace(config if config is not None else ComediConfig.shipped(),
                                **overrides)
        self.config = c
        self._lib_arg = lib
        self.lib: Any = None
        self.board: Board | None = None
        self._dev: DeviceIO | None = None
        self._ai: AnalogIn | None = None  # the loopback input, once asked for
        self.safe_write_errors = 0
        super().__init__(capabilities, n_slots=n_slots)
        if len(c.channels) != self.capabilities.channels:
            raise ValueError(f"comedi: {self.capabilities.channels} drive outputs need as many "
                             f"channels, comedi.channels = {list(c.channels)}")

    # -- config --------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: RigConfig, **overrides: Any) -> ComediDac:
        """From a full config: ``[dac]`` capabilities and ring size, ``[comedi]`` device;
        ``overrides`` are constructor arguments (``lib=``) or :class:`ComediConfig` fields."""
        caps = DacCapabilities.from_section(section(cfg, "dac"))
        return cls(caps, n_slots=int(require(cfg, "dac.ring_slots")),
                   config=ComediConfig.from_config(cfg), **overrides)

    @classmethod
    def check_config(cls, cfg: RigConfig) -> None:
        """The voltage path, libcomedi installed, and a board that has what ``[comedi]``
        and ``[dac]`` ask for (opened, checked and closed again; nothing written)."""
        super().check_config(cfg)
        config = ComediConfig.from_config(cfg)
        lib = _library(None)
        board = open_board(lib, config, DacCapabilities.from_section(section(cfg, "dac")))
        lib.comedi_close(board.handle)

    @classmethod
    def check_loopback_input(cls, cfg: RigConfig) -> None:
        """``comedi.loopback_input`` must name the AI channel wired back (nothing opened)."""
        if ComediConfig.from_config(cfg).loopback_input < 0:
            raise BackendConfigError("comedi.loopback_input", "names no analog-input channel "
                                     "(-1): set it to the board's AI channel wired back from "
                                     "the test output (comedi_board_info lists them)")

    # -- hooks -----------------------------------------------------------------------
    def _on_configure(self) -> None:
        self._release()  # a reset() driver configured again
        lib = _library(self._lib_arg)
        board = open_board(lib, self.config, self.capabilities)
        caps, c = self.capabilities, self.config
        dev = device_io_new(IO_COMEDI, caps.channels, caps.range_v, caps.code_max)
        w = dev.words
        w[DIO_FN_WRITE] = ctypes.cast(lib.comedi_data_write, ctypes.c_void_p).value
        w[DIO_HANDLE] = board.handle
        w[DIO_SUBDEVICE] = board.subdevice
        w[DIO_RANGE] = c.range
        w[DIO_AREF] = c.aref_code
        for i, ch in enumerate(c.channels):
            w[DIO_CHAN + i] = ch
        self.lib, self.board, self._dev = lib, board, dev
        failed = self._write_safe()  # the first write: a busy subdevice refuses here
        if failed is not None:
            self._release()
            raise BackendConfigError("comedi.device", f"comedi: {board.where}: {failed}")

    def _on_arm(self) -> None:
        failed = self._write_safe()  # still writable (the ring is not armed yet)
        if failed is not None:
            raise ComediLibraryError(f"comedi: {self._where()}: {failed}")

    def _on_safe(self) -> None:
        """The safe codes on every channel, from Python; never raises (signal-safe:
        three bounded calls, no lock). A failure is recorded, raises ``ERR_DEVICE`` in
        the ring's health word and leaves the driver in ERROR."""
        failed = self._write_safe()
        if failed is None:
            return
        self.safe_write_errors += 1
        self.last_error = f"safe: {failed}"
        self.out_buf[ring.H_DRIVER_ERROR] |= ERR_DEVICE
        self.state = LifecycleState.ERROR

    def _on_close(self) -> None:
        self._release()

    # -- helpers -----------------------------------------------------------------------
    def _write_safe(self) -> str | None:
        """comedi_data_write of each channel's safe code; the first failure's text (each
        channel is tried), None when all were written. Never raises."""
        lib, board, dev = self.lib, self.board, self._dev
        if lib is None or board is None or dev is None:
            return None
        failed = None
        c = self.config
        for ch, code in zip(c.channels, self.capabilities.safe_codes, strict=True):
            try:
                r = lib.comedi_data_write(board.handle, board.subdevice, ch, c.range,
                                          c.aref_code, code)
                if r < 0 and failed is None:
                    failed = (f"comedi_data_write(channel {ch}, {code}) failed: "
                              f"{_strerror(lib)}")
            except Exception as exc:  # a broken function table: recorded, never raised
                if failed is None:
                    failed = f"comedi_data_write(channel {ch}): {type(exc).__name__}: {exc}"
        return failed

    def _release(self) -> None:
        """Close the device; a DeviceIO still held by a loop turns into a no-op first."""
        dev, board, lib = self._dev, self.board, self.lib
        if dev is not None:
            dev.words[DIO_KIND] = IO_NONE
            dev.words[DIO_HANDLE] = 0
        if self._ai is not None:  # a loop still holding it reads NaN from now
            disable(self._ai)
            self._ai = None
        self.board = None
        if board is not None and lib is not None and lib.comedi_close(board.handle) < 0:
            self.last_error = f"close: comedi_close({board.where}) failed: {_strerror(lib)}"

    def _where(self) -> str:
        return self.board.where if self.board is not None else self.config.device

    # -- the compiled device stage --------------------------------------------------------
    def device_io(self) -> DeviceIO:
        """The loop's device stage (``IO_COMEDI``), built at configure; after close it
        does nothing (its handle is gone)."""
        if self._dev is None:
            raise DriverStateError(f"comedi: device_io() needs a configured driver "
                                   f"(state {self.state.name})")
        return self._dev

    def host_pause_tolerance_s(self) -> float:
        """0: one sample per tick, the DAC holds the last value and the wings stop."""
        return 0.0

    def loopback_input(self) -> AnalogIn | None:
        """The AI channel ``comedi.loopback_input`` names, checked on the open board and
        built once (None when it names none); after close it reads NaN."""
        if self.config.loopback_input < 0:
            return None
        if self._ai is None:
            if self.board is None or self.lib is None:
                raise DriverStateError(f"comedi: loopback_input() needs a configured "
                                       f"driver (state {self.state.name})")
            self._ai = open_input(self.lib, self.board, self.config)
        return self._ai

    # -- observation -------------------------------------------------------------------
    def counters(self) -> dict[str, Any]:
        """The loop's device writes and failed writes, with the library's last error."""
        w = self._dev.words if self._dev is not None else None
        errors = int(w[DIO_ERRORS]) if w is not None else 0
        last = None
        if errors and self.lib is not None:
            last = _strerror(self.lib)  # comedi_errno now: the loop's failure, at the latest
        return {"device": self._where(), "writes": int(w[DIO_WRITES]) if w is not None else 0,
                "errors": errors, "last_code": int(w[DIO_LAST_ERROR]) if w is not None else 0,
                "last_error": last, "safe_write_errors": self.safe_write_errors}

    @classmethod
    def describe(cls, link: dict[str, Any]) -> str | None:
        """One line for the human flight summary from ``{"driver": counters()}``."""
        d = link.get("driver") or {}
        if "writes" not in d:
            return None
        err = f" (last: {d['last_error']})" if d.get("last_error") else ""
        return f"COMEDI     {d['device']}: {d['writes']} writes, {d['errors']} failed{err}"


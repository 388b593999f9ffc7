"""The Comedi backend against a function-table double of libcomedi (no board, no library).

The double (:class:`FakeComedi`) has libcomedi's function names, each a
``ctypes.CFUNCTYPE`` callback of the C signature written out below from comedilib.h, so
the backend calls it exactly as it calls the library: through ctypes from Python, and by
address (``comedi_data_write``) from the compiled loop's ``device_output``. It acts as a
board (subdevices, channels, maxdata, ranges) and records every call. It is a test tool,
never shipped. What is asserted is the backend's behaviour: what it asks the board at
configure, what it refuses and how it says so, what it writes and when.

With libcomedi installed (``apt-get install libcomedi-dev``) the prototypes below are
also checked against /usr/include/comedilib.h and the real library's symbols; with a
board named by ``HIL_COMEDI_DEVICE`` (e.g. /dev/comedi0) the ``hardware`` tests run the
backend on it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import errno
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from drivers.dac import comedi, registry, ring
from drivers.dac.analog_in import AI_NONE, AIN_ERRORS, AIN_FN_READ, AIN_KIND, analog_read
from drivers.dac.base import BackendConfigError, DacCapabilities, DriverStateError, LifecycleState
from drivers.dac.comedi import ComediConfig, ComediDac
from drivers.dac.device_io import (
    DIO_AREF,
    DIO_CHAN,
    DIO_ERRORS,
    DIO_FN_WRITE,
    DIO_HANDLE,
    DIO_KIND,
    DIO_N_CH,
    DIO_RANGE,
    DIO_SUBDEVICE,
    ERR_DEVICE,
    IO_COMEDI,
    IO_NONE,
    device_output,
)
from hil.core.config import ConfigError, load_config

S = LifecycleState
HEADER = Path("/usr/include/comedilib.h")
HANDLE = 0x5EED0000  # the double's comedi_t *: an address nobody dereferences
AI, AO, DIO = 1, 2, 5  # enum comedi_subdevice_type
BIPOLAR = ((-10.0, 10.0, 0), (-5.0, 5.0, 0))  # (min, max, unit): an NI M-series AO
CAPS = DacCapabilities(channels=3, range_v=(-10.0, 10.0), resolution_bits=16)
SAFE = 32768  # the code for 0 V in [-10, 10] V at 16 bits
CONFIG = ComediConfig(device="/dev/comedi0", subdevice=-1, channels=(0, 1, 2), range=0,
                      aref="ground", loopback_input=-1, loopback_subdevice=-1,
                      loopback_range=0, loopback_aref="ground")

# comedilib.h (libcomedi-dev 0.11), written out here rather than taken from the backend,
# so that a wrong declaration there is caught by the comparison, not copied into the test
PROTOTYPES = {
    "comedi_open": "comedi_t * comedi_open(const char *)",
    "comedi_close": "int comedi_close(comedi_t *)",
    "comedi_errno": "int comedi_errno()",
    "comedi_strerror": "const char * comedi_strerror(int)",
    "comedi_get_driver_name": "const char * comedi_get_driver_name(comedi_t *)",
    "comedi_get_board_name": "const char * comedi_get_board_name(comedi_t *)",
    "comedi_get_n_subdevices": "int comedi_get_n_subdevices(comedi_t *)",
    "comedi_get_subdevice_type": "int comedi_get_subdevice_type(comedi_t *, unsigned int)",
    "comedi_find_subdevice_by_type":
        "int comedi_find_subdevice_by_type(comedi_t *, int, unsigned int)",
    "comedi_get_n_channels": "int comedi_get_n_channels(comedi_t *, unsigned int)",
    "comedi_get_maxdata":
        "lsampl_t comedi_get_maxdata(comedi_t *, unsigned int, unsigned int)",
    "comedi_get_n_ranges": "int comedi_get_n_ranges(comedi_t *, unsigned int, unsigned int)",
    "comedi_get_range": "comedi_range * comedi_get_range(comedi_t *, unsigned int, "
                        "unsigned int, unsigned int)",
    "comedi_data_write": "int comedi_data_write(comedi_t *, unsigned int, unsigned int, "
                         "unsigned int, unsigned int, lsampl_t)",
    "comedi_data_read": "int comedi_data_read(comedi_t *, unsigned int, unsigned int, "
                        "unsigned int, unsigned int, lsampl_t *)",
}
# C type -> ctypes (lsampl_t is comedi.h's unsigned int); a returned pointer is taken as
# an address (a CFUNCTYPE callback cannot return a char * or a struct pointer)
C_ARG = {"comedi_t *": ctypes.c_void_p, "const char *": ctypes.c_char_p,
         "int": ctypes.c_int, "unsigned int": ctypes.c_uint, "lsampl_t": ctypes.c_uint,
         "lsampl_t *": ctypes.POINTER(ctypes.c_uint)}
C_RET = {**C_ARG, "const char *": ctypes.c_void_p, "comedi_range *": ctypes.c_void_p}


def _parse(proto: str) -> tuple[str, str, list[str]]:
    m = re.fullmatch(r"(.+?)\s*\b(comedi_\w+)\((.*)\)", proto)
    assert m, proto
    args = [a.strip() for a in m.group(3).split(",") if a.strip()]
    return m.group(1).strip(), m.group(2), args


def _ctypes_of(name: str) -> tuple[object, tuple]:
    ret, _, args = _parse(PROTOTYPES[name])
    return C_RET[ret], tuple(C_ARG[a] for a in args)


class CRange(ctypes.Structure):
    """comedilib.h's comedi_range, declared again here."""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


class FakeComedi:
    """libcomedi's function table as a board: ctypes callbacks of the C signatures."""

    def __init__(self, subdevices=(AI, AO, DIO), n_channels=4, maxdata=65535,
                 ranges=BIPOLAR, open_errno=0, driver=b"ni_pcimio", board=b"pci-6259",
                 ai_ranges=None):
        self.subdevices, self.n_channels, self.maxdata = list(subdevices), n_channels, maxdata
        # an AI subdevice's ranges, when they differ from the AO's (default the same)
        self._ai_ranges = (CRange * len(ai_ranges))(*ai_ranges) if ai_ranges else None
        self.open_errno = open_errno
        self.calls: list[tuple] = []
        self.writes: list[tuple[int, int, int, int, int, int]] = []
        self.write_result = 1  # comedi_data_write's return: 1 sample written, -1 failed
        self.reads: list[tuple[int, int, int, int, int]] = []
        self.read_result = 1  # comedi_data_read's: 1 sample read, -1 failed
        self.sample = 0  # what the next comedi_data_read reads
        self.errno = 0
        self.closed: list[int] = []
        self._ranges = (CRange * len(ranges))(*ranges)
        self._strings: dict[bytes, ctypes.Array] = {}
        self._names = (driver, board)
        for name in PROTOTYPES:
            ret, args = _ctypes_of(name)
            setattr(self, name, ctypes.CFUNCTYPE(ret, *args)(getattr(self, f"_{name}")))

    def _cstr(self, text: bytes) -> int:
        buf = self._strings.setdefault(text, ctypes.create_string_buffer(text))
        return ctypes.addressof(buf)

    def _fail(self, code: int) -> int:
        self.errno = code
        return -1

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    # each with the C function's arguments, in order
    def _comedi_open(self, path):
        self.calls.append(("comedi_open", path))
        if self.open_errno:
            self.errno = self.open_errno
            return None
        return HANDLE

    def _comedi_close(self, h):
        self.calls.append(("comedi_close", h))
        self.closed.append(h)
        return 0

    def _comedi_errno(self):
        return self.errno

    def _comedi_strerror(self, num):
        return self._cstr(os.strerror(num).encode())

    def _comedi_get_driver_name(self, h):
        self.calls.append(("comedi_get_driver_name", h))
        return self._cstr(self._names[0])

    def _comedi_get_board_name(self, h):
        self.calls.append(("comedi_get_board_name", h))
        return self._cstr(self._names[1])

    def _comedi_get_n_subdevices(self, h):
        self.calls.append(("comedi_get_n_subdevices", h))
        return len(self.subdevices)

    def _comedi_get_subdevice_type(self, h, s):
        self.calls.append(("comedi_get_subdevice_type", h, s))
        assert s < len(self.subdevices), "comedilib does not check this index"
        return self.subdevices[s]

    def _comedi_find_subdevice_by_type(self, h, t, start):
        self.calls.append(("comedi_find_subdevice_by_type", h, t, start))
        for i in range(start, len(self.subdevices)):
            if self.subdevices[i] == t:
                return i
        return self._fail(errno.ENODEV)

    def _comedi_get_n_channels(self, h, s):
        self.calls.append(("comedi_get_n_channels", h, s))
        return self.n_channels

    def _comedi_get_maxdata(self, h, s, ch):
        self.calls.append(("comedi_get_maxdata", h, s, ch))
        return self.maxdata if ch < self.n_channels else 0

    def _ranges_of(self, s):
        if self._ai_ranges is not None and self.subdevices[s] == AI:
            return self._ai_ranges
        return self._ranges

    def _comedi_get_n_ranges(self, h, s, ch):
        self.calls.append(("comedi_get_n_ranges", h, s, ch))
        return len(self._ranges_of(s))

    def _comedi_get_range(self, h, s, ch, r):
        self.calls.append(("comedi_get_range", h, s, ch, r))
        ranges = self._ranges_of(s)
        return ctypes.addressof(ranges[r]) if r < len(ranges) else None

    def _comedi_data_write(self, h, s, ch, r, aref, data):
        self.writes.append((h, s, ch, r, aref, data))
        if self.write_result < 0:
            return self._fail(errno.EIO)
        return self.write_result

    def _comedi_data_read(self, h, s, ch, r, aref, data):
        self.reads.append((h, s, ch, r, aref))
        if self.read_result < 1:
            return self._fail(errno.EIO)
        data[0] = self.sample  # the raw sample the AI channel converted
        return self.read_result


def _driver(fake: FakeComedi, caps: DacCapabilities = CAPS, **config) -> ComediDac:
    return ComediDac(caps, n_slots=16, config=ComediConfig(**{**CONFIG.__dict__, **config}),
                     lib=fake)


# -- signatures and constants --------------------------------------------------------------
def test_the_backend_declares_comedilib_h_signatures():
    assert set(comedi.SIGNATURES) == set(PROTOTYPES)
    for name in PROTOTYPES:
        ret, args = _ctypes_of(name)
        got_ret, got_args = comedi.SIGNATURES[name]
        assert (got_ret, tuple(got_args)) == (ret, args), name
    # the struct comedi_get_range points to, and comedi.h's values
    assert [(f, t) for f, t in comedi.ComediRange._fields_] == CRange._fields_
    assert ctypes.sizeof(comedi.ComediRange) == 24 and comedi.ComediRange.unit.offset == 16
    assert comedi.lsampl_t is ctypes.c_uint
    assert comedi.AREF_CODES == {"ground": 0, "common": 1, "diff": 2, "other": 3}
    assert (comedi.COMEDI_SUBD_AO, comedi.UNIT_VOLT) == (2, 0)


@pytest.mark.skipif(not HEADER.exists(), reason="comedilib.h not installed (libcomedi-dev)")
def test_the_prototypes_are_the_installed_headers():
    # an out-parameter is declared SWIG_OUTPUT(name) (comedi_data_read's data)
    text = re.sub(r"SWIG_OUTPUT\((\w+)\)", r"\1", HEADER.read_text())
    for name, proto in PROTOTYPES.items():
        ret, _, args = _parse(proto)
        m = re.search(rf"([\w ]+\*?)\s*\b{name}\s*\(([^)]*)\)\s*;", text)
        assert m, name
        params = m.group(2).strip()
        got_args = [] if params == "void" else [  # each parameter without its name
            re.sub(r"\s+", " ", re.sub(r"\w+$", "", a.strip())).strip()
            for a in params.split(",")]
        assert re.sub(r"\s+", " ", m.group(1)).strip() == ret, name
        assert got_args == args, name
    assert re.search(r"double min;\s*double max;\s*unsigned int unit;\s*\}\s*comedi_range;",
                     text)
    h = Path("/usr/include/comedi.h").read_text()
    for aref, v in comedi.AREF_CODES.items():
        assert re.search(rf"#define AREF_{aref.upper()}\s+0x0{v}\b", h), aref
    assert re.search(r"#define UNIT_volt\s+0\b", h) and "typedef unsigned int lsampl_t" in h


@pytest.mark.skipif(ctypes.util.find_library("comedi") is None,
                    reason="libcomedi not installed (apt-get install libcomedi0)")
def test_the_real_library_loads_and_names_a_missing_device(tmp_path):
    lib = comedi.load_library()
    for name, (restype, argtypes) in comedi.SIGNATURES.items():
        fn = getattr(lib, name)
        assert fn.restype is restype and tuple(fn.argtypes) == argtypes, name
    absent = str(tmp_path / "comedi9")
    d = ComediDac(CAPS, n_slots=16, config=ComediConfig(**{**CONFIG.__dict__,
                                                            "device": absent}))
    with pytest.raises(BackendConfigError) as e:
        d.configure()
    assert e.value.key == "comedi.device" and "\n" not in str(e.value)
    assert f"cannot open {absent}: No such file or directory" in str(e.value)


# -- config ----------------------------------------------------------------------------
def test_the_shipped_section_and_its_refusals():
    assert ComediConfig.shipped() == CONFIG and CONFIG.aref_code == 0
    cfg = load_config(overrides=["comedi.aref=\"diff\"", "comedi.channels=[3, 1, 2]"])
    c = ComediConfig.from_config(cfg)
    assert c.aref_code == 2 and c.channels == (3, 1, 2)
    with pytest.raises(ConfigError, match=r"'comedi.channels': the drive's outputs need a "
                       r"channel each, got \[1, 1, 2\]"):
        ComediConfig.from_config(load_config(overrides=["comedi.channels=[1, 1, 2]"]))
    with pytest.raises(ConfigError, match=r"comedi\.aref"):
        load_config(overrides=["comedi.aref=\"floating\""])
    with pytest.raises(ConfigError, match=r"comedi\.channels\[0\]"):
        load_config(overrides=["comedi.channels=[70000, 1, 2]"])
    d = ComediDac.from_config(load_config(overrides=["comedi.device=\"/dev/comedi3\""]),
                              lib=FakeComedi())
    assert d.config.device == "/dev/comedi3" and d.capabilities.range_v == (0.0, 3.0)
    assert ComediDac(CAPS, device="/dev/comedi1").config.device == "/dev/comedi1"


def test_the_registry_and_what_the_backend_declares():
    cls = registry.driver_class("comedi")
    assert cls is ComediDac and cls.name == "comedi"
    assert cls.hardware and cls.needs_voltage_path and cls.sim_board is None
    assert cls.param_buf is None and ComediDac(CAPS).host_pause_tolerance_s() == 0.0
    cfg = load_config(overrides=['dac.backend="comedi"', 'sim.actuators="wrench"'])
    with pytest.raises(BackendConfigError, match="'dac.backend': \"comedi\" drives the "
                       "voltage path"):
        cls.check_config(cfg)


# -- configure ------------------------------------------------------------------------
def test_configure_asks_the_board_then_writes_the_safe_codes():
    fake = FakeComedi()
    d = _driver(fake).configure()
    assert d.state is S.INACTIVE
    h = HANDLE
    assert fake.calls[:6] == [
        ("comedi_open", b"/dev/comedi0"), ("comedi_get_driver_name", h),
        ("comedi_get_board_name", h), ("comedi_get_n_subdevices", h),
        ("comedi_find_subdevice_by_type", h, AO, 0), ("comedi_get_n_channels", h, 1)]
    per_channel = fake.calls[6:]
    for ch in (0, 1, 2):  # every channel: maxdata, its ranges, the configured range
        assert ("comedi_get_maxdata", h, 1, ch) in per_channel
        assert ("comedi_get_n_ranges", h, 1, ch) in per_channel
        assert ("comedi_get_range", h, 1, ch, 0) in per_channel
    assert "comedi_close" not in fake.names()
    # the first write at configure, then the base's safe(): the safe codes, each channel
    assert fake.writes == [(h, 1, ch, 0, 0, SAFE) for ch in (0, 1, 2)] * 2
    dev = d.device_io()
    w = dev.words
    assert w[DIO_KIND] == IO_COMEDI and w[DIO_HANDLE] == h and w[DIO_N_CH] == 3
    assert w[DIO_FN_WRITE] == ctypes.cast(fake.comedi_data_write, ctypes.c_void_p).value
    assert (w[DIO_SUBDEVICE], w[DIO_RANGE], w[DIO_AREF]) == (1, 0, 0)
    assert list(w[DIO_CHAN:DIO_CHAN + 3]) == [0, 1, 2]
    assert dev is d.device_io()  # one bundle: the loop's counters are the driver's


def test_an_explicit_subdevice_range_and_reference():
    fake = FakeComedi(subdevices=(AI, AI, AO))
    d = _driver(fake, CAPS, subdevice=2, range=1, aref="diff", channels=(3, 0, 1))
    with pytest.raises(BackendConfigError, match="dac.range_V"):  # range 1 is +-5 V
        d.configure()
    fake.calls.clear()
    d = _driver(fake, DacCapabilities(channels=3, range_v=(-5.0, 5.0), resolution_bits=16),
                subdevice=2, range=1, aref="diff", channels=(3, 0, 1)).configure()
    assert ("comedi_get_subdevice_type", HANDLE, 2) in fake.calls
    assert "comedi_find_subdevice_by_type" not in fake.names()
    assert fake.writes[-3:] == [(HANDLE, 2, ch, 1, 2, SAFE) for ch in (3, 0, 1)]


REFUSALS = [  # (board, config, capabilities, key, what the line says)
    ({"subdevices": (AI, AO, DIO)}, {"subdevice": 0}, CAPS, "comedi.subdevice",
     ["subdevice 0 is not analog output", "0 AI, 1 AO, 2 DIO"]),
    ({"subdevices": (AI, AO)}, {"subdevice": 5}, CAPS, "comedi.subdevice",
     ["has 2 subdevices (0 AI, 1 AO); comedi.subdevice = 5"]),
    ({"subdevices": (AI, DIO)}, {}, CAPS, "comedi.subdevice",
     ["has no analog-output subdevice (subdevices: 0 AI, 1 DIO)"]),
    ({"n_channels": 2}, {}, CAPS, "comedi.channels",
     ["analog-output subdevice 1 has 2 channels (0..1); comedi.channels = [0, 1, 2]"]),
    ({}, {"range": 2}, CAPS, "comedi.range",
     ["channel 0 has 2 ranges (0 [-10, 10] V, 1 [-5, 5] V); comedi.range = 2"]),
    ({"maxdata": 4095}, {}, CAPS, "dac.resolution_bits",
     ["channel 0 has maxdata 4095 (12 bits); dac.resolution_bits = 16 needs 65535"]),
    ({}, {}, DacCapabilities(channels=3, range_v=(0.0, 3.0), resolution_bits=16),
     "dac.range_V", ["channel 0 range 0 is [-10, 10] V, dac.range_V is [0, 3]",
                     "ranges: 0 [-10, 10] V, 1 [-5, 5] V"]),
    ({"ranges": ((0.0, 20.0, 1),)}, {}, CAPS, "comedi.range",
     ["range 0 [0, 20] mA is not in volts"]),
]


@pytest.mark.parametrize("board, config, caps, key, says", REFUSALS,
                         ids=[r[3] + "-" + r[4][0][:24] for r in REFUSALS])
def test_what_the_board_lacks_is_refused_in_one_line(board, config, caps, key, says):
    fake = FakeComedi(**board)
    d = _driver(fake, caps, **config)
    with pytest.raises(BackendConfigError) as e:
        d.configure()
    msg = str(e.value)
    assert e.value.key == key and msg.startswith(f"config key '{key}': comedi: ")
    assert "\n" not in msg and "/dev/comedi0 (ni_pcimio pci-6259)" in msg, msg
    for s in says:
        assert s in msg, msg
    assert fake.closed == [HANDLE] and fake.writes == []  # closed again, nothing written
    assert d.state is S.ERROR
    with pytest.raises(DriverStateError):
        d.device_io()


def test_a_device_that_does_not_open():
    fake = FakeComedi(open_errno=errno.ENOENT)
    d = _driver(fake, device="/dev/comedi7")
    with pytest.raises(BackendConfigError) as e:
        d.configure()
    assert e.value.key == "comedi.device" and "\n" not in str(e.value)
    assert "comedi: cannot open /dev/comedi7: No such file or directory" in str(e.value)
    assert fake.names() == ["comedi_open"] and d.state is S.ERROR
    d.close()
    assert fake.closed == []


def test_a_board_that_refuses_the_first_write():
    fake = FakeComedi()
    fake.write_result = -1
    d = _driver(fake)
    with pytest.raises(BackendConfigError, match=r"'comedi.device': comedi: /dev/comedi0 "
                       r"\(ni_pcimio pci-6259\): comedi_data_write\(channel 0, 32768\) "
                       r"failed: Input/output error$"):
        d.configure()
    assert fake.closed == [HANDLE] and len(fake.writes) == 3  # each channel tried


def test_a_missing_library_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(comedi, "library_path", lambda: str(tmp_path / "libcomedi.so.0"))
    d = ComediDac(CAPS, n_slots=16, config=CONFIG)  # no lib=: loaded at configure
    with pytest.raises(BackendConfigError) as e:
        d.configure()
    msg = str(e.value)
    assert e.value.key == "dac.backend" and "\n" not in msg
    assert msg.startswith("config key 'dac.backend': comedi: libcomedi is not installed "
                          "(apt-get install libcomedi0): ")
    assert d.state is S.ERROR
    d.close()  # nothing was opened
    cfg = load_config(overrides=['dac.backend="comedi"'])
    with pytest.raises(BackendConfigError, match="libcomedi is not installed"):
        ComediDac.check_config(cfg)  # what hil-run asks first: exit 2, before anything


def test_check_config_probes_the_board_and_closes_it(monkeypatch):
    fake = FakeComedi()
    monkeypatch.setattr(comedi, "load_library", lambda: fake)
    ok = load_config(overrides=['dac.backend="comedi"', "dac.range_V=[-10.0, 10.0]"])
    ComediDac.check_config(ok)
    assert fake.closed == [HANDLE] and fake.writes == []
    with pytest.raises(BackendConfigError) as e:  # the shipped [dac] is 0..3 V
        ComediDac.check_config(load_config(overrides=['dac.backend="comedi"']))
    assert e.value.key == "dac.range_V" and fake.closed == [HANDLE, HANDLE]
    with pytest.raises(BackendConfigError, match="'comedi.device'"):
        fake.open_errno = errno.EACCES
        ComediDac.check_config(ok)


# -- safe and close ---------------------------------------------------------------------
def test_safe_writes_the_safe_code_on_each_channel():
    fake = FakeComedi()
    d = _driver(fake, channels=(2, 0, 3)).configure().arm()
    d.write(np.array([40_000, 30_000, 20_000]))
    fake.writes.clear()
    d.safe()
    assert fake.writes == [(HANDLE, 1, ch, 0, 0, SAFE) for ch in (2, 0, 3)]
    assert d.state is S.INACTIVE and d.last_error is None
    assert list(d.output_codes()) == [SAFE] * 3


def test_safe_never_raises_when_the_board_fails():
    fake = FakeComedi()
    d = _driver(fake).configure().arm()
    fake.write_result = -1
    fake.writes.clear()
    d.safe()  # no exception
    assert len(fake.writes) == 3  # every channel tried
    assert d.state is S.ERROR and "comedi_data_write(channel 0, 32768) failed: Input/output " \
        "error" in d.last_error
    assert d.out_buf[ring.H_DRIVER_ERROR] & ERR_DEVICE and d.safe_write_errors == 1

    def broken(*args):
        raise ctypes.ArgumentError("a broken function table")

    fake.comedi_data_write = broken  # not even a C function
    d.safe()
    assert "ArgumentError" in d.last_error
    d.close()
    assert fake.closed == [HANDLE]


def test_close_releases_the_device_and_the_loop_stage():
    fake = FakeComedi()
    d = _driver(fake).configure().arm()
    dev = d.device_io()
    d.close()
    assert fake.closed == [HANDLE] and d.state is S.FINALIZED
    assert fake.writes[-3:] == [(HANDLE, 1, ch, 0, 0, SAFE) for ch in (0, 1, 2)]  # safe first
    assert dev.words[DIO_KIND] == IO_NONE and dev.words[DIO_HANDLE] == 0
    n = len(fake.writes)
    device_output(dev, d.out_buf)  # a loop still holding the stage writes nothing
    assert len(fake.writes) == n
    d.close()
    assert fake.closed == [HANDLE]


def test_reset_and_configure_again_reopens_once():
    fake = FakeComedi()
    d = _driver(fake).configure()
    fake.write_result = -1
    d.safe()
    assert d.state is S.ERROR
    fake.write_result = 1
    d.reset().configure()
    assert fake.closed == [HANDLE] and d.state is S.INACTIVE
    assert fake.names().count("comedi_open") == 2


# -- the compiled path ------------------------------------------------------------------------
def test_the_loop_writes_the_newest_sample_through_comedi_data_write():
    fake = FakeComedi()
    d = _driver(fake, channels=(1, 2, 3), aref="common").configure().arm()
    dev, buf = d.device_io(), d.out_buf
    fake.writes.clear()
    ring.dac_write(buf, np.array([40_000, 30_000, 20_000], np.int64), 7)
    device_output(dev, buf)
    assert fake.writes == [(HANDLE, 1, 1, 0, 1, 40_000), (HANDLE, 1, 2, 0, 1, 30_000),
                           (HANDLE, 1, 3, 0, 1, 20_000)]
    ring.dac_write(buf, np.array([1, 2, 3], np.int64), 8)
    device_output(dev, buf)
    assert [w[5] for w in fake.writes[3:]] == [1, 2, 3]
    buf[ring.H_ARMED] = 0  # disarmed: the safe codes, whatever the ring holds
    fake.writes.clear()
    device_output(dev, buf)
    assert fake.writes == [(HANDLE, 1, ch, 0, 1, SAFE) for ch in (1, 2, 3)]
    assert d.counters() == {"device": "/dev/comedi0 (ni_pcimio pci-6259)", "writes": 3,
                            "errors": 0, "last_code": 0, "last_error": None,
                            "safe_write_errors": 0}


def test_a_failed_write_in_the_loop_raises_err_device():
    fake = FakeComedi()
    d = _driver(fake).configure().arm()
    dev, buf = d.device_io(), d.out_buf
    ring.dac_write(buf, np.array([40_000, 30_000, 20_000], np.int64), 1)
    fake.write_result = -1
    fake.writes.clear()
    device_output(dev, buf)
    assert len(fake.writes) == 1  # the tick stops at the first failure
    assert buf[ring.H_DRIVER_ERROR] & ERR_DEVICE and dev.words[DIO_ERRORS] == 1
    c = d.counters()
    assert c["errors"] == 1 and c["last_code"] == -1 and c["last_error"] == "Input/output error"
    assert ComediDac.describe({"driver": c}) == (
        "COMEDI     /dev/comedi0 (ni_pcimio pci-6259): 1 writes, 1 failed "
        "(last: Input/output error)")


def test_device_io_before_configure_is_refused():
    with pytest.raises(DriverStateError, match="needs a configured driver"):
        _driver(FakeComedi()).device_io()


# -- the loopback input (hil-bench --io-loopback) ------------------------------------------
def test_the_loopback_input_must_be_named_before_anything_opens():
    with pytest.raises(BackendConfigError) as e:
        ComediDac.check_loopback_input(load_config())  # shipped: -1, none
    assert e.value.key == "comedi.loopback_input" and "\n" not in str(e.value)
    assert "set it to the board's AI channel" in str(e.value)
    ComediDac.check_loopback_input(load_config(overrides=["comedi.loopback_input=2"]))
    fake = FakeComedi()
    d = _driver(fake).configure()
    assert d.loopback_input() is None  # names none: nothing asked of the board
    assert "comedi_data_read" not in fake.names() and fake.reads == []
    with pytest.raises(DriverStateError, match="needs a configured driver"):
        _driver(FakeComedi(), loopback_input=0).loopback_input()


def test_the_loopback_keys_are_read_and_checked():
    c = ComediConfig.from_config(load_config(overrides=[
        "comedi.loopback_input=3", "comedi.loopback_subdevice=4", "comedi.loopback_range=2",
        'comedi.loopback_aref="diff"']))
    assert (c.loopback_input, c.loopback_subdevice, c.loopback_range, c.loopback_aref) == (
        3, 4, 2, "diff")
    for bad, key in (("comedi.loopback_input=-2", "comedi.loopback_input"),
                     ("comedi.loopback_input=70000", "comedi.loopback_input"),
                     ("comedi.loopback_subdevice=256", "comedi.loopback_subdevice"),
                     ("comedi.loopback_range=-1", "comedi.loopback_range"),
                     ('comedi.loopback_aref="floating"', "comedi.loopback_aref")):
        with pytest.raises(ConfigError) as e:
            ComediConfig.from_config(load_config(overrides=[bad]))
        assert e.value.key == key and "\n" not in str(e.value), bad


def test_the_loopback_input_is_read_through_comedi_data_read():
    fake = FakeComedi()  # subdevices AI, AO, DIO
    d = _driver(fake, loopback_input=3, loopback_range=1, loopback_aref="diff").configure()
    fake.calls.clear()
    ai = d.loopback_input()
    h = HANDLE
    assert ("comedi_find_subdevice_by_type", h, AI, 0) in fake.calls
    for call in (("comedi_get_n_channels", h, 0), ("comedi_get_maxdata", h, 0, 3),
                 ("comedi_get_n_ranges", h, 0, 3), ("comedi_get_range", h, 0, 3, 1)):
        assert call in fake.calls
    assert ai is d.loopback_input()  # built once
    assert ai.words[AIN_FN_READ] == ctypes.cast(fake.comedi_data_read, ctypes.c_void_p).value
    assert fake.reads == []  # nothing read until the loop reads
    fake.sample = 49152
    # range 1 is [-5, 5] V: comedi_to_phys's linear conversion with maxdata 65535
    assert analog_read(ai) == pytest.approx(-5.0 + 10.0 * 49152 / 65535)
    assert fake.reads == [(h, 0, 3, 1, comedi.AREF_DIFF)]
    fake.read_result = -1
    assert math.isnan(analog_read(ai)) and ai.words[AIN_ERRORS] == 1
    d.close()
    assert ai.words[AIN_KIND] == AI_NONE  # a loop still holding it reads nothing
    assert math.isnan(analog_read(ai)) and len(fake.reads) == 2


def test_an_explicit_loopback_subdevice():
    fake = FakeComedi(subdevices=(AO, DIO, AI))
    d = _driver(fake, loopback_input=0, loopback_subdevice=2).configure()
    fake.sample = 1
    analog_read(d.loopback_input())
    assert ("comedi_get_subdevice_type", HANDLE, 2) in fake.calls
    assert fake.reads == [(HANDLE, 2, 0, 0, 0)]
    d.close()


INPUT_REFUSALS = [  # (board, config, key, what the line says)
    ({"subdevices": (AO, DIO)}, {"loopback_input": 0}, "comedi.loopback_subdevice",
     "has no analog-input subdevice (subdevices: 0 AO, 1 DIO)"),
    ({}, {"loopback_input": 0, "loopback_subdevice": 1}, "comedi.loopback_subdevice",
     "subdevice 1 is not analog input (subdevices: 0 AI, 1 AO, 2 DIO)"),
    ({}, {"loopback_input": 0, "loopback_subdevice": 5}, "comedi.loopback_subdevice",
     "has 3 subdevices (0 AI, 1 AO, 2 DIO); comedi.loopback_subdevice = 5"),
    ({}, {"loopback_input": 4}, "comedi.loopback_input",
     "analog-input subdevice 0 has 4 channels (0..3); comedi.loopback_input = 4"),
    ({}, {"loopback_input": 0, "loopback_range": 2}, "comedi.loopback_range",
     "channel 0 has 2 ranges (0 [-10, 10] V, 1 [-5, 5] V); comedi.loopback_range = 2"),
    ({"ai_ranges": ((4.0, 20.0, 1),)}, {"loopback_input": 0}, "comedi.loopback_range",
     "range 0 [4, 20] mA is not in volts"),
]


@pytest.mark.parametrize("board, config, key, says", INPUT_REFUSALS,
                         ids=[r[2] + "-" + r[3][:24] for r in INPUT_REFUSALS])
def test_what_the_loopback_input_lacks_is_refused_in_one_line(board, config, key, says):
    fake = FakeComedi(**board)
    d = _driver(fake, **config).configure()
    with pytest.raises(BackendConfigError) as e:
        d.loopback_input()
    msg = str(e.value)
    assert e.value.key == key and msg.startswith(f"config key '{key}': comedi: ")
    assert "\n" not in msg and "/dev/comedi0 (ni_pcimio pci-6259)" in msg and says in msg, msg
    assert d.state is S.INACTIVE and fake.reads == []  # the outputs untouched
    d.close()
    assert fake.closed == [HANDLE]


# -- on a board ----------------------------------------------------------------------------
DEVICE = os.environ.get("HIL_COMEDI_DEVICE", "")
needs_board = pytest.mark.skipif(not DEVICE, reason="HIL_COMEDI_DEVICE names no Comedi "
                                 "device (e.g. HIL_COMEDI_DEVICE=/dev/comedi0)")


def _board_capabilities(device: str) -> tuple[DacCapabilities, ComediConfig]:
    """What the board's first analog-output subdevice has (range 0, its maxdata)."""
    lib = comedi.load_library()
    h = lib.comedi_open(device.encode())
    assert h, f"{device}: {comedi._strerror(lib)}"
    try:
        s = lib.comedi_find_subdevice_by_type(h, comedi.COMEDI_SUBD_AO, 0)
        assert s >= 0, f"{device} has no analog-output subdevice"
        n = min(3, lib.comedi_get_n_channels(h, s))
        rng = ctypes.cast(lib.comedi_get_range(h, s, 0, 0),
                          ctypes.POINTER(comedi.ComediRange)).contents
        bits = int(lib.comedi_get_maxdata(h, s, 0)).bit_length()
        caps = DacCapabilities(channels=n, range_v=(rng.min, rng.max), resolution_bits=bits)
    finally:
        lib.comedi_close(h)
    return caps, ComediConfig(device=device, subdevice=-1, channels=tuple(range(n)), range=0,
                              aref="ground", loopback_input=-1, loopback_subdevice=-1,
                              loopback_range=0, loopback_aref="ground")


@pytest.mark.hardware
@needs_board
def test_on_the_board_configure_arm_write_safe_close():
    """Near 0 V only (the safe code and one LSB above it): an amplifier may be attached."""
    caps, config = _board_capabilities(DEVICE)
    d = ComediDac(caps, n_slots=16, config=config).configure().arm()
    dev = d.device_io()
    try:
        for k in range(5):
            codes = np.array([c + (k % 2) for c in caps.safe_codes], np.int64)
            ring.dac_write(d.out_buf, codes, k)
            device_output(dev, d.out_buf)
        assert d.counters()["errors"] == 0 and d.counters()["writes"] == 5
        d.safe()
        assert d.state is S.INACTIVE and d.last_error is None
    finally:
        d.close()
    assert d.state is S.FINALIZED and dev.words[DIO_KIND] == IO_NONE


LOOPBACK_INPUT = os.environ.get("HIL_COMEDI_LOOPBACK_INPUT", "")
wired = pytest.mark.skipif(not (DEVICE and LOOPBACK_INPUT), reason="HIL_COMEDI_DEVICE and "
                           "HIL_COMEDI_LOOPBACK_INPUT name no board and no AI channel wired "
                           "back from its AO channel 1 (e.g. HIL_COMEDI_LOOPBACK_INPUT=0)")


@pytest.mark.hardware
@needs_board
@wired
def test_on_the_board_the_wired_input_reads_back_a_small_step():
    """1/64 of the output range above the safe code on AO channel 1, read back on the
    wired AI channel through the compiled path (an amplifier should be off)."""
    caps, config = _board_capabilities(DEVICE)
    if caps.channels < 2:
        pytest.skip(f"{DEVICE}'s analog-output subdevice has one channel")
    config = dataclasses.replace(config, loopback_input=int(LOOPBACK_INPUT))
    d = ComediDac(caps, n_slots=16, config=config).configure().arm()
    try:
        ai = d.loopback_input()
        dev = d.device_io()
        step = (caps.code_max + 1) // 64
        got = []
        for k, dk in enumerate((0, step, 0)):
            codes = np.array(caps.safe_codes, np.int64)
            codes[1] += dk
            ring.dac_write(d.out_buf, codes, k)
            device_output(dev, d.out_buf)
            got.append(float(np.median([analog_read(ai) for _ in range(32)])))
        want = caps.code_to_volts(caps.safe_codes[1] + step) - caps.code_to_volts(
            caps.safe_codes[1])
        tol = 0.1 * want + 4 * ai.lsb_v[0]
        assert abs((got[1] - got[0]) - want) < tol, (got, want)
        assert abs(got[2] - got[0]) < tol, got
        assert ai.words[AIN_ERRORS] == 0
        d.safe()
    finally:
        d.close()
    assert d.last_error is None, d.last_error

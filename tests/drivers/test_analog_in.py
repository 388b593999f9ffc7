"""The compiled analog-input stage against C doubles of the vendors' read functions.

Each double is a ``ctypes.CFUNCTYPE`` callback of the C signature written out here
(comedilib.h's ``comedi_data_read``, NI-DAQmx's ``DAQmxReadAnalogF64``), handed to the
stage by its address as a backend hands the library's: the compiled ``analog_read``
calls it as it would call the card's library. What is asserted: the arguments the
function received, the volts it returns, and that a failure is counted and read as NaN,
never raised. Test tools, never a device.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

from drivers.dac.analog_in import (
    AI_COMEDI,
    AI_NIDAQ,
    AI_NONE,
    AIN_CLIPPED,
    AIN_ERRORS,
    AIN_KIND,
    AIN_LAST_ERROR,
    AIN_READS,
    AIN_WARNINGS,
    NO_SAMPLE,
    analog_in_counters,
    analog_in_none,
    analog_read,
    comedi_input,
    disable,
    nidaq_input,
)

COMEDI_HANDLE = 0x5EED0000
TASK = 0x5A5A0
# int comedi_data_read(comedi_t *, unsigned int subd, unsigned int chan, unsigned int
#                      range, unsigned int aref, lsampl_t *data)
COMEDI_READ = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint,
                               ctypes.c_uint, ctypes.c_uint, ctypes.POINTER(ctypes.c_uint))
# int32 DAQmxReadAnalogF64(TaskHandle, int32 numSampsPerChan, float64 timeout, bool32
#   fillMode, float64 readArray[], uInt32 arraySizeInSamps, int32 *sampsPerChanRead,
#   bool32 *reserved)
DAQMX_READ = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_int32, ctypes.c_double,
                              ctypes.c_uint32, ctypes.POINTER(ctypes.c_double), ctypes.c_uint32,
                              ctypes.POINTER(ctypes.c_int32), ctypes.c_void_p)


class ComediReadDouble:
    """comedi_data_read as a C callback: returns ``sample`` (a test tool)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.sample = 0
        self.result = 1
        self._fn = COMEDI_READ(self._read)

    def _read(self, h, s, ch, r, aref, data):
        self.calls.append((h or 0, s, ch, r, aref))
        if self.result < 1:
            return self.result
        data[0] = self.sample
        return self.result

    @property
    def address(self) -> int:
        return ctypes.cast(self._fn, ctypes.c_void_p).value


class DaqmxReadDouble:
    """DAQmxReadAnalogF64 as a C callback: one sample of ``volts`` (a test tool)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.volts = 0.0
        self.code = 0
        self.samples = 1
        self._fn = DAQMX_READ(self._read)

    def _read(self, task, n, timeout, fill, data, size, read, reserved):
        self.calls.append((task or 0, n, timeout, fill, size, reserved))
        if self.code >= 0:
            data[0] = self.volts
        read[0] = self.samples
        return self.code

    @property
    def address(self) -> int:
        return ctypes.cast(self._fn, ctypes.c_void_p).value


def test_a_comedi_read_passes_the_channel_and_converts_linearly():
    fake = ComediReadDouble()
    ai = comedi_input(fake.address, COMEDI_HANDLE, subdevice=0, chan=5, rng=1, aref=2,
                      maxdata=65535, range_v=(-10.0, 10.0))
    assert ai.words[AIN_KIND] == AI_COMEDI
    for raw in (1, 16384, 32768, 65534):
        fake.sample = raw
        # comedi_to_phys for a linear range: min + (max - min) * raw / maxdata
        assert analog_read(ai) == pytest.approx(-10.0 + 20.0 * raw / 65535, abs=1e-12)
    assert fake.calls == [(COMEDI_HANDLE, 0, 5, 1, 2)] * 4
    assert ai.words[AIN_READS] == 4 and ai.words[AIN_ERRORS] == 0
    assert ai.words[AIN_CLIPPED] == 0
    assert analog_in_counters(ai)["lsb_V"] == pytest.approx(20.0 / 65535)


def test_a_comedi_sample_at_either_end_is_converted_and_counted_as_clipped():
    fake = ComediReadDouble()
    ai = comedi_input(fake.address, COMEDI_HANDLE, 0, 0, 0, 0, 4095, (0.0, 5.0))
    fake.sample = 0
    assert analog_read(ai) == 0.0
    fake.sample = 4095
    assert analog_read(ai) == 5.0
    assert ai.words[AIN_CLIPPED] == 2 and ai.words[AIN_ERRORS] == 0


def test_a_failed_comedi_read_is_counted_and_reads_nan():
    fake = ComediReadDouble()
    ai = comedi_input(fake.address, COMEDI_HANDLE, 0, 0, 0, 0, 65535, (-10.0, 10.0))
    fake.result = -1
    assert math.isnan(analog_read(ai))
    fake.result = 0  # no sample read: not a reading either
    assert math.isnan(analog_read(ai))
    assert ai.words[AIN_ERRORS] == 2 and ai.words[AIN_LAST_ERROR] == 0
    fake.result, fake.sample = 1, 32768
    assert analog_read(ai) == pytest.approx(20.0 * 32768 / 65535 - 10.0)
    c = analog_in_counters(ai)
    assert (c["reads"], c["errors"]) == (3, 2)


def test_an_nidaq_read_is_one_sample_of_the_task_in_volts():
    fake = DaqmxReadDouble()
    ai = nidaq_input(fake.address, TASK, 0.01, (-10.0, 10.0), 20.0 / 65536)
    assert ai.words[AIN_KIND] == AI_NIDAQ
    fake.volts = 1.234
    assert analog_read(ai) == 1.234
    # one sample per channel, the timeout in s, GroupByChannel, room for one, NULL reserved
    assert fake.calls == [(TASK, 1, pytest.approx(0.01), 0, 1, None)]
    fake.code = 200_010  # a warning: the sample counts, the warning is counted
    fake.volts = -0.5
    assert analog_read(ai) == -0.5
    assert ai.words[AIN_WARNINGS] == 1 and ai.words[AIN_ERRORS] == 0


def test_a_failed_nidaq_read_is_counted_with_its_code_and_reads_nan():
    fake = DaqmxReadDouble()
    ai = nidaq_input(fake.address, TASK, 0.01, (-10.0, 10.0), 20.0 / 65536)
    fake.code = -200_279
    assert math.isnan(analog_read(ai))
    assert ai.words[AIN_ERRORS] == 1 and ai.words[AIN_LAST_ERROR] == -200_279
    fake.code, fake.samples = 0, 0  # success without a sample
    assert math.isnan(analog_read(ai))
    assert ai.words[AIN_ERRORS] == 2 and ai.words[AIN_LAST_ERROR] == NO_SAMPLE


def test_no_input_and_a_disabled_one_read_nan_without_calling():
    assert math.isnan(analog_read(analog_in_none()))
    fake = ComediReadDouble()
    ai = comedi_input(fake.address, COMEDI_HANDLE, 0, 0, 0, 0, 65535, (-10.0, 10.0))
    disable(ai)  # the backend closed: its handle is gone
    assert ai.words[AIN_KIND] == AI_NONE
    assert math.isnan(analog_read(ai)) and fake.calls == []
    assert ai.words[AIN_READS] == 0


def test_what_the_stage_refuses_to_build():
    fake = ComediReadDouble()
    with pytest.raises(ValueError, match="maxdata"):
        comedi_input(fake.address, COMEDI_HANDLE, 0, 0, 0, 0, 0, (-10.0, 10.0))
    with pytest.raises(ValueError, match="increasing"):
        comedi_input(fake.address, COMEDI_HANDLE, 0, 0, 0, 0, 65535, (1.0, 1.0))
    with pytest.raises(ValueError, match="address"):
        comedi_input(0, COMEDI_HANDLE, 0, 0, 0, 0, 65535, (-10.0, 10.0))
    with pytest.raises(ValueError, match="timeout"):
        nidaq_input(fake.address, TASK, 0.0, (-10.0, 10.0), 1e-3)
    assert np.isnan(analog_in_counters(nidaq_input(fake.address, TASK, 0.01, (-1.0, 1.0),
                                                   math.nan))["lsb_V"])

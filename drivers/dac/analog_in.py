"""The compiled analog-input stage: one card input read by the paced loop, in volts.

Why: the bring-up test (``hil-bench --io-loopback``) wires one DAC output back to an
analog input of the same card and times what the tick wrote against what comes back,
at the loop's rate. The read must then happen in the loop, with no Python between the
write and the read, as the write does (``drivers.dac.device_io``): the backend hands
the loop an :class:`AnalogIn` (``DacDriver.loopback_input``, after configure) holding
its library's read function's address and handle, and ``analog_read`` calls it by
address (``hil.core.ccall``), so the loop compiles once and caches:

- ``AI_COMEDI``: ``comedi_data_read`` of one channel, the raw sample turned into volts
  linearly from the range's [min, max] and the channel's maxdata, as ``comedi_to_phys``
  does for a linear range (with ``COMEDI_OOR_NUMBER``: a sample at 0 or maxdata is
  converted too, and counted as clipped, since the input was at or past its range);
- ``AI_NIDAQ``: ``DAQmxReadAnalogF64`` of one sample from an on-demand AI task (no
  sample clock: the conversion happens when the read is made), already in volts.

A failed read never raises in compiled code: it is counted (``AIN_ERRORS``, the
library's code in ``AIN_LAST_ERROR``) and returns NaN, which the analysis treats as
no reading. :func:`analog_in_none` reads nothing (NaN). Nothing here allocates.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from hil.core.ccall import ccall_comedi_data_read, ccall_daqmx_read_f64
from hil.core.fields import Layout

AI_NONE = 0  # nothing to read (a backend without an input, or one closed since)
AI_COMEDI = 1  # comedi_data_read, raw -> volts here
AI_NIDAQ = 2  # DAQmxReadAnalogF64, one sample of an on-demand task

GROUP_BY_CHANNEL = 0  # DAQmx_Val_GroupByChannel, the read's fillMode
NO_SAMPLE = -1  # AIN_LAST_ERROR: NI's read returned no error but no sample either

ANALOG_IN_WORDS = Layout("AIN_", (
    ("kind", 1, "AI_NONE | AI_COMEDI | AI_NIDAQ"),
    ("fn_read", 1, "address of the read function"),
    ("handle", 1, "comedi_t * or TaskHandle"),
    ("subdevice", 1, "Comedi analog-input subdevice"),
    ("chan", 1, "Comedi channel"),
    ("range", 1, "Comedi range index"),
    ("aref", 1, "Comedi analog reference (AREF_GROUND, ...)"),
    ("maxdata", 1, "Comedi: the channel's largest raw sample"),
    ("timeout_ns", 1, "NI: the read's timeout"),
    ("reads", 1, "reads made"),
    ("errors", 1, "reads that failed (each returned NaN)"),
    ("last_error", 1, "the library's code of the last failed read (0 none)"),
    ("warnings", 1, "NI: reads that returned a warning (> 0)"),
    ("clipped", 1, "Comedi: samples at 0 or maxdata (the input at or past its range)"),
), size=16)
AIN_KIND = ANALOG_IN_WORDS.KIND
AIN_FN_READ = ANALOG_IN_WORDS.FN_READ
AIN_HANDLE = ANALOG_IN_WORDS.HANDLE
AIN_SUBDEVICE = ANALOG_IN_WORDS.SUBDEVICE
AIN_CHAN = ANALOG_IN_WORDS.CHAN
AIN_RANGE = ANALOG_IN_WORDS.RANGE
AIN_AREF = ANALOG_IN_WORDS.AREF
AIN_MAXDATA = ANALOG_IN_WORDS.MAXDATA
AIN_TIMEOUT_NS = ANALOG_IN_WORDS.TIMEOUT_NS
AIN_READS = ANALOG_IN_WORDS.READS
AIN_ERRORS = ANALOG_IN_WORDS.ERRORS
AIN_LAST_ERROR = ANALOG_IN_WORDS.LAST_ERROR
AIN_WARNINGS = ANALOG_IN_WORDS.WARNINGS
AIN_CLIPPED = ANALOG_IN_WORDS.CLIPPED
AIN_N = ANALOG_IN_WORDS.size


class AnalogIn(NamedTuple):
    """What the paced loop needs to read one card input, all preallocated."""

    words: np.ndarray  # int64[AIN_N]
    range_v: np.ndarray  # float64[2]: the input's range (Comedi: raw -> volts)
    lsb_v: np.ndarray  # float64[1]: the input's resolution, V (the analysis's prediction)
    raw: np.ndarray  # uint32[1]: Comedi's lsampl_t out-parameter (scratch)
    value: np.ndarray  # float64[1]: NI's read array, one sample (scratch)
    out: np.ndarray  # int32[1]: NI's sampsPerChanRead (scratch)


def _new(kind: int, fn_read: int, handle: int, range_v: tuple[float, float],
         lsb_v: float) -> AnalogIn:
    lo, hi = float(range_v[0]), float(range_v[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"an analog input's range must be increasing, got [{lo}, {hi}]")
    w = np.zeros(AIN_N, np.int64)
    w[AIN_KIND] = kind
    w[AIN_FN_READ] = int(fn_read)
    w[AIN_HANDLE] = int(handle)
    if kind != AI_NONE and (w[AIN_FN_READ] == 0 or w[AIN_HANDLE] == 0):
        raise ValueError("an analog input needs its read function's address and a handle")
    return AnalogIn(w, np.array([lo, hi]), np.array([float(lsb_v)]), np.zeros(1, np.uint32),
                    np.zeros(1), np.zeros(1, np.int32))


def analog_in_none() -> AnalogIn:
    """No input: ``analog_read`` returns NaN and counts nothing."""
    return _new(AI_NONE, 0, 0, (0.0, 1.0), 0.0)


def comedi_input(fn_read: int, handle: int, subdevice: int, chan: int, rng: int, aref: int,
                 maxdata: int, range_v: tuple[float, float]) -> AnalogIn:
    """A Comedi AI channel: ``comedi_data_read`` at ``fn_read`` on ``handle``; the range
    ``range_v`` (the range index ``rng``'s [min, max] volts) and ``maxdata`` convert."""
    if not 0 < maxdata <= 0xFFFFFFFF:
        raise ValueError(f"comedi: an analog input's maxdata must be in [1, 2**32 - 1], "
                         f"got {maxdata}")
    ai = _new(AI_COMEDI, fn_read, handle, range_v,
              (float(range_v[1]) - float(range_v[0])) / maxdata)
    w = ai.words
    w[AIN_SUBDEVICE], w[AIN_CHAN], w[AIN_RANGE], w[AIN_AREF] = subdevice, chan, rng, aref
    w[AIN_MAXDATA] = maxdata
    return ai


def nidaq_input(fn_read: int, task: int, timeout_s: float, range_v: tuple[float, float],
                lsb_v: float) -> AnalogIn:
    """An on-demand NI-DAQmx AI task of one channel: ``DAQmxReadAnalogF64`` at
    ``fn_read``; ``range_v`` and ``lsb_v`` are the channel's, for the report."""
    if not 0 < timeout_s <= 10.0:
        raise ValueError(f"nidaq: the read's timeout must be in (0, 10] s, got {timeout_s}")
    ai = _new(AI_NIDAQ, fn_read, task, range_v, lsb_v)
    ai.words[AIN_TIMEOUT_NS] = int(round(timeout_s * 1e9))
    return ai


def disable(ai: AnalogIn) -> None:
    """The input's handle is going away (the backend closes): reads return NaN from now."""
    ai.words[AIN_KIND] = AI_NONE
    ai.words[AIN_HANDLE] = 0


@njit(cache=True, nogil=True)
def _failed(ai: AnalogIn, code: int) -> float:
    ai.words[AIN_ERRORS] += 1
    ai.words[AIN_LAST_ERROR] = code
    return np.nan


@njit(cache=True, nogil=True)
def analog_read(ai: AnalogIn) -> float:
    """One reading of the input, volts; NaN when the read failed (counted) or there is
    no input."""
    w = ai.words
    kind = w[AIN_KIND]
    if kind == AI_COMEDI:
        w[AIN_READS] += 1
        ai.raw[0] = 0
        r = ccall_comedi_data_read(w[AIN_FN_READ], w[AIN_HANDLE], w[AIN_SUBDEVICE],
                                   w[AIN_CHAN], w[AIN_RANGE], w[AIN_AREF], ai.raw.ctypes.data)
        if r < 1:  # 1: one sample read
            return _failed(ai, r)
        d = np.int64(ai.raw[0])
        maxdata = w[AIN_MAXDATA]
        if d <= 0 or d >= maxdata:
            w[AIN_CLIPPED] += 1
        lo = ai.range_v[0]
        return lo + (ai.range_v[1] - lo) * (d / maxdata)
    if kind == AI_NIDAQ:
        w[AIN_READS] += 1
        ai.out[0] = 0
        r = ccall_daqmx_read_f64(w[AIN_FN_READ], w[AIN_HANDLE], 1, w[AIN_TIMEOUT_NS] * 1e-9,
                                 GROUP_BY_CHANNEL, ai.value.ctypes.data, 1, ai.out.ctypes.data)
        if r < 0:
            return _failed(ai, r)
        if ai.out[0] < 1:
            return _failed(ai, NO_SAMPLE)
        if r > 0:
            w[AIN_WARNINGS] += 1
        return ai.value[0]
    return np.nan


def analog_in_counters(ai: AnalogIn) -> dict[str, int | float]:
    """The input's counters and range, for the bring-up report."""
    w = ai.words
    return {"reads": int(w[AIN_READS]), "errors": int(w[AIN_ERRORS]),
            "last_error": int(w[AIN_LAST_ERROR]), "warnings": int(w[AIN_WARNINGS]),
            "clipped": int(w[AIN_CLIPPED]), "range_V": [float(v) for v in ai.range_v],
            "lsb_V": float(ai.lsb_v[0])}

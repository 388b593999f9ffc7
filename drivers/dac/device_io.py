"""The compiled device stage: a DAQ card written (and, if it paces, waited for) by the tick.

Why: the ring (``drivers.dac.ring``) suits a backend whose consumer runs elsewhere (the
simulated world, a CAN drain thread). A PCI/PCIe analog-output card is written from the
loop itself, once per tick, with no Python between the tick and the card: the backend
hands the paced loop a :class:`DeviceIO` at configure (its library's function
addresses and handle, the channels, the range) and the loop calls, every tick,

- ``device_output``: the ring's newest sample (the safe codes whenever the ring is
  disarmed, as every consumer must) to the card, through the library's C function
  (``hil.core.ccall``): Comedi's ``comedi_data_write`` per channel, or NI-DAQmx's
  ``DAQmxWriteAnalogF64`` with one sample per channel;
- for the ``can`` backend (``IO_CAN``), the SETPOINT frame of each newly published
  parameter sample (the ring here is its parameter ring): encoded and sealed in compiled
  code (:mod:`drivers.dac.can_frames`) and sent with libc's ``send`` on the SocketCAN
  socket, or put on a simulated bus's frame FIFO -- so a board's 5 ms watchdog hears the
  loop, not whenever the interpreter next runs a Python thread;
- ``device_wait``, when the card paces the loop (NI's hardware-timed single point):
  ``DAQmxWaitForNextSampleClock`` instead of sleeping on the host clock; the card's
  late flag is returned (the rig counts it as an overrun).

A failed call sets ``ERR_DEVICE`` in the ring's driver-health word, so the next tick
latches ``driver-error`` as for any backend, and keeps the library's code in
``DIO_LAST_ERROR`` for the backend to name. Backends without a card hand
:func:`device_io_none` (nothing done). Nothing here allocates or returns to Python.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac import can_frames as CF
from drivers.dac.can_protocol import (
    CMD_ARM,
    ERR_TX,
    ID_COMMAND,
    ID_SETPOINT,
    N_RAW,
    encode_setpoint,
)
from drivers.dac.ring import (
    H_ARMED,
    H_DRIVER_ERROR,
    H_NCH,
    H_NSLOTS,
    H_WSEQ,
    HDR,
    SL_CODES,
    ring_read,
)
from drivers.dac.waveform import f64_of_bits
from hil.core.ccall import (
    ccall_comedi_data_write,
    ccall_daqmx_wait_next_sample_clock,
    ccall_daqmx_write_f64,
    ccall_send,
)
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout

IO_NONE = 0  # the ring's consumer is elsewhere (loopback world, CAN drain, null)
IO_COMEDI = 1  # comedi_data_write, one call per channel
IO_NIDAQ = 2  # DAQmxWriteAnalogF64, one sample per channel
IO_CAN = 3  # a SETPOINT frame per published parameter sample (the can backend)

TX_SOCKET = 0  # CAN: send() on a SocketCAN raw socket (handle = its file descriptor)
TX_FIFO = 1  # CAN: a simulated bus's frame FIFO (drivers.dac.can_frames)
MSG_DONTWAIT = 0x40  # linux/socket.h: a full transmit queue fails the send, never waits

PACE_HOST = 0  # the loop sleeps or spins on CLOCK_MONOTONIC
PACE_DEVICE = 1  # the loop waits for the card's next sample clock

MAX_CHANNELS = 8
# the driver-health bit a failed device call raises (the CAN backend's bits sit below
# 1 << 8, the amplifier's fault line is 1 << 8)
ERR_DEVICE = 1 << 9

DEVICE_WORDS = Layout("DIO_", (
    ("kind", 1, "IO_NONE | IO_COMEDI | IO_NIDAQ"),
    ("pace", 1, "PACE_HOST | PACE_DEVICE"),
    ("fn_write", 1, "address of the write function"),
    ("fn_wait", 1, "address of the wait-for-sample-clock function (PACE_DEVICE)"),
    ("handle", 1, "comedi_t * or TaskHandle"),
    ("n_ch", 1, "channels written, in the drive's order (bias, left, right)"),
    ("subdevice", 1, "Comedi analog-output subdevice"),
    ("range", 1, "Comedi range index"),
    ("aref", 1, "Comedi analog reference (AREF_GROUND, ...)"),
    ("auto_start", 1, "NI: autoStart of the write (on-demand tasks start on write)"),
    ("timeout_ns", 1, "NI: the write's and the wait's timeout"),
    ("code_max", 1, "highest DAC code (codes -> volts for NI)"),
    ("chan", MAX_CHANNELS, "Comedi channel numbers"),
    ("writes", 1, "device writes made"),
    ("errors", 1, "device calls that failed"),
    ("last_error", 1, "the library's code of the last failed call (0 none)"),
    ("warnings", 1, "NI: calls that returned a warning (> 0)"),
    ("late", 1, "sample clocks the card reported the loop late for"),
    ("waits", 1, "waits for the sample clock"),
    ("tx", 1, "CAN: TX_SOCKET | TX_FIFO"),
    ("cursor", 2, "CAN: the parameter ring's read cursor (ring.new_cursor's two words)"),
    ("seq", 1, "CAN: the host's SETPOINT sequence (the Python side's sends share it)"),
    ("fail_limit", 1, "CAN: failed sends in a row that raise ERR_TX"),
    ("fail_run", 1, "CAN: failed sends in a row now"),
    ("last_send_ns", 1, "CAN: CLOCK_MONOTONIC ns of the newest setpoint sent"),
    ("max_gap_ns", 1, "CAN: longest silence between two setpoints sent (what the "
                      "board's watchdog hears)"),
    ("arm_pending", 1, "CAN: send ARM just before the next setpoint (then 0)"),
    ("cmd_seq", 1, "CAN: the host's COMMAND sequence (the Python side's sends share it)"),
), size=48)
DIO_KIND = DEVICE_WORDS.KIND
DIO_PACE = DEVICE_WORDS.PACE
DIO_FN_WRITE = DEVICE_WORDS.FN_WRITE
DIO_FN_WAIT = DEVICE_WORDS.FN_WAIT
DIO_HANDLE = DEVICE_WORDS.HANDLE
DIO_N_CH = DEVICE_WORDS.N_CH
DIO_SUBDEVICE = DEVICE_WORDS.SUBDEVICE
DIO_RANGE = DEVICE_WORDS.RANGE
DIO_AREF = DEVICE_WORDS.AREF
DIO_AUTO_START = DEVICE_WORDS.AUTO_START
DIO_TIMEOUT_NS = DEVICE_WORDS.TIMEOUT_NS
DIO_CODE_MAX = DEVICE_WORDS.CODE_MAX
DIO_CHAN = DEVICE_WORDS.CHAN
DIO_WRITES = DEVICE_WORDS.WRITES
DIO_ERRORS = DEVICE_WORDS.ERRORS
DIO_LAST_ERROR = DEVICE_WORDS.LAST_ERROR
DIO_WARNINGS = DEVICE_WORDS.WARNINGS
DIO_LATE = DEVICE_WORDS.LATE
DIO_WAITS = DEVICE_WORDS.WAITS
DIO_TX = DEVICE_WORDS.TX
DIO_CURSOR = DEVICE_WORDS.CURSOR
DIO_SEQ = DEVICE_WORDS.SEQ
DIO_FAIL_LIMIT = DEVICE_WORDS.FAIL_LIMIT
DIO_FAIL_RUN = DEVICE_WORDS.FAIL_RUN
DIO_LAST_SEND_NS = DEVICE_WORDS.LAST_SEND_NS
DIO_MAX_GAP_NS = DEVICE_WORDS.MAX_GAP_NS
DIO_ARM_PENDING = DEVICE_WORDS.ARM_PENDING
DIO_CMD_SEQ = DEVICE_WORDS.CMD_SEQ
DIO_N = DEVICE_WORDS.size


class DeviceIO(NamedTuple):
    """What the paced loop needs to write (and wait for) one card, all preallocated."""

    words: np.ndarray  # int64[DIO_N]
    volts: np.ndarray  # float64[MAX_CHANNELS]: one NI sample (scratch)
    codes: np.ndarray  # int64[MAX_CHANNELS]: the ring's newest sample (scratch)
    range_v: np.ndarray  # float64[2]: the output range, for codes -> volts
    out: np.ndarray  # int32[2]: the C calls' out-parameters (samples written, isLate)
    params: np.ndarray  # int64: CAN: the backend's parameter ring (else one unused word)
    fifo: np.ndarray  # int64: CAN, TX_FIFO: the simulated bus (else one unused word)
    frame: np.ndarray  # uint8[16]: CAN, TX_SOCKET: one struct can_frame (scratch)
    raw: np.ndarray  # int64[8]: CAN: the SETPOINT's raw field codes (scratch)


def device_io_new(kind: int, n_channels: int, range_v: tuple[float, float], code_max: int,
                  pace: int = PACE_HOST, params: np.ndarray | None = None,
                  fifo: np.ndarray | None = None) -> DeviceIO:
    """An empty device stage of ``kind``; the backend fills in addresses and handle
    (``params``, ``fifo``: a CAN stage's parameter ring and simulated bus)."""
    if not 1 <= n_channels <= MAX_CHANNELS:
        raise ValueError(f"a device stage writes 1..{MAX_CHANNELS} channels, got {n_channels}")
    w = np.zeros(DIO_N, np.int64)
    w[DIO_KIND] = kind
    w[DIO_PACE] = pace
    w[DIO_N_CH] = n_channels
    w[DIO_CODE_MAX] = code_max
    w[DIO_TIMEOUT_NS] = 10_000_000
    return DeviceIO(w, np.zeros(MAX_CHANNELS), np.zeros(MAX_CHANNELS, np.int64),
                    np.array([float(range_v[0]), float(range_v[1])]), np.zeros(2, np.int32),
                    params if params is not None else np.zeros(1, np.int64),
                    fifo if fifo is not None else np.zeros(1, np.int64),
                    np.zeros(CF.CAN_FRAME_SIZE, np.uint8), np.zeros(MAX_CHANNELS, np.int64))


def can_stage(params: np.ndarray, fifo: np.ndarray | None, fd: int = -1, send_fn: int = 0,
              fail_limit: int = 3) -> DeviceIO:
    """The ``can`` backend's stage, sending from its parameter ring ``params``: frames to
    the simulated bus ``fifo``, or (``fifo`` None) to the SocketCAN socket ``fd`` through
    libc's ``send`` at address ``send_fn``."""
    dev = device_io_new(IO_CAN, N_RAW, (0.0, 1.0), 1, params=params, fifo=fifo)
    w = dev.words
    w[DIO_TX] = TX_FIFO if fifo is not None else TX_SOCKET
    w[DIO_HANDLE] = int(fd)
    w[DIO_FN_WRITE] = int(send_fn)
    w[DIO_FAIL_LIMIT] = max(1, int(fail_limit))
    if fifo is None and (fd < 0 or send_fn == 0):
        raise ValueError("a SocketCAN stage needs the socket's descriptor and send()")
    return dev


def device_io_none() -> DeviceIO:
    """No card in the loop (the ring's consumer is elsewhere): both calls do nothing."""
    return device_io_new(IO_NONE, 1, (0.0, 1.0), 1)


@njit(cache=True, nogil=True, inline="always")
def newest_codes(ring: np.ndarray, out: np.ndarray) -> int:
    """The codes a consumer must output now: the newest published sample, or the safe
    codes when the ring is disarmed or empty. Returns the channel count."""
    n_ch = ring[H_NCH]
    wseq = ring[H_WSEQ]
    if ring[H_ARMED] == 0 or wseq == 0:
        for i in range(n_ch):
            out[i] = ring[HDR + i]
        return n_ch
    base = HDR + n_ch + ((wseq - 1) % ring[H_NSLOTS]) * (SL_CODES + n_ch)
    for i in range(n_ch):
        out[i] = ring[base + SL_CODES + i]
    return n_ch


@njit(cache=True, nogil=True)
def _failed(dev: DeviceIO, ring: np.ndarray, code: int) -> None:
    dev.words[DIO_ERRORS] += 1
    dev.words[DIO_LAST_ERROR] = code
    ring[H_DRIVER_ERROR] |= ERR_DEVICE


@njit(cache=True, nogil=True)
def device_output(dev: DeviceIO, ring: np.ndarray) -> None:
    """Write the ring's newest sample (or its safe codes) to the card; a failure raises
    ``ERR_DEVICE`` in the ring's health word. (The ``can`` stage sends from its
    parameter ring, ``dev.params``.)"""
    w = dev.words
    kind = w[DIO_KIND]
    if kind == IO_NONE:
        return
    if kind == IO_CAN:
        if ring[H_ARMED] == 0:  # the tick cut off: no more setpoints
            return
        if not can_output(dev, dev.params) and dev.params[H_DRIVER_ERROR] & ERR_TX:
            ring[H_DRIVER_ERROR] |= ERR_TX
        return
    n = min(newest_codes(ring, dev.codes), w[DIO_N_CH])
    w[DIO_WRITES] += 1
    if kind == IO_COMEDI:
        for i in range(n):
            r = ccall_comedi_data_write(w[DIO_FN_WRITE], w[DIO_HANDLE], w[DIO_SUBDEVICE],
                                        w[DIO_CHAN + i], w[DIO_RANGE], w[DIO_AREF],
                                        dev.codes[i])
            if r < 0:
                _failed(dev, ring, r)
                return
    elif kind == IO_NIDAQ:
        lo = dev.range_v[0]
        span = dev.range_v[1] - lo
        cmax = w[DIO_CODE_MAX]
        for i in range(n):
            dev.volts[i] = lo + span * dev.codes[i] / cmax
        r = ccall_daqmx_write_f64(w[DIO_FN_WRITE], w[DIO_HANDLE], 1, w[DIO_AUTO_START],
                                  w[DIO_TIMEOUT_NS] * 1e-9, 0, dev.volts.ctypes.data,
                                  dev.out.ctypes.data)
        if r < 0:
            _failed(dev, ring, r)
        elif r > 0:
            w[DIO_WARNINGS] += 1


@njit(cache=True, nogil=True)
def _can_send(dev: DeviceIO, can_id: int, dlc: int, word: int, now: int) -> bool:
    """One frame onto the stage's transport; a failure counted, ``DIO_FAIL_LIMIT`` in a
    row raising ``ERR_TX`` in the parameter ring's health word."""
    w = dev.words
    if w[DIO_TX] == TX_FIFO:
        ok = CF.fifo_push(dev.fifo, now, can_id, dlc, word)
        r = 0 if ok else -1
    else:
        CF.socketcan_frame(can_id, dlc, word, dev.frame)
        r = ccall_send(w[DIO_FN_WRITE], w[DIO_HANDLE], dev.frame.ctypes.data,
                       CF.CAN_FRAME_SIZE, MSG_DONTWAIT)
        ok = r == CF.CAN_FRAME_SIZE
    if not ok:
        w[DIO_ERRORS] += 1
        w[DIO_LAST_ERROR] = r
        w[DIO_FAIL_RUN] += 1
        if w[DIO_FAIL_RUN] >= w[DIO_FAIL_LIMIT]:
            dev.params[H_DRIVER_ERROR] |= ERR_TX
        return False
    w[DIO_FAIL_RUN] = 0
    return True


@njit(cache=True, nogil=True)
def can_output(dev: DeviceIO, pring: np.ndarray) -> bool:
    """The newest unsent parameter sample of ``pring`` as one SETPOINT frame; True when
    a frame went out. Nothing is sent while the ring is disarmed (the backend's safe path
    sends DISARM and a zero setpoint; the board's watchdog covers the rest). The ARM the
    backend's arm asked for goes out just before the first setpoint, so the board's
    watchdog starts with the stream, not with the host's set-up before its loop runs."""
    w = dev.words
    tick = -1
    cur = w[DIO_CURSOR:DIO_CURSOR + 2]
    vals = dev.codes
    while True:  # only the freshest sample is worth sending
        r = ring_read(pring, cur, vals)
        if r < 0:
            break
        tick = r
    if tick < 0 or pring[H_ARMED] == 0:
        return False
    now = monotonic_ns()
    if w[DIO_ARM_PENDING] != 0:
        cseq = (w[DIO_CMD_SEQ] + 1) & 0xF
        w[DIO_CMD_SEQ] = cseq
        if not _can_send(dev, ID_COMMAND, 2, CF.command_word(cseq, CMD_ARM), now):
            return False
        w[DIO_ARM_PENDING] = 0
    for i in range(N_RAW):
        dev.volts[i] = f64_of_bits(vals[i])
    encode_setpoint(dev.volts, dev.raw)
    seq = (w[DIO_SEQ] + 1) & 0xF
    w[DIO_SEQ] = seq
    if not _can_send(dev, ID_SETPOINT, 8, CF.setpoint_word(seq, dev.raw), now):
        return False
    if w[DIO_LAST_SEND_NS] > 0:
        w[DIO_MAX_GAP_NS] = max(w[DIO_MAX_GAP_NS], now - w[DIO_LAST_SEND_NS])
    w[DIO_LAST_SEND_NS] = now
    w[DIO_WRITES] += 1
    return True


@njit(cache=True, nogil=True)
def device_wait(dev: DeviceIO, ring: np.ndarray) -> bool:
    """Wait for the card's next sample clock (PACE_DEVICE); True when the card says the
    loop was late for it. A failed wait raises ``ERR_DEVICE`` and returns True."""
    w = dev.words
    w[DIO_WAITS] += 1
    dev.out[1] = 0
    r = ccall_daqmx_wait_next_sample_clock(w[DIO_FN_WAIT], w[DIO_HANDLE],
                                           w[DIO_TIMEOUT_NS] * 1e-9, dev.out.ctypes.data + 4)
    if r < 0:
        _failed(dev, ring, r)
        return True
    late = dev.out[1] != 0
    if late:
        w[DIO_LATE] += 1
    return late


def device_counters(dev: DeviceIO) -> dict[str, int]:
    """The device stage's counters for the flight summary."""
    w = dev.words
    return {"writes": int(w[DIO_WRITES]), "errors": int(w[DIO_ERRORS]),
            "last_error": int(w[DIO_LAST_ERROR]), "warnings": int(w[DIO_WARNINGS]),
            "late": int(w[DIO_LATE]), "waits": int(w[DIO_WAITS]),
            "max_gap_ms": int(w[DIO_MAX_GAP_NS]) / 1e6}


@njit(cache=True, nogil=True)
def measure_write_cost(dev: DeviceIO, ring: np.ndarray, out_ns: np.ndarray) -> None:
    """Time ``out_ns.shape[0]`` back-to-back device writes (the pre-flight check, with
    the ring disarmed: the card is written its safe codes)."""
    for i in range(out_ns.shape[0]):
        t0 = monotonic_ns()
        device_output(dev, ring)
        out_ns[i] = monotonic_ns() - t0

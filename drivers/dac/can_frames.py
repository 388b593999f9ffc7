"""The amplifier-board protocol in compiled code, and the frame FIFO of a simulated bus.

Why: the SETPOINT stream must not wait for the interpreter. A board's watchdog is 5 ms
(``can.watchdog_s``); a Python thread on a busy 2-CPU host can go unrun for longer (a
full garbage collection, ``mlockall``, the GIL held elsewhere), and the board then zeroes
the drive mid-flight though the loop itself kept time. So the loop sends its setpoints
itself, from the device stage (:mod:`drivers.dac.device_io`, ``IO_CAN``), with the codec
here, and the simulated board takes them in its compiled clock thread. The Python codec
(:mod:`drivers.dac.can_protocol`, proven against cantools on the DBC) stays the reference:
``tests/drivers/test_can_frames.py`` proves these functions byte-identical to it.

A frame's payload is carried as one ``int64`` word, byte ``i`` in bits ``8i .. 8i+7``
(little endian, as the DBC's Intel signals).

The frame FIFO (``int64``) is what a simulated CAN bus carries between one sender and one
receiver without Python (a receiver of two senders merges two FIFOs by arrival, as one
bus orders their frames): a single-producer single-consumer ring of ``(arrival_ns, can_id,
dlc, payload)`` slots; a full FIFO refuses the frame (as a controller's full transmit
queue does, ``ENOBUFS``) and counts it. The writer fills the slot and then advances
``FF_W``; the reader copies the slot and then advances ``FF_R`` (fenced, as the DAC ring).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac import can_protocol as P
from drivers.dac.ring import acquire_fence, release_fence
from hil.core.fields import Layout

__all__ = ["fifo_new", "fifo_push", "fifo_pop", "fifo_pending", "fifo_head_arrival",
           "frame_crc_word", "frame_ok_word", "setpoint_word", "setpoint_raw", "command_word",
           "status_word", "socketcan_frame", "word_bytes", "bytes_word"]

_CRC = np.array(P._CRC_T, dtype=np.int64)  # CRC-8/SAE-J1850 table (can_protocol's)
_BITS = np.array(P.SETPOINT_BITS, dtype=np.int64)
_START = np.array(P.SETPOINT_START, dtype=np.int64)
_SIGNED = np.array(P.SETPOINT_SIGNED, dtype=np.int64)


# ---- payload words ----------------------------------------------------------------------
@njit(cache=True, nogil=True)
def frame_crc_word(can_id: int, word: int, dlc: int) -> int:
    """``can_protocol.frame_crc`` of the payload ``word``: over the data ID and bytes 1..dlc-1."""
    c = 0xFF
    c = _CRC[c ^ (can_id & 0xFF)]
    c = _CRC[c ^ ((can_id >> 8) & 0xFF)]
    for i in range(1, dlc):
        c = _CRC[c ^ ((word >> (8 * i)) & 0xFF)]
    return c ^ 0xFF


@njit(cache=True, nogil=True)
def _seal(can_id: int, word: int, dlc: int) -> int:
    if dlc < 8:
        word &= (np.int64(1) << (8 * dlc)) - 1
    return (word & ~np.int64(0xFF)) | frame_crc_word(can_id, word, dlc)


@njit(cache=True, nogil=True)
def frame_ok_word(can_id: int, word: int, dlc: int) -> bool:
    """True when byte 0 of the payload is the frame's CRC (``can_protocol.check_frame``)."""
    return dlc >= 1 and (word & 0xFF) == frame_crc_word(can_id, word, dlc)


@njit(cache=True, nogil=True)
def setpoint_word(seq: int, raw: np.ndarray) -> int:
    """``can_protocol.pack_setpoint`` as a payload word (CRC in byte 0)."""
    w = np.int64((seq & 0xF) << 8)
    for i in range(P.N_RAW):
        w |= (np.int64(raw[i]) & ((np.int64(1) << _BITS[i]) - 1)) << _START[i]
    return _seal(P.ID_SETPOINT, w, 8)


@njit(cache=True, nogil=True)
def setpoint_raw(word: int, raw: np.ndarray) -> int:
    """The five raw field codes of a SETPOINT payload into ``raw``; returns its SEQ."""
    for i in range(P.N_RAW):
        b = _BITS[i]
        v = (word >> _START[i]) & ((np.int64(1) << b) - 1)
        if _SIGNED[i] != 0 and v >= (np.int64(1) << (b - 1)):
            v -= np.int64(1) << b
        raw[i] = v
    return (word >> 8) & 0xF


@njit(cache=True, nogil=True)
def command_word(seq: int, cmd: int) -> int:
    """``can_protocol.pack_command`` as a payload word (2 bytes)."""
    return _seal(P.ID_COMMAND, ((seq & 0xF) << 8) | ((cmd & 0xF) << 12), 2)


@njit(cache=True, nogil=True)
def status_word(seq: int, state: int, bias_raw: int, faults: int, rx_ok: int,
                rx_reject: int) -> int:
    """``can_protocol.pack_status`` as a payload word (counters wrap at 16 bits)."""
    w = (((seq & 0xF) << 8) | ((state & 0xF) << 12) | ((bias_raw & 0xFF) << 16)
         | ((faults & 0xFF) << 24) | ((rx_ok & 0xFFFF) << 32)
         | ((np.int64(rx_reject) & 0xFFFF) << 48))
    return _seal(P.ID_STATUS, w, 8)


def word_bytes(word: int, dlc: int) -> bytes:
    """The payload bytes of a word (Python side: tests, the host's receive path)."""
    return (int(word) & ((1 << 64) - 1)).to_bytes(8, "little")[:dlc]


def bytes_word(data: bytes | bytearray) -> int:
    """The payload word of up to 8 bytes, as a signed int64 value."""
    w = int.from_bytes(bytes(data).ljust(8, b"\0"), "little")
    return w - (1 << 64) if w >= 1 << 63 else w


# ---- Linux SocketCAN: struct can_frame (linux/can.h) ---------------------------------------
CAN_FRAME_SIZE = 16  # canid_t can_id; __u8 len, __pad, __res0, len8_dlc; __u8 data[8]


@njit(cache=True, nogil=True)
def socketcan_frame(can_id: int, dlc: int, word: int, out: np.ndarray) -> None:
    """A classic 11-bit data frame into ``out`` (uint8[16]), byte for byte what python-can's
    ``build_can_frame`` packs for the same message (the frame its ``send`` writes)."""
    for i in range(4):
        out[i] = (can_id >> (8 * i)) & 0xFF
    out[4] = dlc
    out[5] = 0
    out[6] = 0
    out[7] = dlc  # len8_dlc: python-can puts the DLC here; the kernel reads it only past 8
    for i in range(8):
        out[8 + i] = (word >> (8 * i)) & 0xFF if i < dlc else 0


# ---- the frame FIFO of a simulated bus -----------------------------------------------------
FIFO_HEADER = Layout("FF_", (
    ("w", 1, "frames written (the producer's index)"),
    ("r", 1, "frames read (the consumer's index)"),
    ("cap", 1, "slots"),
    ("refused", 1, "frames refused because the FIFO was full"),
), size=8)
FF_W = FIFO_HEADER.W
FF_R = FIFO_HEADER.R
FF_CAP = FIFO_HEADER.CAP
FF_REFUSED = FIFO_HEADER.REFUSED
FF_HDR = FIFO_HEADER.size

FIFO_SLOT = Layout("FQ_", (
    ("arrival", 1, "CLOCK_MONOTONIC ns the frame was put on the bus"),
    ("id", 1),
    ("dlc", 1),
    ("word", 1, "the payload"),
))
FQ_ARRIVAL = FIFO_SLOT.ARRIVAL
FQ_ID = FIFO_SLOT.ID
FQ_DLC = FIFO_SLOT.DLC
FQ_WORD = FIFO_SLOT.WORD
FQ_N = FIFO_SLOT.size

FIFO_SLOTS = 64  # 64 ms of setpoints at 1 kHz: longer than any watchdog lets a board wait
MAX_FIFO_SLOTS = 4096


def fifo_new(n_slots: int = FIFO_SLOTS) -> np.ndarray:
    """An empty FIFO of ``n_slots`` frames (checked: an int in 1..MAX_FIFO_SLOTS)."""
    if isinstance(n_slots, bool) or not isinstance(n_slots, (int, np.integer)):
        raise TypeError(f"a frame FIFO's slots must be an int, got {n_slots!r}")
    n = int(n_slots)
    if not 1 <= n <= MAX_FIFO_SLOTS:
        raise ValueError(f"a frame FIFO has 1..{MAX_FIFO_SLOTS} slots, got {n_slots!r}")
    f = np.zeros(FF_HDR + n * FQ_N, np.int64)
    f[FF_CAP] = n
    return f


@njit(cache=True, nogil=True)
def fifo_push(f: np.ndarray, arrival_ns: int, can_id: int, dlc: int, word: int) -> bool:
    """Put one frame on the bus; False (and counted) when the receiver's FIFO is full."""
    w = f[FF_W]
    if w - f[FF_R] >= f[FF_CAP]:
        f[FF_REFUSED] += 1
        return False
    base = FF_HDR + (w % f[FF_CAP]) * FQ_N
    f[base + FQ_ARRIVAL] = arrival_ns
    f[base + FQ_ID] = can_id
    f[base + FQ_DLC] = dlc
    f[base + FQ_WORD] = word
    release_fence()
    f[FF_W] = w + 1
    return True


@njit(cache=True, nogil=True)
def fifo_pending(f: np.ndarray) -> int:
    """Frames waiting to be read."""
    return f[FF_W] - f[FF_R]


NONE_PENDING = np.iinfo(np.int64).max


@njit(cache=True, nogil=True)
def fifo_head_arrival(f: np.ndarray) -> int:
    """When the oldest unread frame arrived (``NONE_PENDING``: none): how a receiver with
    two FIFOs takes their frames in the order they were put on the bus."""
    r = f[FF_R]
    if f[FF_W] - r <= 0:
        return NONE_PENDING
    acquire_fence()
    return f[FF_HDR + (r % f[FF_CAP]) * FQ_N + FQ_ARRIVAL]


@njit(cache=True, nogil=True)
def fifo_pop(f: np.ndarray, by_ns: float, out: np.ndarray) -> bool:
    """The oldest frame that arrived by ``by_ns`` into ``out`` (int64[FQ_N]); False: none."""
    r = f[FF_R]
    if f[FF_W] - r <= 0:
        return False
    acquire_fence()
    base = FF_HDR + (r % f[FF_CAP]) * FQ_N
    if f[base + FQ_ARRIVAL] > by_ns:
        return False
    for i in range(FQ_N):
        out[i] = f[base + i]
    release_fence()
    f[FF_R] = r + 1
    return True

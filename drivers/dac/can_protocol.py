"""The amplifier-board CAN protocol (``configs/amp_board.dbc``): IDs, fields, CRC, codec.

Why waveform parameters and not samples
---------------------------------------
A classic CAN 2.0A data frame with 8 data bytes is 1 (SOF) + 11 (ID) + 1 (RTR) + 1 (IDE)
+ 1 (r0) + 4 (DLC) + 64 (data) + 15 (CRC) + 1 + 2 (ACK) + 7 (EOF) + 3 (intermission)
= 111 bits; the 98 bits from SOF to the end of the CRC are bit-stuffed, at worst one
stuff bit per 4 after the first: +24 -> 135 bits. At 1 Mbit/s that is 9,009 frames/s
with no stuffing, ~8,800 with typical stuffing, and 7,407 guaranteed (worst case).
Per-sample drive at 10 kHz needs 3 channels x 16 bit = 6 bytes per sample: one frame
per sample is 10,000 frames/s (135 % of the worst-case capacity, before any sequence
counter, checksum, heartbeat or arbitration headroom), and two samples do not fit in
8 bytes. So the bus carries what the waveform is made of -- (V_amp, u_roll, u_pitch,
u_yaw, bias target) -- one 8-byte SETPOINT frame at 1 kHz (1,000 x 135 bit = 13.5 %
worst-case load; heartbeats add 0.14 %), and the board synthesises the 10 kHz
waveform (docs/drive_signals.md) itself. The parameters change on the controller's time
scale (ms), not the sample's, so nothing is lost; a lost frame costs one 1 ms update,
not 1 ms of drive. CAN FD (64-byte payload, e.g. 5 Mbit/s data phase) could carry
10 samples per frame at 1 kHz, but needs FD on both ends, adds 1 ms of batching
latency anyway, and turns every lost frame into a 1 ms hole in the waveform.

Frames (11-bit IDs; lower ID wins arbitration; Intel byte order)
----------------------------------------------------------------
=========  ======  ===  =========  =======================================================
name       ID      DLC  direction  fields (bit start|length)
=========  ======  ===  =========  =======================================================
FAULT      0x081   8    board      CRC 0|8, SEQ 8|4, STATE 12|4, CODE 16|8, DETAIL 24|8,
                                   COUNT 32|16, TICK 48|16
COMMAND    0x101   2    host       CRC 0|8, SEQ 8|4, CMD 12|4 (1 ARM, 2 DISARM, 3 CLEAR)
SETPOINT   0x201   8    host       CRC 0|8, SEQ 8|4, V_AMP 12|13 u (0.02 V),
                                   U_ROLL 25|11 s (3e-4), U_PITCH 36|11 s (0.02 V),
                                   U_YAW 47|9 s (4e-4), BIAS 56|8 u (1.25 V)
STATUS     0x701   8    board      CRC 0|8, SEQ 8|4, STATE 12|4, BIAS 16|8 (1.25 V),
                                   FAULTS 24|8, RX_OK 32|16, RX_REJECT 48|16
=========  ======  ===  =========  =======================================================

Resolution at the default drive (hover V_amp = 70 V): thrust 0.06 % per V_amp LSB,
roll 1.5e-9 N m, pitch 2e-9 N m, yaw 1.5e-9 N m per LSB (0.15-0.5 % of authority);
ranges cover the drive's clamps (u_roll 0.3, u_pitch 20 V, u_yaw 0.1, V_amp <= 163 V,
bias <= 318 V).

Checksum: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected; check
value 0x4B for b"123456789", as AUTOSAR E2E profile 1) in byte 0, over the data ID
``[id & 0xFF, id >> 8]`` followed by ``data[1:DLC]``: a frame that arrives under the
wrong ID fails its CRC too. Sequence: 4-bit counter per message and direction.

This module is the hot-path codec (integer packing with ``int.from_bytes``), proven
byte-identical to cantools on the DBC by ``tests/test_can_protocol.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from drivers.dac.ring import H_DRIVER_ERROR, driver_failed  # noqa: F401  (driver_failed: re-export)
from hil.core.fields import Layout

DBC_PATH = Path(__file__).resolve().parents[2] / "configs" / "amp_board.dbc"

ID_FAULT = 0x081
ID_COMMAND = 0x101
ID_SETPOINT = 0x201
ID_STATUS = 0x701

DLC = {ID_FAULT: 8, ID_COMMAND: 2, ID_SETPOINT: 8, ID_STATUS: 8}

# COMMAND.CMD
CMD_NOP = 0
CMD_ARM = 1
CMD_DISARM = 2
CMD_CLEAR_FAULT = 3

# STATUS.STATE / FAULT.STATE
ST_INIT = 0
ST_DISARMED = 1
ST_ARMED = 2
ST_FAULT = 3
STATE_NAMES = ("init", "disarmed", "armed", "fault")

# FAULT.CODE (STATUS.FAULTS bit = code - 1)
BF_WATCHDOG = 1
BF_CHECKSUM = 2
BF_SEQUENCE = 3
BF_RANGE = 4
BF_LENGTH = 5
BF_COMMAND = 6
FAULT_NAMES = {BF_WATCHDOG: "watchdog", BF_CHECKSUM: "checksum", BF_SEQUENCE: "sequence",
               BF_RANGE: "range", BF_LENGTH: "length", BF_COMMAND: "command"}

# SETPOINT field scales and widths (raw = round(value / scale)); index order = RAW_*
SETPOINT_FIELDS = Layout("RAW_", (
    ("vamp", 1),
    ("ur", 1),
    ("up", 1),
    ("uy", 1),
    ("bias", 1),
))
RAW_VAMP = SETPOINT_FIELDS.VAMP
RAW_UR = SETPOINT_FIELDS.UR
RAW_UP = SETPOINT_FIELDS.UP
RAW_UY = SETPOINT_FIELDS.UY
RAW_BIAS = SETPOINT_FIELDS.BIAS
N_RAW = SETPOINT_FIELDS.size
SETPOINT_SCALE = (0.02, 0.0003, 0.02, 0.0004, 1.25)
SETPOINT_BITS = (13, 11, 11, 9, 8)
SETPOINT_SIGNED = (False, True, True, True, False)
SETPOINT_START = (12, 25, 36, 47, 56)


def raw_limits(i: int) -> tuple[int, int]:
    """Encodable raw range of SETPOINT field ``i``."""
    b = SETPOINT_BITS[i]
    if SETPOINT_SIGNED[i]:
        return -(1 << (b - 1)), (1 << (b - 1)) - 1
    return 0, (1 << b) - 1


def quantize(i: int, value: float) -> int:
    """Raw code of ``value`` for field ``i``: round half up, saturated to the field.

    Round-half-up is monotone, so a value inside a limit never encodes beyond
    ``quantize(limit)``; the board checks ranges against exactly that raw limit.
    """
    lo, hi = raw_limits(i)
    r = math.floor(value / SETPOINT_SCALE[i] + 0.5)
    return min(max(r, lo), hi)


# ---- CRC-8/SAE-J1850 ------------------------------------------------------------------
def _crc_table() -> tuple[int, ...]:
    t = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t.append(c)
    return tuple(t)


_CRC_T = _crc_table()


def crc8(data: bytes, init: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of ``data`` (check: ``crc8(b"123456789") == 0x4B``)."""
    c = init
    t = _CRC_T
    for b in data:
        c = t[c ^ b]
    return c ^ 0xFF


def frame_crc(can_id: int, data: bytes | bytearray) -> int:
    """The CRC byte of a frame: over the data ID (2 bytes, little endian) and data[1:]."""
    c = 0xFF
    t = _CRC_T
    c = t[c ^ (can_id & 0xFF)]
    c = t[c ^ ((can_id >> 8) & 0xFF)]
    for b in memoryview(data)[1:]:
        c = t[c ^ b]
    return c ^ 0xFF


def _seal(can_id: int, word: int, dlc: int) -> bytes:
    body = bytearray(word.to_bytes(8, "little")[:dlc])
    body[0] = frame_crc(can_id, body)
    return bytes(body)


def check_frame(can_id: int, data: bytes | bytearray) -> bool:
    """True when ``data[0]`` is the CRC of the frame."""
    return len(data) >= 1 and data[0] == frame_crc(can_id, data)


def _field(word: int, start: int, bits: int, signed: bool) -> int:
    v = (word >> start) & ((1 << bits) - 1)
    if signed and v >= 1 << (bits - 1):
        v -= 1 << bits
    return v


# ---- SETPOINT ------------------------------------------------------------------------
def pack_setpoint(seq: int, raw) -> bytes:
    """SETPOINT payload from the 4-bit ``seq`` and the five raw field codes (RAW_* order)."""
    w = (seq & 0xF) << 8
    for i in range(N_RAW):
        w |= (int(raw[i]) & ((1 << SETPOINT_BITS[i]) - 1)) << SETPOINT_START[i]
    return _seal(ID_SETPOINT, w, 8)


def unpack_setpoint(data: bytes | bytearray) -> tuple[int, int, tuple[int, ...]]:
    """(crc, seq, raw codes) of a SETPOINT payload (no validation)."""
    w = int.from_bytes(data, "little")
    raw = tuple(_field(w, SETPOINT_START[i], SETPOINT_BITS[i], SETPOINT_SIGNED[i])
                for i in range(N_RAW))
    return w & 0xFF, (w >> 8) & 0xF, raw


def setpoint_values(raw) -> tuple[float, ...]:
    """Physical (V_amp, u_roll, u_pitch, u_yaw, bias) of raw codes."""
    return tuple(raw[i] * SETPOINT_SCALE[i] for i in range(N_RAW))


# ---- COMMAND -------------------------------------------------------------------------
def pack_command(seq: int, cmd: int) -> bytes:
    """COMMAND payload."""
    return _seal(ID_COMMAND, ((seq & 0xF) << 8) | ((cmd & 0xF) << 12), 2)


def unpack_command(data: bytes | bytearray) -> tuple[int, int, int]:
    """(crc, seq, cmd)."""
    return data[0], data[1] & 0xF, data[1] >> 4


# ---- STATUS --------------------------------------------------------------------------
@dataclass(frozen=True)
class Status:
    """A decoded STATUS frame."""

    seq: int
    state: int
    bias_raw: int
    faults: int
    rx_ok: int
    rx_reject: int

    @property
    def bias_V(self) -> float:
        return self.bias_raw * SETPOINT_SCALE[RAW_BIAS]


def pack_status(seq: int, state: int, bias_raw: int, faults: int, rx_ok: int,
                rx_reject: int) -> bytes:
    """STATUS payload (counters wrap at 16 bits)."""
    w = ((seq & 0xF) << 8 | (state & 0xF) << 12 | (bias_raw & 0xFF) << 16
         | (faults & 0xFF) << 24 | (rx_ok & 0xFFFF) << 32 | (rx_reject & 0xFFFF) << 48)
    return _seal(ID_STATUS, w, 8)


def unpack_status(data: bytes | bytearray) -> Status:
    """Decode a STATUS payload (no validation)."""
    w = int.from_bytes(data, "little")
    return Status((w >> 8) & 0xF, (w >> 12) & 0xF, (w >> 16) & 0xFF, (w >> 24) & 0xFF,
                  (w >> 32) & 0xFFFF, (w >> 48) & 0xFFFF)


# ---- FAULT ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Fault:
    """A decoded FAULT frame."""

    seq: int
    state: int
    code: int
    detail: int
    count: int
    tick: int

    @property
    def name(self) -> str:
        return FAULT_NAMES.get(self.code, f"code-{self.code}")


def pack_fault(seq: int, state: int, code: int, detail: int, count: int, tick: int) -> bytes:
    """FAULT payload."""
    w = ((seq & 0xF) << 8 | (state & 0xF) << 12 | (code & 0xFF) << 16 | (detail & 0xFF) << 24
         | (count & 0xFFFF) << 32 | (tick & 0xFFFF) << 48)
    return _seal(ID_FAULT, w, 8)


def unpack_fault(data: bytes | bytearray) -> Fault:
    """Decode a FAULT payload (no validation)."""
    w = int.from_bytes(data, "little")
    return Fault((w >> 8) & 0xF, (w >> 12) & 0xF, (w >> 16) & 0xFF, (w >> 24) & 0xFF,
                 (w >> 32) & 0xFFFF, (w >> 48) & 0xFFFF)


def seq_delta(seq: int, last: int) -> int:
    """Forward distance from ``last`` to ``seq`` modulo 16 (0 = repeat)."""
    return (seq - last) & 0xF


def load_dbc():
    """The protocol as a cantools database (tests and tools; not the hot path)."""
    import cantools  # only tools need it

    return cantools.database.load_file(str(DBC_PATH))


def bus_load(rate_hz: float, bitrate: float, frame_bits: int = 135) -> float:
    """Fraction of a ``bitrate`` bus ``rate_hz`` frames of ``frame_bits`` bits take (worst
    case 135)."""
    return rate_hz * frame_bits / bitrate


# ---- the error word ----------------------------------------------------------------------
# The backend's error bits go into the rings' driver-health word (drivers.dac.ring
# H_DRIVER_ERROR, read by the tick for any backend); these are what they mean for CAN.
H_ERROR = H_DRIVER_ERROR
ERR_BUS_OFF = 1 << 0  # controller reported bus-off
ERR_TX = 1 << 1  # transmit failed (buffer full / no buffer space) tx_error_limit times
ERR_BUS = 1 << 2  # bus error frames, failed receive, bus state ERROR
ERR_BOARD_FAULT = 1 << 3  # the board reports FAULT (watchdog) or disarmed itself
ERR_BOARD_LOST = 1 << 4  # no STATUS heartbeat within heartbeat_timeout_s while armed
ERR_HOOK = 1 << 5  # a lifecycle hook raised (configure/arm), see last_error
ERR_NAMES = {ERR_BUS_OFF: "bus-off", ERR_TX: "tx-failed", ERR_BUS: "bus-error",
             ERR_BOARD_FAULT: "board-fault", ERR_BOARD_LOST: "board-lost", ERR_HOOK: "hook"}


def error_names(word: int) -> list[str]:
    """Names of the ERR_* bits set in ``word``."""
    return [n for b, n in ERR_NAMES.items() if word & b]


_SC0, _SC1, _SC2, _SC3, _SC4 = SETPOINT_SCALE
_LO0, _LO1, _LO2, _LO3, _LO4 = (raw_limits(i)[0] for i in range(N_RAW))
_HI0, _HI1, _HI2, _HI3, _HI4 = (raw_limits(i)[1] for i in range(N_RAW))


@njit(cache=True, inline="always")
def _q(x: float, sc: float, lo: int, hi: int) -> int:
    """``quantize`` for compiled code (non-finite -> 0)."""
    if not np.isfinite(x):
        return 0
    r = np.floor(x / sc + 0.5)
    if r < lo:
        return lo
    if r > hi:
        return hi
    return np.int64(r)


@njit(cache=True)
def encode_setpoint(values: np.ndarray, raw: np.ndarray) -> None:
    """Raw SETPOINT codes (RAW_* order) of the waveform parameters ``values``.

    ``values`` are the five parameters as the tick published them into the driver's
    parameter ring (``drivers.dac.waveform.publish_params``: V_amp, u_roll, u_pitch,
    u_yaw, bias); like :func:`quantize`, but a non-finite value encodes as 0.
    """
    raw[RAW_VAMP] = _q(values[0], _SC0, _LO0, _HI0)
    raw[RAW_UR] = _q(values[1], _SC1, _LO1, _HI1)
    raw[RAW_UP] = _q(values[2], _SC2, _LO2, _HI2)
    raw[RAW_UY] = _q(values[3], _SC3, _LO3, _HI3)
    raw[RAW_BIAS] = _q(values[4], _SC4, _LO4, _HI4)

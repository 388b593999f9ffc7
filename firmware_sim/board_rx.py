"""The simulated board's compiled receive and heartbeat path: frames off the bus FIFO.

Why: a real board's firmware takes each frame as its CAN controller receives it and
sends its heartbeat on its own clock; it never waits for the host's interpreter. The
simulated board's Python side (``firmware_sim.can_board``) does the same work for frames
on a python-can bus, but a Python thread can go unrun for longer than the 5 ms watchdog.
So in real time the host's loop puts its frames on a frame FIFO
(:mod:`drivers.dac.can_frames`) and the board's compiled clock thread takes them here,
validated exactly as ``CanBoard._on_setpoint`` / ``_on_command`` validate them (the same
receive state, ``RX_*``, serves both paths), and sends its STATUS heartbeat back on a
second FIFO. What needs Python (FAULT frames, the state's name) the Python side does
from the counters here, when it next runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import ring
from firmware_sim.board_core import (
    B_ARMED,
    B_BIAS,
    B_K,
    B_TRIPPED,
    BP_INTERP,
    MB_AIR,
    board_airborne,
    board_apply,
    board_arm,
)
from hil.core.fields import Layout

# ---- the board's receive state (int64), shared by its Python and compiled paths -------
BOARD_RX = Layout("RX_", (
    ("sp_last", 1, "SEQ of the last accepted SETPOINT (-1: none since ARM)"),
    ("sp_cand", 1, "SEQ a resynchronisation waits to see followed (-1: none)"),
    ("cmd_last", 1, "SEQ of the last COMMAND (-1: none)"),
    ("max_seq_gap", 1),
    ("raw_max", 5, "raw-domain range limits (can_protocol.quantize of the drive's clamps)"),
    ("ok", 1, "compiled path: valid setpoints applied"),
    ("lost", 1, "compiled path: setpoints skipped (sequence gaps accepted)"),
    ("ignored", 1, "compiled path: valid setpoints while not armed, foreign IDs"),
    ("rej", 8, "compiled path: rejects by fault code (can_protocol.BF_*)"),
    ("rej_detail", 8, "compiled path: the last reject's detail by fault code"),
    ("arms", 1, "compiled path: ARMs performed"),
    ("disarms", 1, "compiled path: DISARMs performed"),
    ("clears", 1, "compiled path: CLEAR_FAULTs performed"),
    ("state", 1, "the board's state (can_protocol.ST_*), kept by the Python side"),
    ("faults", 1, "latched fault bits, kept by the Python side"),
    ("py_ok", 1, "Python path: valid setpoints applied"),
    ("py_rej", 1, "Python path: frames rejected"),
    ("hb_ticks", 1, "heartbeat period in samples"),
    ("hb_next", 1, "the sample the next heartbeat is due at"),
    ("hb_seq", 1, "STATUS sequence (shared with the Python side's STATUS frames)"),
    ("hb_on", 1, "1: the compiled clock sends the heartbeats"),
), size=64)
RX_SP_LAST = BOARD_RX.SP_LAST
RX_SP_CAND = BOARD_RX.SP_CAND
RX_CMD_LAST = BOARD_RX.CMD_LAST
RX_MAX_SEQ_GAP = BOARD_RX.MAX_SEQ_GAP
RX_RAW_MAX = BOARD_RX.RAW_MAX
RX_OK = BOARD_RX.OK
RX_LOST = BOARD_RX.LOST
RX_IGNORED = BOARD_RX.IGNORED
RX_REJ = BOARD_RX.REJ
RX_REJ_DETAIL = BOARD_RX.REJ_DETAIL
RX_ARMS = BOARD_RX.ARMS
RX_DISARMS = BOARD_RX.DISARMS
RX_CLEARS = BOARD_RX.CLEARS
RX_STATE = BOARD_RX.STATE
RX_FAULTS = BOARD_RX.FAULTS
RX_PY_OK = BOARD_RX.PY_OK
RX_PY_REJ = BOARD_RX.PY_REJ
RX_HB_TICKS = BOARD_RX.HB_TICKS
RX_HB_NEXT = BOARD_RX.HB_NEXT
RX_HB_SEQ = BOARD_RX.HB_SEQ
RX_HB_ON = BOARD_RX.HB_ON
RX_N = BOARD_RX.size

_SCALE = np.array(P.SETPOINT_SCALE)


def rx_new(raw_max: tuple[int, ...], max_seq_gap: int, hb_ticks: int) -> np.ndarray:
    """A board's receive state: nothing received yet, its range and sequence rules set."""
    rx = np.zeros(RX_N, np.int64)
    rx[RX_SP_LAST] = rx[RX_SP_CAND] = rx[RX_CMD_LAST] = -1
    rx[RX_MAX_SEQ_GAP] = int(max_seq_gap)
    rx[RX_RAW_MAX:RX_RAW_MAX + 5] = [int(x) for x in raw_max]
    rx[RX_STATE] = P.ST_DISARMED
    rx[RX_HB_TICKS] = max(1, int(hb_ticks))
    return rx


@njit(cache=True, nogil=True)
def _reject(rx: np.ndarray, code: int, detail: int) -> None:
    rx[RX_REJ + code] += 1
    rx[RX_REJ_DETAIL + code] = detail


@njit(cache=True, nogil=True)
def board_rx_setpoint(bp: np.ndarray, bs: np.ndarray, rx: np.ndarray, dlc: int, word: int,
                      raw: np.ndarray, vals: np.ndarray) -> bool:
    """One SETPOINT frame: DLC, CRC, armed, sequence, range, then applied. True: applied."""
    if dlc != 8:
        _reject(rx, P.BF_LENGTH, 0)
        return False
    if not CF.frame_ok_word(P.ID_SETPOINT, word, dlc):
        _reject(rx, P.BF_CHECKSUM, 0)
        return False
    if bs[B_ARMED] == 0.0:
        rx[RX_IGNORED] += 1
        return False
    seq = CF.setpoint_raw(word, raw)
    last = rx[RX_SP_LAST]
    if last >= 0:
        d = (seq - last) & 0xF
        if 1 <= d <= rx[RX_MAX_SEQ_GAP]:
            rx[RX_LOST] += d - 1
        elif not (rx[RX_SP_CAND] >= 0 and ((seq - rx[RX_SP_CAND]) & 0xF) == 1):
            rx[RX_SP_CAND] = seq
            _reject(rx, P.BF_SEQUENCE, seq)
            return False
    rx[RX_SP_LAST] = seq
    rx[RX_SP_CAND] = -1
    mx = RX_RAW_MAX
    if (raw[P.RAW_VAMP] > rx[mx] or abs(raw[P.RAW_UR]) > rx[mx + 1]
            or abs(raw[P.RAW_UP]) > rx[mx + 2] or abs(raw[P.RAW_UY]) > rx[mx + 3]
            or raw[P.RAW_BIAS] > rx[mx + 4]):
        _reject(rx, P.BF_RANGE, seq)
        return False
    for i in range(5):
        vals[i] = raw[i] * _SCALE[i]
    board_apply(bs, vals, np.int64(bp[BP_INTERP]))
    rx[RX_OK] += 1
    return True


@njit(cache=True, nogil=True)
def board_rx_command(bp: np.ndarray, bs: np.ndarray, rx: np.ndarray, mb: np.ndarray,
                     out: np.ndarray, dlc: int, word: int) -> None:
    """One COMMAND frame, as ``CanBoard._on_command``: ARM (refused while a fault is
    latched; airborne when the simulation asked), DISARM, CLEAR_FAULT, NOP."""
    if dlc != 2:
        _reject(rx, P.BF_LENGTH, 0)
        return
    if not CF.frame_ok_word(P.ID_COMMAND, word, dlc):
        _reject(rx, P.BF_CHECKSUM, 0)
        return
    seq = (word >> 8) & 0xF
    cmd = (word >> 12) & 0xF
    if rx[RX_CMD_LAST] >= 0 and seq == rx[RX_CMD_LAST]:
        _reject(rx, P.BF_SEQUENCE, seq)
        return
    rx[RX_CMD_LAST] = seq
    if cmd == P.CMD_ARM:
        if bs[B_TRIPPED] != 0.0:
            _reject(rx, P.BF_COMMAND, cmd)
        elif bs[B_ARMED] == 0.0:
            board_arm(bs, out)
            rx[RX_SP_LAST] = -1
            rx[RX_SP_CAND] = -1
            if mb[MB_AIR] != 0.0:
                board_airborne(bp, bs, mb)
            rx[RX_ARMS] += 1
    elif cmd == P.CMD_DISARM:
        if bs[B_ARMED] != 0.0:
            bs[B_ARMED] = 0.0
            ring.write_safe(out, np.int64(bs[B_K]))
            rx[RX_DISARMS] += 1
    elif cmd == P.CMD_CLEAR_FAULT:
        if bs[B_TRIPPED] != 0.0:
            bs[B_TRIPPED] = 0.0
        rx[RX_CLEARS] += 1
    elif cmd != P.CMD_NOP:
        _reject(rx, P.BF_COMMAND, cmd)


@njit(cache=True, nogil=True)
def board_take_frames(bp: np.ndarray, bs: np.ndarray, rx: np.ndarray, mb: np.ndarray,
                      out: np.ndarray, loop_fifo: np.ndarray, host_fifo: np.ndarray,
                      by_ns: float, slot: np.ndarray, raw: np.ndarray,
                      vals: np.ndarray) -> int:
    """Every frame that arrived by ``by_ns`` on the host's two FIFOs (its loop's, its
    Python side's), in the order they were sent; returns how many."""
    n = 0
    while True:
        a = CF.fifo_head_arrival(loop_fifo)
        b = CF.fifo_head_arrival(host_fifo)
        f = loop_fifo if a <= b else host_fifo
        if min(a, b) > by_ns or not CF.fifo_pop(f, by_ns, slot):
            return n
        n += 1
        cid = slot[CF.FQ_ID]
        if cid == P.ID_SETPOINT:
            board_rx_setpoint(bp, bs, rx, slot[CF.FQ_DLC], slot[CF.FQ_WORD], raw, vals)
        elif cid == P.ID_COMMAND:
            board_rx_command(bp, bs, rx, mb, out, slot[CF.FQ_DLC], slot[CF.FQ_WORD])
        else:
            rx[RX_IGNORED] += 1


@njit(cache=True, nogil=True)
def board_heartbeat(bs: np.ndarray, rx: np.ndarray, up: np.ndarray, now_ns: int) -> bool:
    """The STATUS frame due at this sample, onto the host's FIFO; True when one was sent."""
    k = np.int64(bs[B_K])
    if rx[RX_HB_ON] == 0 or k < rx[RX_HB_NEXT]:
        return False
    rx[RX_HB_NEXT] = k + rx[RX_HB_TICKS]
    seq = (rx[RX_HB_SEQ] + 1) & 0xF
    rx[RX_HB_SEQ] = seq
    if bs[B_ARMED] != 0.0:
        state = P.ST_ARMED
    elif bs[B_TRIPPED] != 0.0:
        state = P.ST_FAULT
    else:
        state = rx[RX_STATE] if rx[RX_STATE] != P.ST_ARMED else P.ST_DISARMED
    bias_raw = min(255, np.int64(np.floor(bs[B_BIAS] / _SCALE[P.RAW_BIAS] + 0.5)))
    rejects = rx[RX_PY_REJ]
    for c in range(8):
        rejects += rx[RX_REJ + c]
    word = CF.status_word(seq, state, bias_raw, rx[RX_FAULTS], rx[RX_OK] + rx[RX_PY_OK],
                          rejects)
    return CF.fifo_push(up, now_ns, P.ID_STATUS, 8, word)

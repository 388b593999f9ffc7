"""The compiled CAN codec and frame FIFO (drivers.dac.can_frames) against the references:
the hand codec (itself proven against cantools on the DBC) and python-can's SocketCAN
frame packing."""

from __future__ import annotations

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P

RNG = np.random.default_rng(20261225)


def _random_raw() -> np.ndarray:
    return np.array([int(RNG.integers(lo, hi + 1)) for lo, hi in
                     (P.raw_limits(i) for i in range(P.N_RAW))], np.int64)


def test_setpoint_word_is_the_reference_payload_and_decodes_back():
    raw_out = np.zeros(P.N_RAW, np.int64)
    for _ in range(500):
        seq, raw = int(RNG.integers(0, 16)), _random_raw()
        word = CF.setpoint_word(seq, raw)
        ref = P.pack_setpoint(seq, raw)
        assert CF.word_bytes(word, 8) == ref and CF.bytes_word(ref) == word
        assert CF.setpoint_raw(word, raw_out) == seq and list(raw_out) == list(raw)
        assert CF.frame_ok_word(P.ID_SETPOINT, word, 8)


def test_field_extremes_round_trip():
    raw_out = np.zeros(P.N_RAW, np.int64)
    for pick in (0, 1):
        raw = np.array([P.raw_limits(i)[pick] for i in range(P.N_RAW)], np.int64)
        word = CF.setpoint_word(15, raw)
        assert CF.word_bytes(word, 8) == P.pack_setpoint(15, raw)
        assert CF.setpoint_raw(word, raw_out) == 15 and list(raw_out) == list(raw)


def test_every_single_bit_error_and_a_wrong_id_fail_the_crc():
    word = CF.setpoint_word(3, _random_raw())
    for bit in range(64):
        assert not CF.frame_ok_word(P.ID_SETPOINT, word ^ (1 << bit) if bit < 63
                                    else word ^ -(1 << 63), 8)
    assert not CF.frame_ok_word(P.ID_COMMAND, word, 8)  # the data ID is in the CRC
    assert not CF.frame_ok_word(P.ID_SETPOINT, word, 0)


def test_command_and_status_words_are_the_reference_payloads():
    for _ in range(200):
        seq, cmd = int(RNG.integers(0, 16)), int(RNG.integers(0, 16))
        assert CF.word_bytes(CF.command_word(seq, cmd), 2) == P.pack_command(seq, cmd)
        st = (int(RNG.integers(0, 16)), int(RNG.integers(0, 256)), int(RNG.integers(0, 256)),
              int(RNG.integers(0, 1 << 20)), int(RNG.integers(0, 1 << 20)))
        assert CF.word_bytes(CF.status_word(seq, *st), 8) == P.pack_status(seq, *st)


@pytest.mark.parametrize("can_id,dlc", [(P.ID_SETPOINT, 8), (P.ID_COMMAND, 2)])
def test_socketcan_frame_is_what_python_can_writes(can_id, dlc):
    word = CF.setpoint_word(7, _random_raw()) if dlc == 8 else CF.command_word(7, 1)
    out = np.zeros(CF.CAN_FRAME_SIZE, np.uint8)
    CF.socketcan_frame(can_id, dlc, word, out)
    msg = can.Message(arbitration_id=can_id, data=CF.word_bytes(word, dlc),
                      is_extended_id=False)
    assert bytes(out) == build_can_frame(msg)


def test_fifo_keeps_order_refuses_when_full_and_holds_frames_not_yet_arrived():
    f = CF.fifo_new(4)
    slot = np.zeros(CF.FQ_N, np.int64)
    for i in range(4):
        assert CF.fifo_push(f, 100 + i, P.ID_SETPOINT, 8, i)
    assert not CF.fifo_push(f, 200, P.ID_SETPOINT, 8, 99)  # full: refused, counted
    assert f[CF.FF_REFUSED] == 1 and CF.fifo_pending(f) == 4
    assert CF.fifo_head_arrival(f) == 100
    assert not CF.fifo_pop(f, 99, slot)  # not arrived by then
    got = []
    while CF.fifo_pop(f, 102, slot):
        got.append(int(slot[CF.FQ_WORD]))
    assert got == [0, 1, 2] and CF.fifo_pending(f) == 1
    assert CF.fifo_push(f, 300, P.ID_COMMAND, 2, 7)  # room again; wraps around
    assert CF.fifo_pop(f, np.inf, slot) and slot[CF.FQ_WORD] == 3
    assert CF.fifo_pop(f, np.inf, slot) and list(slot) == [300, P.ID_COMMAND, 2, 7]
    assert not CF.fifo_pop(f, np.inf, slot) and CF.fifo_head_arrival(f) == CF.NONE_PENDING


@pytest.mark.parametrize("n,err", [(0, ValueError), (-1, ValueError),
                                   (CF.MAX_FIFO_SLOTS + 1, ValueError), (2.5, TypeError),
                                   ("64", TypeError), (True, TypeError)])
def test_fifo_size_is_checked(n, err):
    with pytest.raises(err):
        CF.fifo_new(n)

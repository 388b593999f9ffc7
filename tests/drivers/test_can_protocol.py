"""CAN amplifier-board protocol: the hand codec is byte-identical to cantools on the DBC."""

from __future__ import annotations

import random

import numpy as np
import pytest

from drivers.dac import can_protocol as P
from drivers.dac import ring
from hil.core.config import load_config

DB = P.load_dbc()
SETPOINT = DB.get_message_by_frame_id(P.ID_SETPOINT)
COMMAND = DB.get_message_by_frame_id(P.ID_COMMAND)
STATUS = DB.get_message_by_frame_id(P.ID_STATUS)
FAULT = DB.get_message_by_frame_id(P.ID_FAULT)
FIELDS = ("V_AMP", "U_ROLL", "U_PITCH", "U_YAW", "BIAS")


def cantools_frame(msg, values: dict, scaling: bool = False) -> bytes:
    """cantools encoding (raw values unless ``scaling``), CRC byte computed over the result."""
    body = bytearray(msg.encode({**values, "CRC": 0}, scaling=scaling))
    body[0] = P.frame_crc(msg.frame_id, body)
    return bytes(body)


def test_crc8_check_value_and_data_id():
    assert P.crc8(b"123456789") == 0x4B  # CRC-8/SAE-J1850 catalogue check value
    data = P.pack_setpoint(1, (3500, 0, 0, 0, 200))
    assert P.check_frame(P.ID_SETPOINT, data)
    assert not P.check_frame(P.ID_STATUS, data)  # the ID is part of the CRC
    for i in range(1, 8):  # every single-bit error in the payload is caught
        for b in range(8):
            bad = bytearray(data)
            bad[i] ^= 1 << b
            assert not P.check_frame(P.ID_SETPOINT, bad)


def test_dbc_matches_codec_layout():
    assert {m.name: (m.frame_id, m.length) for m in DB.messages} == {
        "FAULT": (P.ID_FAULT, 8), "COMMAND": (P.ID_COMMAND, 2),
        "SETPOINT": (P.ID_SETPOINT, 8), "STATUS": (P.ID_STATUS, 8),
    }
    assert SETPOINT.cycle_time == 1 and STATUS.cycle_time == 10
    for i, name in enumerate(FIELDS):
        s = SETPOINT.get_signal_by_name(name)
        assert (s.start, s.length, s.is_signed, s.byte_order) == (
            P.SETPOINT_START[i], P.SETPOINT_BITS[i], P.SETPOINT_SIGNED[i], "little_endian")
        assert s.scale == pytest.approx(P.SETPOINT_SCALE[i], rel=1e-12)
        lo, hi = P.raw_limits(i)
        assert s.minimum == pytest.approx(lo * P.SETPOINT_SCALE[i])
        assert s.maximum == pytest.approx(hi * P.SETPOINT_SCALE[i])


def test_setpoint_byte_identical_to_cantools():
    rnd = random.Random(9)
    for n in range(500):
        raw = [rnd.randint(*P.raw_limits(i)) for i in range(P.N_RAW)]
        if n < 2:  # the corners
            raw = [P.raw_limits(i)[n] for i in range(P.N_RAW)]
        seq = rnd.randint(0, 15)
        mine = P.pack_setpoint(seq, raw)
        ref = cantools_frame(SETPOINT, {"SEQ": seq, **dict(zip(FIELDS, raw, strict=True))})
        assert mine == ref
        crc, seq2, raw2 = P.unpack_setpoint(mine)
        dec = SETPOINT.decode(mine, scaling=False)
        assert (crc, seq2, list(raw2)) == (dec["CRC"], seq, raw)
        phys = SETPOINT.decode(mine)
        for name, v in zip(FIELDS, P.setpoint_values(raw2), strict=True):
            assert phys[name] == pytest.approx(v, abs=1e-12)


def test_command_status_fault_byte_identical_to_cantools():
    rnd = random.Random(3)
    for _ in range(200):
        seq, cmd = rnd.randint(0, 15), rnd.randint(0, 3)
        d = P.pack_command(seq, cmd)
        assert d == cantools_frame(COMMAND, {"SEQ": seq, "CMD": cmd})
        assert P.unpack_command(d)[1:] == (seq, cmd)
        v = dict(SEQ=rnd.randint(0, 15), STATE=rnd.randint(0, 3), BIAS=rnd.randint(0, 255),
                 FAULTS=rnd.randint(0, 255), RX_OK=rnd.randint(0, 65535),
                 RX_REJECT=rnd.randint(0, 65535))
        d = P.pack_status(v["SEQ"], v["STATE"], v["BIAS"], v["FAULTS"], v["RX_OK"],
                          v["RX_REJECT"])
        assert d == cantools_frame(STATUS, v)
        st = P.unpack_status(d)
        assert (st.seq, st.state, st.bias_raw, st.faults, st.rx_ok, st.rx_reject) == tuple(
            v.values())
        v = dict(SEQ=rnd.randint(0, 15), STATE=rnd.randint(0, 3), CODE=rnd.randint(1, 6),
                 DETAIL=rnd.randint(0, 255), COUNT=rnd.randint(0, 65535),
                 TICK=rnd.randint(0, 65535))
        d = P.pack_fault(*v.values())
        assert d == cantools_frame(FAULT, v)
        f = P.unpack_fault(d)
        assert (f.seq, f.state, f.code, f.detail, f.count, f.tick) == tuple(v.values())


def test_physical_encoding_agrees_with_cantools_scaling():
    vals = {"V_AMP": 70.0, "U_ROLL": -0.1, "U_PITCH": 3.0, "U_YAW": 0.05, "BIAS": 250.0}
    raw = [P.quantize(i, vals[n]) for i, n in enumerate(FIELDS)]
    assert P.pack_setpoint(5, raw) == cantools_frame(SETPOINT, {"SEQ": 5, **vals}, scaling=True)


def test_drain_encoder_quantizes_like_python():
    # the tick publishes the waveform's parameters exactly (drivers.dac.waveform); the
    # drain encodes them to SETPOINT fields: as quantize, with non-finite -> 0
    rnd = np.random.default_rng(4)
    raw = np.zeros(P.N_RAW, np.int64)
    for _ in range(2000):
        v = rnd.uniform([-1, -0.4, -25, -0.15, -5], [170, 0.4, 25, 0.15, 330])
        P.encode_setpoint(v, raw)
        assert list(raw) == [P.quantize(i, float(v[i])) for i in range(P.N_RAW)]
    P.encode_setpoint(np.full(P.N_RAW, np.nan), raw)
    assert list(raw) == [0] * P.N_RAW
    assert P.H_ERROR == ring.H_DRIVER_ERROR  # CAN's error bits live in the health word


def test_quantize_is_monotone_at_the_limits():
    # a value inside the drive's clamp never encodes beyond the board's raw limit
    for i, lim in enumerate((88.6, 0.3, 20.0, 0.1, 250.0)):
        top = P.quantize(i, lim)
        for x in np.linspace(-lim if P.SETPOINT_SIGNED[i] else 0.0, lim, 2001):
            assert abs(P.quantize(i, float(x))) <= top


def test_bandwidth_arithmetic():
    bits_nominal = 1 + 11 + 1 + 1 + 1 + 4 + 64 + 15 + 1 + 2 + 7 + 3
    stuffed = 1 + 11 + 1 + 1 + 1 + 4 + 64 + 15  # SOF .. CRC
    worst = bits_nominal + (stuffed - 1) // 4
    assert (bits_nominal, worst) == (111, 135)
    assert int(1e6 / bits_nominal) == 9009 and int(1e6 / worst) == 7407
    assert 10_000 > 1e6 / worst  # one frame per 10 kHz sample does not fit
    bitrate = load_config()["can"]["bitrate"]  # the shipped 1 Mbit/s
    assert P.bus_load(1000.0, bitrate) == pytest.approx(0.135)
    assert P.bus_load(1000.0, bitrate) + P.bus_load(100.0, bitrate) < 0.15

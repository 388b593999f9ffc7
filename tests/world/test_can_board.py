"""Simulated amplifier board: frame validation and reject counts, watchdog, status, waveform."""

from __future__ import annotations

import itertools
import time

import can
import numpy as np
import pytest

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import drive_signal as DS
from drivers.dac import ring
from firmware_sim import board_clock as clock
from firmware_sim import board_core as cb
from firmware_sim.can_board import CanBoard
from hil.runtime import drive as D
from tests.support.configs import wingbeat_config

# the shipped config; this file's drive latches at wingbeat boundaries
CFG = wingbeat_config()
DP = DS.DriveParams.from_config(CFG)
DB = P.load_dbc()
HOVER_RAW = (3500, -333, 150, 125, 200)  # 70 V, -0.0999, 3 V, 0.05, 250 V
_chan = itertools.count()
# a board clock with no compiled bus (its frames come through the mailbox)
NO_LINK = clock.BoardLink(np.zeros(64, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64),
                          np.zeros(1, np.int64), np.zeros(4, np.int64), np.zeros(5, np.int64))


class Host:
    """A bare host on the bus that writes frames by hand (to corrupt them at will)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sp_seq = 0
        self.cmd_seq = 0

    def raw(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def command(self, cmd: int, seq: int | None = None) -> None:
        if seq is None:
            self.cmd_seq = (self.cmd_seq + 1) & 0xF
            seq = self.cmd_seq
        self.raw(P.ID_COMMAND, P.pack_command(seq, cmd))

    def setpoint(self, raw=HOVER_RAW, seq: int | None = None) -> bytes:
        if seq is None:
            self.sp_seq = (self.sp_seq + 1) & 0xF
            seq = self.sp_seq
        data = P.pack_setpoint(seq, raw)
        self.raw(P.ID_SETPOINT, data)
        return data

    def frames(self) -> list[can.Message]:
        out = []
        while (m := self.bus.recv(timeout=0)) is not None:
            out.append(m)
        return out


@pytest.fixture
def rig():
    ch = f"board-{next(_chan)}"
    host = Host(ch)
    board = CanBoard(DP, channel=ch)
    yield host, board
    board.close()
    host.bus.shutdown()


def armed(host: Host, board: CanBoard) -> None:
    host.command(P.CMD_ARM)
    board.step(0)
    assert board.state == P.ST_ARMED


def test_status_heartbeat_and_state_changes_decode_with_cantools(rig):
    host, board = rig
    board.step(1000)  # 100 ms: a heartbeat every 10 ms
    st = [m for m in host.frames() if m.arbitration_id == P.ID_STATUS]
    assert len(st) == 10
    dec = DB.decode_message(P.ID_STATUS, st[-1].data)
    assert dec["STATE"] == "DISARMED" and P.check_frame(P.ID_STATUS, st[-1].data)
    armed(host, board)
    st = [m for m in host.frames() if m.arbitration_id == P.ID_STATUS]
    assert DB.decode_message(P.ID_STATUS, st[-1].data)["STATE"] == "ARMED"


def test_bad_checksum_rejected_and_counted(rig):
    host, board = rig
    armed(host, board)
    host.setpoint()
    board.step(10)
    good = board.rx_ok
    data = bytearray(P.pack_setpoint(host.sp_seq + 1, (4000, 0, 0, 0, 200)))
    data[3] ^= 0x10  # a flipped bit on the wire
    host.raw(P.ID_SETPOINT, bytes(data))
    bad_crc = bytearray(data)
    bad_crc[0] ^= 0xFF
    host.raw(P.ID_SETPOINT, bytes(bad_crc))
    board.step(10)
    assert board.rejects["checksum"] == 2 and board.rx_ok == good
    assert board.setpoint()[0] == pytest.approx(70.0)  # still the last valid one
    faults = [P.unpack_fault(m.data) for m in host.frames() if m.arbitration_id == P.ID_FAULT]
    assert [f.name for f in faults] == ["checksum"]  # rate-limited: one per heartbeat period
    assert DB.decode_message(P.ID_FAULT, P.pack_fault(1, 2, P.BF_CHECKSUM, 0, 2, 7))["CODE"] \
        == "CHECKSUM"
    host.setpoint()  # the sequence goes on after corrupted frames
    board.step(10)
    assert board.rx_ok == good + 1


def test_out_of_sequence_rejected_and_counted(rig):
    host, board = rig
    armed(host, board)
    d1 = host.setpoint(seq=4)
    board.step(10)
    host.raw(P.ID_SETPOINT, d1)  # replayed / duplicated
    host.setpoint(raw=(1000, 0, 0, 0, 200), seq=3)  # older than the last accepted
    board.step(10)
    assert board.rejects["sequence"] == 2 and board.rx_ok == 1
    assert board.setpoint()[0] == pytest.approx(70.0)
    host.setpoint(seq=6)  # one lost frame in between: accepted, counted
    board.step(10)
    assert board.rx_ok == 2 and board.lost == 1
    host.setpoint(seq=15)  # a jump beyond max_seq_gap ...
    host.setpoint(seq=0)  # ... then in order: resynchronised
    board.step(10)
    assert board.rejects["sequence"] == 3 and board.rx_ok == 3
    st = P.unpack_status(_last_status(host, board))
    assert st.rx_reject == 3 and st.rx_ok == 3


def _last_status(host: Host, board: CanBoard) -> bytes:
    board.step(board.hb_ticks)
    return [m for m in host.frames() if m.arbitration_id == P.ID_STATUS][-1].data


def test_range_and_length_violations_rejected(rig):
    host, board = rig
    armed(host, board)
    lim = board.raw_max
    host.setpoint(raw=(lim[0] + 1, 0, 0, 0, 200))  # V_amp above full-thrust amplitude
    host.setpoint(raw=(3500, lim[1] + 1, 0, 0, 200))  # u_roll 0.3003 > 0.3
    host.setpoint(raw=(3500, 0, -lim[2] - 1, 0, 200))  # u_pitch below -20 V
    host.setpoint(raw=(3500, 0, 0, lim[3] + 1, 200))  # u_yaw
    host.setpoint(raw=(3500, 0, 0, 0, lim[4] + 1))  # bias above V_b
    host.raw(P.ID_SETPOINT, P.pack_setpoint(host.sp_seq + 1, HOVER_RAW)[:6])  # DLC 6
    board.step(10)
    assert board.rejects["range"] == 5 and board.rejects["length"] == 1 and board.rx_ok == 0
    ok = [round(DP.amp_max_V / 0.02), round(0.3 / 3e-4), round(20 / 0.02), round(0.1 / 4e-4),
          round(250 / 1.25)]
    assert list(lim) == ok
    ok[2] = -ok[2]
    host.setpoint(raw=tuple(ok))  # exactly at the limits: accepted
    board.step(10)
    assert board.rx_ok == 1


def test_watchdog_zeroes_outputs_after_timeout(rig):
    host, board = rig
    armed(host, board)
    board.airborne_start()
    cur, got = ring.new_cursor(), np.zeros(3, np.int64)
    for _ in range(20):  # 20 ms of 1 kHz setpoints
        host.setpoint()
        board.step(10)
    while ring.ring_read(board.out_buf, cur, got) >= 0:
        pass
    assert got[0] > 0 and board.state == P.ST_ARMED
    last_valid = board.k - 10  # the last setpoint was applied at the start of that chunk
    wd = int(board.bp[8])
    board.step(wd - 10)  # still within the timeout: drive continues
    assert board.out_buf[ring.H_ARMED] == 1
    board.step(20)
    assert board.state == P.ST_FAULT and board.trips == 1
    assert ring.ring_read(board.out_buf, cur, got) == ring.READ_DISARMED
    assert list(got) == [0, 0, 0]
    assert board.out_buf[ring.H_LAST_TICK] == last_valid + wd  # the exact sample
    f = [P.unpack_fault(m.data) for m in host.frames() if m.arbitration_id == P.ID_FAULT]
    assert f[-1].name == "watchdog"
    # latched: setpoints do nothing, ARM is refused until CLEAR_FAULT
    host.setpoint()
    host.command(P.CMD_ARM)
    board.step(10)
    assert board.state == P.ST_FAULT and board.rejects["command"] == 1
    host.command(P.CMD_CLEAR_FAULT)
    host.command(P.CMD_ARM)
    board.step(10)
    assert board.state == P.ST_ARMED


def test_disarm_and_command_replay(rig):
    host, board = rig
    armed(host, board)
    host.setpoint()
    board.step(10)
    host.command(P.CMD_DISARM)
    board.step(10)
    assert board.state == P.ST_DISARMED and board.out_buf[ring.H_ARMED] == 0
    host.command(P.CMD_ARM, seq=host.cmd_seq)  # a replayed frame
    board.step(10)
    assert board.state == P.ST_DISARMED and board.rejects["sequence"] == 1
    host.setpoint()
    board.step(10)
    assert board.ignored >= 1 and board.rx_ok == 1  # setpoints while disarmed do nothing


def test_waveform_bit_identical_to_drive_synthesis(rig):
    """Same parameters, same phase: the board's codes are the drive synthesis's codes."""
    host, board = rig
    armed(host, board)
    board.airborne_start()
    host.setpoint()
    board.step(10)  # interpolation done (one setpoint period)
    vals = P.setpoint_values(HOVER_RAW)
    p = DP.to_array()
    p[DS.P_SMOOTH] = 1e-300  # freeze the drive's active parameters at vals
    s = D.init_drive_state()
    s[[D.S_VAMP, D.S_UR, D.S_UP, D.S_UY]] = vals[:4]
    s[D.S_BIAS] = DP.bias_V
    s[D.S_V_LEFT], s[D.S_V_RIGHT] = board.bs[cb.B_VL], board.bs[cb.B_VR]
    w = np.zeros(4)
    volts, codes = np.zeros(3), np.zeros(3, np.int64)
    k0 = board.k
    cur = ring.new_cursor()
    cur[0] = board.out_buf[ring.H_WSEQ]
    got = np.zeros(3, np.int64)
    for _ in range(4 * DP.period_ticks // 10):
        host.setpoint()  # the same setpoint again: nothing moves
        board.step(10)
    for k in range(k0, board.k):
        D.drive_tick(p, s, w, k, 1, volts, codes)
        assert ring.ring_read(board.out_buf, cur, got) == k
        assert list(got) == list(codes)


@pytest.mark.rt
def test_threaded_mode_keeps_time():
    """The board's clock follows CLOCK_MONOTONIC: never ahead of it, and, since a late
    wake skips to the wall clock, behind it only by however long its thread was last
    held. A shared VM can hold the thread for tens of ms (once 59 ms beside a CPU hog,
    against a 50 ms bound on one reading), so the test reads on until the thread has
    just run (2 s at most): a clock that drifted would never be found caught up."""
    ch = f"board-{next(_chan)}"
    host = Host(ch)
    # the host here is a Python loop: a shared VM's pause can outlast the 5 ms watchdog,
    # which is tested deterministically elsewhere; this test is about the clock
    board = CanBoard(DP, channel=ch, watchdog_s=0.2)
    try:
        board.warm()  # compiled before its clock starts (start() would do it after t0)
        t0_ns = time.monotonic_ns()
        board.start(period_s=5e-4, t0_ns=t0_ns)  # sample k is due at t0 + k dt
        host.command(P.CMD_ARM)
        ahead, behind = -1.0, float("inf")
        armed_at = time.monotonic()
        give_up = armed_at + 2.2
        while True:
            host.setpoint()
            time.sleep(1e-3)
            k = board.k  # the board's clock first, then the wall's: never in its favour
            el = (time.monotonic_ns() - t0_ns) / 1e9
            ahead = max(ahead, k * DP.dt - el)
            if time.monotonic() - armed_at >= 0.2:
                behind = min(behind, el - k * DP.dt)
                if behind < 0.005 or time.monotonic() > give_up:
                    break
        board.stop()
        assert board.state == P.ST_ARMED and board.rx_ok > 50
        assert ahead <= DP.dt  # sample k is made at t0 + (k + 1/4) dt
        assert behind < 0.005, f"the board's clock stayed {behind * 1e3:.1f} ms behind"
    finally:
        board.close()
        host.bus.shutdown()


def _armed_twin(watchdog_s: float = 0.005):
    """A board armed on a hover setpoint, its arrays copied: (reference, twin)."""
    ch = f"board-{next(_chan)}"
    board = CanBoard(DP, channel=ch, watchdog_s=watchdog_s)
    try:
        bp, bs, out = board.bp.copy(), board.bs.copy(), board.out_buf.copy()
    finally:
        board.close()
    cb.board_arm(bs, out)
    hover = np.array([70.0, 0.0, 0.0, 0.0, 250.0])
    cb.board_apply(bs, hover, int(bp[cb.BP_INTERP]))
    cb.board_synth(bp, bs, 600, out, np.zeros(3, np.int64))  # bias up, on the setpoint
    return (bp, bs.copy(), out.copy()), (bp, bs.copy(), out.copy())


def _mailbox(seq: float, values, arrived_ns: float) -> np.ndarray:
    mb = np.zeros(cb.MB_N)
    mb[cb.MB_SEQ] = seq
    mb[cb.MB_VALUES:cb.MB_VALUES + 5] = values
    mb[cb.MB_ARRIVED] = arrived_ns
    return mb


def test_after_a_host_pause_the_board_makes_the_samples_its_own_clock_made():
    """A real board's waveform does not stop for a host pause: the simulated board,
    woken late, makes the missed samples from the setpoint it had, exactly as
    synthesising them on time would have, each with its own tick stamp (the world
    reads them by stamp)."""
    (bp, bs_ref, out_ref), (_, bs, out) = _armed_twin(watchdog_s=0.2)
    codes = np.zeros(3, np.int64)
    cb.board_synth(bp, bs_ref, 300, out_ref, codes)  # on time: 30 ms of samples
    mb = _mailbox(0.0, np.zeros(5), 0.0)  # nothing new handed over during the pause
    clock.board_catch_up(bp, bs, out, codes, mb, np.zeros(5), 0.0, 300, 0, 100_000, 50_000,
                         NO_LINK)
    np.testing.assert_array_equal(out, out_ref)
    np.testing.assert_array_equal(bs, bs_ref)
    assert out[ring.H_LAST_TICK] == bs[cb.B_K] - 1 and out[ring.H_ARMED] == 1


def test_a_setpoint_handed_over_mid_pause_takes_effect_at_the_sample_it_arrived():
    (bp, bs_ref, out_ref), (_, bs, out) = _armed_twin(watchdog_s=0.2)
    codes = np.zeros(3, np.int64)
    k0 = int(bs[cb.B_K])
    new = np.array([80.0, 0.05, 2.0, 0.0, 250.0])
    cb.board_synth(bp, bs_ref, 120, out_ref, codes)  # the reference: applied at k0 + 120
    cb.board_apply(bs_ref, new, int(bp[cb.BP_INTERP]))
    cb.board_synth(bp, bs_ref, 180, out_ref, codes)
    period, offset = 100_000, 50_000
    mb = _mailbox(2.0, new, (k0 + 120) * period + offset)  # arrived at sample k0 + 120
    taken = clock.board_catch_up(bp, bs, out, codes, mb, np.zeros(5), 0.0, 300, 0, period,
                              offset, NO_LINK)
    assert taken == 2.0
    np.testing.assert_array_equal(out, out_ref)


def test_a_host_pause_longer_than_the_watchdog_trips_the_board_as_hardware_would():
    (bp, _, _), (_, bs, out) = _armed_twin(watchdog_s=0.2)
    bp = bp.copy()
    bp[cb.BP_WD_TICKS] = 50  # a 5 ms watchdog from here, a setpoint just taken
    cb.board_apply(bs, np.array([70.0, 0.0, 0.0, 0.0, 250.0]), int(bp[cb.BP_INTERP]))
    mb = _mailbox(0.0, np.zeros(5), 0.0)
    clock.board_catch_up(bp, bs, out, np.zeros(3, np.int64), mb, np.zeros(5), 0.0, 80, 0,
                      100_000, 50_000, NO_LINK)  # 8 ms without a setpoint, watchdog 5 ms
    assert bs[cb.B_TRIPPED] == 1.0 and out[ring.H_ARMED] == 0 and mb[cb.MB_TRIPS] == 1.0


def _frame_script() -> list[tuple[int, bytes]]:
    """Every receive rule in one stream: ARM, good setpoints, a sequence gap (lost), a
    repeat and an older frame (rejected), the two in-order frames that resynchronise, a
    bad CRC, a short frame, an out-of-range amplitude, a replayed COMMAND, a foreign
    ID, DISARM, then a setpoint while disarmed (ignored) and a bad command code."""
    sp = P.pack_setpoint
    big = (P.raw_limits(P.RAW_VAMP)[1], 0, 0, 0, 200)
    bad_crc = bytearray(sp(4, HOVER_RAW))
    bad_crc[3] ^= 0x10
    return [
        (P.ID_COMMAND, P.pack_command(1, P.CMD_ARM)),
        (P.ID_SETPOINT, sp(1, HOVER_RAW)), (P.ID_SETPOINT, sp(2, (3000, 10, 20, 30, 200))),
        (P.ID_SETPOINT, sp(4, HOVER_RAW)),  # gap of 2: one lost, accepted
        (P.ID_SETPOINT, sp(4, HOVER_RAW)),  # repeat: rejected
        (P.ID_SETPOINT, sp(2, HOVER_RAW)),  # older: rejected
        (P.ID_SETPOINT, sp(9, HOVER_RAW)),  # far ahead: rejected (a candidate)
        (P.ID_SETPOINT, sp(10, (3200, 5, 5, 5, 200))),  # in order after it: resync
        (P.ID_SETPOINT, bytes(bad_crc)), (P.ID_SETPOINT, sp(11, HOVER_RAW)[:6]),
        (P.ID_SETPOINT, sp(11, big)),  # range
        (P.ID_COMMAND, P.pack_command(1, P.CMD_NOP)),  # replayed SEQ
        (0x123, bytes(8)),
        (P.ID_SETPOINT, sp(12, HOVER_RAW)),
        (P.ID_COMMAND, P.pack_command(2, P.CMD_DISARM)),
        (P.ID_SETPOINT, sp(13, HOVER_RAW)),
        (P.ID_COMMAND, P.pack_command(3, 9)),
    ]


def test_the_compiled_receive_path_judges_every_frame_as_the_python_one_does():
    """The board's clock thread takes the host loop's frames itself (board_rx); fed the
    same stream, it accepts, rejects (by reason), counts and applies exactly what the
    Python receive path does, leaving the same board state."""
    from firmware_sim import board_rx as RX

    script = _frame_script()
    ch = f"board-{next(_chan)}"
    host = Host(ch)
    py = CanBoard(DP, channel=ch, watchdog_s=1.0)
    comp = CanBoard(DP, channel=f"board-{next(_chan)}", watchdog_s=1.0)
    try:
        for can_id, data in script:
            host.raw(can_id, data)
        py.receive()
        fifo, slot = CF.fifo_new(64), np.zeros(CF.FQ_N, np.int64)
        for i, (can_id, data) in enumerate(script):
            assert CF.fifo_push(fifo, i, can_id, len(data), CF.bytes_word(data))
        n = RX.board_take_frames(comp.bp, comp.bs, comp.rx, comp.mb, comp.out_buf, fifo,
                                 CF.fifo_new(1), np.inf, slot, np.zeros(5, np.int64),
                                 np.zeros(5))
        assert n == len(script)
        c = comp.rx
        rej = {name: int(c[RX.RX_REJ + code]) for code, name in P.FAULT_NAMES.items()
               if name != "watchdog"}
        assert rej == py.rejects and sum(rej.values()) == 8
        assert (int(c[RX.RX_OK]), int(c[RX.RX_LOST])) == (py.rx_ok, py.lost) == (5, 1)
        # the foreign ID; the setpoint while disarmed (Python counts both as ignored)
        assert int(c[RX.RX_IGNORED]) == py.ignored == 2
        assert int(c[RX.RX_ARMS]) == 1 and int(c[RX.RX_DISARMS]) == 1
        np.testing.assert_array_equal(comp.bs, py.bs)
        assert comp.out_buf[ring.H_ARMED] == py.out_buf[ring.H_ARMED] == 0
    finally:
        py.close()
        comp.close()
        host.bus.shutdown()


def test_a_watchdog_trip_refuses_the_next_arm_on_the_compiled_path_until_cleared():
    from firmware_sim import board_rx as RX

    board = CanBoard(DP, channel=f"board-{next(_chan)}", watchdog_s=0.005)
    try:
        bp, bs, rx, mb, out = board.bp, board.bs, board.rx, board.mb, board.out_buf
        slot, raw, vals = np.zeros(CF.FQ_N, np.int64), np.zeros(5, np.int64), np.zeros(5)
        fifo, none = CF.fifo_new(8), CF.fifo_new(1)

        def send(*frames):
            for can_id, data in frames:
                CF.fifo_push(fifo, 0, can_id, len(data), CF.bytes_word(data))
            RX.board_take_frames(bp, bs, rx, mb, out, fifo, none, np.inf, slot, raw, vals)

        send((P.ID_COMMAND, P.pack_command(1, P.CMD_ARM)),
             (P.ID_SETPOINT, P.pack_setpoint(1, HOVER_RAW)))
        assert bs[cb.B_ARMED] == 1.0
        assert cb.board_synth(bp, bs, 80, out, np.zeros(3, np.int64)) == 1  # 8 ms silent
        assert bs[cb.B_TRIPPED] == 1.0 and out[ring.H_ARMED] == 0
        send((P.ID_COMMAND, P.pack_command(2, P.CMD_ARM)))
        assert bs[cb.B_ARMED] == 0.0 and rx[RX.RX_REJ + P.BF_COMMAND] == 1
        send((P.ID_COMMAND, P.pack_command(3, P.CMD_CLEAR_FAULT)),
             (P.ID_COMMAND, P.pack_command(4, P.CMD_ARM)))
        assert bs[cb.B_TRIPPED] == 0.0 and bs[cb.B_ARMED] == 1.0 and rx[RX.RX_ARMS] == 2
    finally:
        board.close()


def test_the_board_clock_heartbeat_reports_its_state_and_both_paths_counts():
    from firmware_sim import board_rx as RX

    board = CanBoard(DP, channel=f"board-{next(_chan)}")
    try:
        bs, rx = board.bs, board.rx
        up, slot = CF.fifo_new(4), np.zeros(CF.FQ_N, np.int64)
        rx[RX.RX_HB_ON] = 1
        rx[RX.RX_OK], rx[RX.RX_PY_OK], rx[RX.RX_REJ + P.BF_RANGE], rx[RX.RX_PY_REJ] = 7, 2, 1, 1
        bs[cb.B_ARMED], bs[cb.B_BIAS] = 1.0, 250.0
        assert RX.board_heartbeat(bs, rx, up, 5)
        assert not RX.board_heartbeat(bs, rx, up, 6)  # not due again yet
        assert CF.fifo_pop(up, np.inf, slot) and slot[CF.FQ_ID] == P.ID_STATUS
        data = CF.word_bytes(int(slot[CF.FQ_WORD]), 8)
        st = P.unpack_status(data)
        assert P.check_frame(P.ID_STATUS, data)
        assert (st.state, st.bias_raw, st.rx_ok, st.rx_reject) == (P.ST_ARMED, 200, 9, 2)
        bs[cb.B_ARMED], bs[cb.B_TRIPPED] = 0.0, 1.0
        bs[cb.B_K] = rx[RX.RX_HB_NEXT]
        assert RX.board_heartbeat(bs, rx, up, 7) and CF.fifo_pop(up, np.inf, slot)
        assert P.unpack_status(CF.word_bytes(int(slot[CF.FQ_WORD]), 8)).state == P.ST_FAULT
    finally:
        board.close()

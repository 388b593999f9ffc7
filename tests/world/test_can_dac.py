"""CanDac backend: lifecycle over a virtual bus, the error path, cut-off ``driver-error``."""

from __future__ import annotations

import itertools
import time

import can
import numpy as np
import pytest
from numba import njit

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import drive_signal as DS
from drivers.dac import registry, ring
from drivers.dac.base import DacCapabilities, LifecycleState
from drivers.dac.can import CAN_ERR_BUSOFF, CanConfig, CanDac, sim_frames
from drivers.dac.device_io import DIO_KIND, IO_CAN, device_output
from drivers.dac.ring import driver_failed
from drivers.dac.waveform import publish_params
from firmware_sim.can_board import CanBoard
from hil.core.config import ConfigError, load_config
from hil.runtime import drive as D
from hil.runtime.estimator import ES_N, ES_R
from hil.runtime.safety import (
    CAUSE_DRIVER_ERROR,
    CAUSE_NAMES,
    SS_LAST_POSE_TICK,
    latch_external,
    safety_params,
    safety_state,
    supervise,
)
from tests.support.configs import missing, wingbeat_config, with_table

S = LifecycleState
# the shipped config; this file's drive latches at wingbeat boundaries (setpoints: active)
CFG = wingbeat_config()
DP = DS.DriveParams.from_config(CFG)
HOVER = np.array([9.81, -0.2e-6, 0.15e-6, -0.05e-6])
_chan = itertools.count()


class Rig:
    """Runtime drive synthesis + CanDac (lockstep poll) + board on one virtual channel."""

    def __init__(self, board_bus_kw: dict | None = None, **dac_kw) -> None:
        self.ch = f"dac-{next(_chan)}"
        self.board = CanBoard(DP, bus=can.Bus(interface="virtual", channel=self.ch,
                                               **(board_bus_kw or {})))
        self.drv = CanDac.from_config(CFG, channel=self.ch, threaded=False, **dac_kw)
        self.p = DP.to_array()
        self.s = D.init_drive_state()
        self.s[D.S_BIAS] = DP.bias_V
        self.volts, self.codes = np.zeros(3), np.zeros(3, np.int64)
        self.raw = np.zeros(P.N_RAW, np.int64)
        self.k = 0

    def start(self) -> Rig:
        self.drv.configure().arm()
        self.board.step(0)
        self.board.airborne_start()
        return self

    def chunk(self, w=HOVER, armed: int = 1) -> None:
        """One 1 ms chunk the way lockstep runs it: board steps, 10 ticks, drain."""
        self.board.step(10)
        for _ in range(10):
            D.drive_tick(self.p, self.s, w, self.k, armed, self.volts, self.codes)
            ring.dac_write(self.drv.out_buf, self.codes, self.k)
            publish_params(self.drv.param_buf, self.s, self.k, self.raw)
            self.k += 1
        self.drv.poll()

    def close(self) -> None:
        self.drv.close()
        self.board.close()
        self.board.bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_lifecycle_and_setpoints_reach_the_board(rig):
    assert rig.drv.state is S.UNCONFIGURED
    rig.start()
    assert rig.drv.state is S.ACTIVE and rig.board.state == P.ST_ARMED
    for _ in range(50):
        rig.chunk()
    rig.board.step(0)  # the board takes the last frame at its next step
    assert rig.drv.sent == 50 and rig.board.rx_ok == 50 and rig.board.rx_reject == 0
    assert rig.drv.status.state == P.ST_ARMED and rig.drv.error == 0
    want = [P.quantize(i, rig.s[j]) * P.SETPOINT_SCALE[i] for i, j in enumerate((0, 1, 2, 3, 8))]
    assert rig.board.setpoint() == pytest.approx(want, abs=1e-12)
    rig.drv.safe()  # disarm frame + zero setpoint
    rig.board.step(10)
    assert rig.board.state == P.ST_DISARMED and rig.board.out_buf[ring.H_ARMED] == 0
    assert rig.drv.state is S.INACTIVE
    rig.drv.close()
    assert rig.drv.state is S.FINALIZED and rig.drv.bus is None


def test_registry_line_and_config(monkeypatch):
    monkeypatch.setitem(registry.BUILTIN_BACKENDS, "can", "drivers.dac.can:CanDac")
    caps = DacCapabilities()
    drv = registry.create("can", capabilities=caps, n_slots=64, channel="reg", threaded=False)
    assert isinstance(drv, CanDac) and drv.every_ticks == 10 and drv.rate_hz == 1000.0
    cfg = with_table(CFG, "can", rate_hz=2000.0, channel="cfg")
    d2 = CanDac.from_config(cfg, threaded=False)
    assert d2.every_ticks == 5 and d2.channel == "cfg"
    with pytest.raises(ValueError, match="udp_multicast"):
        CanDac(interface="udp_multicast")
    # no silent fallback: a [can] table without a key names it
    with pytest.raises(ConfigError, match=r"'can\.poll_s'.*missing"):
        CanDac.from_config(missing(CFG, "can.poll_s"), threaded=False)
    with pytest.raises(ConfigError, match=r"'dac\.ring_slots'.*missing"):
        CanDac.from_config(missing(CFG, "dac.ring_slots"), threaded=False)
    # without a config: the shipped values, with the drive's shipped smooth rule
    shipped = CanConfig.shipped()
    assert shipped == CanConfig.from_config(load_config())
    assert shipped.setpoint_source == "target" and CanDac(threaded=False).rate_hz == 1000.0


def test_bus_off_error_frame_goes_to_error_and_sets_the_word(rig):
    rig.start()
    for _ in range(5):
        rig.chunk()
    # the controller reports bus-off (SocketCAN error frame class CAN_ERR_BUSOFF)
    rig.board.bus.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, dlc=8))
    assert not driver_failed(rig.drv.out_buf)
    rig.chunk()
    assert rig.drv.state is S.ERROR and "bus-off" in rig.drv.last_error
    assert rig.drv.error & P.ERR_BUS_OFF and driver_failed(rig.drv.out_buf)
    assert driver_failed(rig.drv.param_buf)
    # safe() ran: both rings disarmed, and the board got DISARM
    assert rig.drv.out_buf[ring.H_ARMED] == 0 and rig.drv.param_buf[ring.H_ARMED] == 0
    rig.board.step(10)
    assert rig.board.state == P.ST_DISARMED and rig.board.out_buf[ring.H_ARMED] == 0
    assert rig.drv.poll() == 0  # the drain stays down
    rig.drv.reset()
    assert rig.drv.state is S.UNCONFIGURED and rig.drv.error == 0


def test_transmit_buffer_full_goes_to_error():
    r = Rig(board_bus_kw={"rx_queue_size": 4}, tx_error_limit=3)
    try:
        r.start()
        r.board.step(10)
        r.drv.poll()
        # the board stops reading: its queue fills, send(timeout=0) raises CanOperationError
        for _ in range(20):
            for _ in range(10):
                D.drive_tick(r.p, r.s, HOVER, r.k, 1, r.volts, r.codes)
                ring.dac_write(r.drv.out_buf, r.codes, r.k)
                publish_params(r.drv.param_buf, r.s, r.k, r.raw)
                r.k += 1
            r.drv.poll()
            if r.drv.state is S.ERROR:
                break
        assert r.drv.state is S.ERROR and r.drv.error & P.ERR_TX
        assert r.drv.tx_failed >= 3 and "sends failed" in r.drv.last_error
        assert r.drv.out_buf[ring.H_ARMED] == 0
        # the DISARM could not get through either: the board's watchdog makes it safe
        r.board.bus.queue.queue.clear()
        r.board.step(100)
        assert r.board.state == P.ST_FAULT and r.board.out_buf[ring.H_ARMED] == 0
    finally:
        r.close()


def test_closed_bus_and_lost_heartbeat_go_to_error(rig):
    rig.start()
    rig.chunk()
    rig.drv.bus.shutdown()  # the interface went away under us
    rig.chunk()
    assert rig.drv.state is S.ERROR and rig.drv.error & P.ERR_BUS
    r = Rig()
    try:
        r.start()
        for _ in range(3):
            r.chunk()
        for _ in range(60):  # the board hangs: no STATUS for 60 ms > 50 ms timeout
            for _ in range(10):
                ring.dac_write(r.drv.out_buf, r.codes, r.k)
                r.k += 1
            r.drv.poll()
        assert r.drv.state is S.ERROR and r.drv.error == P.ERR_BOARD_LOST
    finally:
        r.close()


def test_board_watchdog_fault_goes_to_error(rig):
    rig.start()
    rig.chunk()
    for _ in range(8):  # the drain stalls (no poll) while the board keeps time
        rig.board.step(10)
    rig.drv.poll()
    assert rig.drv.state is S.ERROR and rig.drv.error & P.ERR_BOARD_FAULT
    assert rig.drv.board_faults.get("watchdog") == 1


def test_tick_cut_off_disarms_the_board(rig):
    rig.start()
    for _ in range(5):
        rig.chunk()
    ring.write_safe(rig.drv.out_buf, rig.k)  # what the kernel does on a cut-off
    rig.drv.poll()
    rig.board.step(10)
    assert rig.drv.state is S.INACTIVE and rig.board.state == P.ST_DISARMED
    assert rig.drv.error == 0


@njit(cache=True)
def _tick_safety(ring_buf, sp, ss, k, est, wrench) -> int:
    """What runtime_tick must do: driver check, then the supervisor (see the report)."""
    if driver_failed(ring_buf):
        latch_external(ss, CAUSE_DRIVER_ERROR, k)
    ss[SS_LAST_POSE_TICK] = k
    return supervise(sp, ss, k, 0, est, wrench)


def test_bus_error_during_flight_cuts_off_with_driver_error(rig):
    rig.start()
    sp, ss = safety_params(CFG, DP.dt, 10.0), safety_state()
    est = np.zeros(ES_N)
    est[ES_R : ES_R + 9] = np.eye(3).ravel()
    est[2] = 0.1
    causes = []
    for c in range(20):
        if c == 10:
            rig.board.bus.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF))
        w = HOVER.copy()
        causes.append(_tick_safety(rig.drv.out_buf, sp, ss, rig.k, est, w))
        rig.chunk(w, armed=1 if causes[-1] == 0 else 0)
    assert causes[:11] == [0] * 11
    assert set(causes[11:]) == {CAUSE_DRIVER_ERROR} and CAUSE_NAMES[causes[-1]] == "driver-error"


def _threaded_pair(watchdog_s: float, heartbeat_timeout_s: float):
    """A real-time driver and board on one virtual channel and its compiled frames."""
    ch = f"dac-{next(_chan)}"
    frames = sim_frames()
    board = CanBoard(DP, channel=ch, watchdog_s=watchdog_s, frames=frames)
    drv = CanDac.from_config(CFG, channel=ch, threaded=True, poll_s=2e-4,
                             heartbeat_timeout_s=heartbeat_timeout_s, frames=frames)
    return drv, board


def _python_tick(drv: CanDac, seconds: float) -> int:
    """A Python stand-in for the 10 kHz loop: drive, DAC ring, parameters, and the
    device stage the real loop calls every tick (which sends the setpoints)."""
    p, s = DP.to_array(), D.init_drive_state()
    volts, codes, raw = np.zeros(3), np.zeros(3, np.int64), np.zeros(5, np.int64)
    dev = drv.device_io()
    device_output(dev, drv.out_buf)  # compiled before the clock (nothing new: no frame)
    t0 = time.monotonic()
    k = 0
    while (el := time.monotonic() - t0) < seconds:
        while k < el / DP.dt:
            D.drive_tick(p, s, HOVER, k, 1, volts, codes)
            ring.dac_write(drv.out_buf, codes, k)
            publish_params(drv.param_buf, s, k, raw)
            device_output(dev, drv.out_buf)
            k += 1
        time.sleep(2e-4)
    return k


@pytest.mark.rt
def test_the_loop_sends_the_setpoints_and_the_board_clock_takes_them():
    """In real time the setpoints go from the loop's device stage straight to the board's
    clock thread (the compiled bus): the ARM first, then one SETPOINT per parameter
    period, every one accepted; the heartbeats come back from the board's clock."""
    # about the stand-in tick: it is Python (GIL, a shared VM's pauses), which cannot
    # promise the 5 ms board watchdog; the watchdogs have their own deterministic tests
    drv, board = _threaded_pair(watchdog_s=0.2, heartbeat_timeout_s=0.5)
    try:
        board.start(period_s=5e-4)
        drv.configure().arm()
        assert drv.device_io().words[DIO_KIND] == IO_CAN
        assert board.state != P.ST_ARMED  # the ARM waits for the loop's first setpoint
        k = _python_tick(drv, 0.3)
        deadline = time.monotonic() + 2.0
        while drv.status is None or drv.status.state != P.ST_ARMED:
            assert time.monotonic() < deadline, "no ARMED heartbeat from the board's clock"
            time.sleep(0.01)
        assert drv.state is S.ACTIVE and drv.error == 0, drv.last_error
        c, b = drv.counters(), board.counters()
        # one setpoint per 10 ticks published (the stage sends each new one)
        assert k // 10 - 2 <= c["sent"] <= k // 10 + 1
        assert b["rx_ok"] == c["sent"] and sum(b["rejects"].values()) == 0
        assert board.state == P.ST_ARMED and b["watchdog_trips"] == 0
        assert drv.poll() == 0  # the drain sends nothing: the loop does
    finally:
        drv.close()
        board.close()
    assert drv.state is S.FINALIZED


@pytest.mark.rt
@pytest.mark.parametrize("watchdog_s", [0.2, 0.01])
def test_a_silent_loop_is_what_the_link_reports_and_the_board_watchdog_trips_on(watchdog_s):
    """The loop stopping for 30 ms shows as the driver's ``stall_ms`` (the silence the
    board heard; the tests excuse a watchdog cut-off only on it). A board whose watchdog
    is longer rides it through; a shorter one trips and reports it from its own clock,
    and the driver's silence then ends at the DISARM that follows."""
    drv, board = _threaded_pair(watchdog_s=watchdog_s, heartbeat_timeout_s=1.0)
    try:
        board.start(period_s=5e-4)
        drv.configure().arm()
        _python_tick(drv, 0.05)
        time.sleep(0.03)  # the loop held: no setpoints
        _python_tick(drv, 0.05)
        deadline = time.monotonic() + 2.0
        while watchdog_s < 0.03 and drv.error == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        c, b = drv.counters(), board.counters()
        assert c["stall_ms"] == c["max_send_gap_ms"] < 2000.0
        if watchdog_s > 0.03:
            assert c["stall_ms"] >= 30.0 and drv.error == 0 and b["watchdog_trips"] == 0, (
                c, b, list(drv.device_io().words))
        else:
            assert c["stall_ms"] >= watchdog_s * 1e3 and b["watchdog_trips"] >= 1, (
                drv.last_error, b)
            assert drv.error & P.ERR_BOARD_FAULT, drv.last_error
    finally:
        drv.close()
        board.close()
    assert drv.counters()["stall_ms"] >= c["stall_ms"]  # kept for the summary after close


def _on_fifo(fifo: np.ndarray) -> list[tuple[int, bytes]]:
    """The frames waiting on a simulated bus FIFO, CRC-checked: [(id, payload)]."""
    slot, got = np.zeros(CF.FQ_N, np.int64), []
    while CF.fifo_pop(fifo, np.inf, slot):
        data = CF.word_bytes(int(slot[CF.FQ_WORD]), int(slot[CF.FQ_DLC]))
        assert P.check_frame(int(slot[CF.FQ_ID]), data)
        got.append((int(slot[CF.FQ_ID]), data))
    return got


@pytest.mark.rt
def test_the_stage_sends_the_arm_before_its_first_setpoint_and_nothing_once_safe():
    """The frames on the simulated bus, decoded with the reference codec: the Python
    side's CLEAR_FAULT at arm, then from the loop COMMAND ARM (one COMMAND sequence for
    both sides) and SETPOINTs with consecutive SEQs; after ``safe()`` the loop sends
    nothing and the Python side DISARM and a zero setpoint, continuing both sequences."""
    ch = f"dac-{next(_chan)}"
    frames = sim_frames()
    drv = CanDac.from_config(CFG, channel=ch, threaded=True, poll_s=0.05, frames=frames,
                             heartbeat_timeout_s=5.0)
    try:
        drv.configure()
        _on_fifo(frames[1])  # configure's safe state (DISARM, zero)
        drv.arm()
        (cid, clear), = _on_fifo(frames[1])
        c_seq, cmd = P.unpack_command(clear)[1:]
        assert cid == P.ID_COMMAND and cmd == P.CMD_CLEAR_FAULT
        assert _on_fifo(frames[0]) == []  # the ARM waits for the loop
        dev, s, raw = drv.device_io(), D.init_drive_state(), np.zeros(5, np.int64)
        s[D.S_BIAS] = DP.bias_V
        for k in range(40):
            publish_params(drv.param_buf, s, k, raw)
            device_output(dev, drv.out_buf)
        got = _on_fifo(frames[0])
        assert got[0][0] == P.ID_COMMAND
        assert P.unpack_command(got[0][1])[1:] == ((c_seq + 1) & 0xF, P.CMD_ARM)
        seqs = [P.unpack_setpoint(d)[1] for i, d in got[1:]]
        assert [i for i, _ in got[1:]] == [P.ID_SETPOINT] * 4
        assert [P.seq_delta(b, a) for a, b in zip(seqs, seqs[1:], strict=False)] == [1, 1, 1]
        assert P.unpack_setpoint(got[1][1])[2][P.RAW_BIAS] == P.quantize(P.RAW_BIAS,
                                                                         DP.bias_V)
        drv.safe()
        publish_params(drv.param_buf, s, 49, raw)
        device_output(dev, drv.out_buf)
        assert CF.fifo_pending(frames[0]) == 0
        (c1, disarm), (c2, zero) = _on_fifo(frames[1])
        assert P.unpack_command(disarm)[1:] == ((c_seq + 2) & 0xF, P.CMD_DISARM)
        assert c2 == P.ID_SETPOINT and P.unpack_setpoint(zero)[1] == (seqs[-1] + 1) & 0xF
        assert P.unpack_setpoint(zero)[2] == (0, 0, 0, 0, 0)
    finally:
        drv.close()


@pytest.mark.rt
def test_failed_sends_from_the_loop_raise_the_error_word_and_the_drain_goes_to_error():
    """A bus nobody takes frames from (the FIFO full, as ENOBUFS on a socket): after
    ``tx_error_limit`` failed sends in a row the stage raises ERR_TX in both rings (the
    tick latches driver-error) and the drain moves the driver to ERROR."""
    ch = f"dac-{next(_chan)}"
    frames = (CF.fifo_new(4), *sim_frames()[1:])
    drv = CanDac.from_config(CFG, channel=ch, threaded=True, poll_s=0.01, frames=frames,
                             heartbeat_timeout_s=5.0)
    try:
        drv.configure().arm()
        dev, s, raw = drv.device_io(), D.init_drive_state(), np.zeros(5, np.int64)
        for k in range(10 * (4 + drv.tx_error_limit + 1)):
            publish_params(drv.param_buf, s, k, raw)
            device_output(dev, drv.out_buf)
        assert drv.out_buf[ring.H_DRIVER_ERROR] & P.ERR_TX
        assert drv.param_buf[ring.H_DRIVER_ERROR] & P.ERR_TX
        deadline = time.monotonic() + 2.0
        while drv.state is not S.ERROR and time.monotonic() < deadline:
            time.sleep(0.01)
        assert drv.state is S.ERROR and "sends failed" in drv.last_error
        assert drv.counters()["tx_failed"] >= drv.tx_error_limit
    finally:
        drv.close()


def test_the_can_backend_declares_the_host_pause_its_board_rides_through():
    """The board keeps the waveform until its watchdog: the tolerance is the watchdog,
    capped by what the controller was measured to survive."""
    from drivers.dac.can import CanDac

    assert CanDac(watchdog_s=0.005).host_pause_tolerance_s() == pytest.approx(0.005)
    assert CanDac(watchdog_s=0.5).host_pause_tolerance_s() == CanDac.PAUSE_SURVIVED_S

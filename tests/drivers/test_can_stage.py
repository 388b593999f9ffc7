"""The ``can`` backend's device stage on a real socket: the frames the loop writes with
libc's ``send`` are python-can's ``struct can_frame`` bytes, in order with the Python
side's, and a socket that cannot take them fails the send at once (never waits).

No CAN controller here: the stage writes to one end of a Unix datagram socketpair,
which takes one datagram per ``send`` exactly as a SocketCAN raw socket takes one frame
(the bus double below only owns that socket; it is python-can's ``BusABC``, not a CAN
device). A lab's own check on a real ``can0`` is ``hil-bench --io-loopback`` (docs/lab.md).
"""

from __future__ import annotations

import ctypes
import os
import socket
import time

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import ring
from drivers.dac.base import LifecycleState
from drivers.dac.can import CanDac
from drivers.dac.device_io import (
    DIO_ERRORS,
    DIO_KIND,
    DIO_TX,
    IO_CAN,
    TX_SOCKET,
    can_stage,
    device_output,
)
from drivers.dac.waveform import WS_BIAS, new_param_ring, publish_params
from tests.support.configs import wingbeat_config

CFG = wingbeat_config()


class SocketBus(can.BusABC):
    """python-can's bus interface over one socket, as SocketcanBus is (``.socket``;
    ``send`` writes the ``struct can_frame`` its own ``build_can_frame`` packs)."""

    def __init__(self, sock: socket.socket) -> None:
        self.socket = sock
        self.channel_info = "socketpair"
        super().__init__(channel="socketpair")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.socket.send(build_can_frame(msg))

    def _recv_internal(self, timeout: float | None):
        return None, False


def _send_fn() -> int:
    return int(ctypes.cast(ctypes.CDLL(None, use_errno=True).send, ctypes.c_void_p).value)


def _frames(peer: socket.socket) -> list[tuple[int, bytes]]:
    out = []
    peer.setblocking(False)
    while True:
        try:
            raw = peer.recv(64)
        except BlockingIOError:
            return out
        assert len(raw) == CF.CAN_FRAME_SIZE
        can_id, dlc, _flags, data = dissect_can_frame(raw)
        out.append((can_id, bytes(data[:dlc])))


def _publish(pring: np.ndarray, dev, out_buf: np.ndarray, ticks: int) -> None:
    s, raw = np.zeros(WS_BIAS + 1), np.zeros(5, np.int64)  # the waveform's words of a drive state
    s[WS_BIAS] = 100.0
    for k in range(ticks):
        publish_params(pring, s, k, raw)
        device_output(dev, out_buf)


def test_the_stage_writes_socketcan_frames_with_send():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        pring = new_param_ring(10)
        out_buf = ring.new_ring(3, 16, [0, 0, 0])
        pring[ring.H_ARMED] = out_buf[ring.H_ARMED] = 1
        dev = can_stage(pring, None, fd=a.fileno(), send_fn=_send_fn())
        assert dev.words[DIO_KIND] == IO_CAN and dev.words[DIO_TX] == TX_SOCKET
        _publish(pring, dev, out_buf, 30)
        got = _frames(b)
        assert [i for i, _ in got] == [P.ID_SETPOINT] * 3
        assert [P.unpack_setpoint(d)[1] for _, d in got] == [1, 2, 3]
        assert all(P.check_frame(i, d) for i, d in got)
        assert P.setpoint_values(P.unpack_setpoint(got[0][1])[2])[4] == 100.0
    finally:
        a.close()
        b.close()


def test_a_socket_that_cannot_take_the_frame_fails_the_send_and_never_waits():
    """MSG_DONTWAIT: a full transmit queue is a failed send (counted, then ERR_TX after
    ``fail_limit`` in a row), not a stalled tick; a closed socket fails the same way."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    pring = new_param_ring(1)
    out_buf = ring.new_ring(3, 16, [0, 0, 0])
    pring[ring.H_ARMED] = out_buf[ring.H_ARMED] = 1
    dev = can_stage(pring, None, fd=a.fileno(), send_fn=_send_fn(), fail_limit=3)
    try:
        t0 = time.monotonic()
        n = 0
        while not out_buf[ring.H_DRIVER_ERROR] & P.ERR_TX and n < 100_000:  # bounded
            _publish(pring, dev, out_buf, 1)
            n += 1
        assert out_buf[ring.H_DRIVER_ERROR] & P.ERR_TX and dev.words[DIO_ERRORS] >= 3
        assert time.monotonic() - t0 < 5.0  # nothing waited for the peer to read
    finally:
        a.close()
        b.close()
    pring[ring.H_DRIVER_ERROR] = out_buf[ring.H_DRIVER_ERROR] = 0
    dev.words[DIO_ERRORS] = 0
    _publish(pring, dev, out_buf, 3)  # the descriptor is closed now
    assert dev.words[DIO_ERRORS] == 3 and out_buf[ring.H_DRIVER_ERROR] & P.ERR_TX


@pytest.mark.rt
def test_the_backend_on_socketcan_shares_one_socket_between_python_and_the_loop():
    """``interface = "socketcan"``: the stage writes on the socket python-can opened, so
    the board sees one ordered stream -- CLEAR_FAULT (Python, at arm), ARM and the
    setpoints (the loop), DISARM and a zero setpoint (Python, at safe) -- with one
    COMMAND and one SETPOINT sequence across both writers."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    drv = CanDac.from_config(CFG, interface="socketcan", bus=SocketBus(a), threaded=True,
                             poll_s=0.05, heartbeat_timeout_s=60.0)
    try:
        drv.configure()
        _frames(b)  # configure's safe state
        drv.arm()
        _publish(drv.param_buf, drv.device_io(), drv.out_buf, 30)
        drv.safe()
        got = _frames(b)
        ids = [i for i, _ in got]
        assert ids == [P.ID_COMMAND, P.ID_COMMAND] + [P.ID_SETPOINT] * 3 + [
            P.ID_COMMAND, P.ID_SETPOINT]
        cmds = [P.unpack_command(d)[1:] for i, d in got if i == P.ID_COMMAND]
        assert [c for _, c in cmds] == [P.CMD_CLEAR_FAULT, P.CMD_ARM, P.CMD_DISARM]
        assert [P.seq_delta(s2, s1) for (s1, _), (s2, _) in zip(cmds, cmds[1:],
                                                                strict=False)] == [1, 1]
        sps = [P.unpack_setpoint(d)[1] for i, d in got if i == P.ID_SETPOINT]
        assert [P.seq_delta(s2, s1) for s1, s2 in zip(sps, sps[1:], strict=False)] == [1] * 3
        assert P.unpack_setpoint(got[-1][1])[2] == (0, 0, 0, 0, 0)
    finally:
        drv.close()
        a.close()
        b.close()
    assert drv.state is LifecycleState.FINALIZED


@pytest.mark.rt
@pytest.mark.parametrize("interface", ["pcan", "kvaser"])
def test_an_interface_the_loop_cannot_send_on_is_refused_at_configure(interface):
    drv = CanDac.from_config(CFG, interface=interface, bus=SocketBus(socket.socket(
        socket.AF_UNIX, socket.SOCK_DGRAM)), threaded=True)
    with pytest.raises(Exception, match="SocketCAN"):
        drv.configure()
    drv.close()


@pytest.mark.hardware
@pytest.mark.rt
@pytest.mark.skipif(not os.environ.get("HIL_CAN_CHANNEL"),
                    reason="HIL_CAN_CHANNEL names no SocketCAN interface (e.g. can0)")
def test_the_stage_sends_on_a_real_socketcan_interface():
    """On a lab machine with a CAN adapter: the loop's frames leave on ``can0`` (a
    second socket on the interface hears them, as every raw socket does)."""
    chan = os.environ["HIL_CAN_CHANNEL"]
    listener = can.Bus(interface="socketcan", channel=chan, receive_own_messages=True)
    drv = CanDac.from_config(CFG, interface="socketcan", channel=chan, threaded=True,
                             heartbeat_timeout_s=60.0)
    try:
        drv.configure().arm()
        _publish(drv.param_buf, drv.device_io(), drv.out_buf, 30)
        seen = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and len(seen) < 4:
            m = listener.recv(timeout=0.1)
            if m is not None and m.arbitration_id in (P.ID_COMMAND, P.ID_SETPOINT):
                seen.append(m.arbitration_id)
        assert P.ID_SETPOINT in seen
    finally:
        drv.close()
        listener.shutdown()

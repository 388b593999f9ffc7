"""The ``can`` DAC backend: waveform parameters to an amplifier board over python-can.

Classic CAN cannot carry 10 kHz samples (see :mod:`drivers.dac.can_protocol` for the
arithmetic), so this backend sends what the waveform is made of -- (V_amp, u_roll,
u_pitch, u_yaw, bias) -- at ``rate_hz`` (1 kHz) and the board synthesises the 10 kHz
drive. The tick never waits on Python:

* the compiled tick keeps writing DAC codes into ``out_buf`` (the base ring; nothing
  drains it here, it is lossy) and, once per tick after ``drive_tick``, calls
  ``drivers.dac.waveform.publish_params(param_buf, dstate, k, raw)``, which every
  ``every_ticks`` ticks publishes the drive state's waveform parameters, exactly, into
  this backend's parameter ring ``param_buf`` (same seqlock layout as
  :mod:`drivers.dac.ring`, 5 channels) -- the tick knows nothing of CAN;
* in real time the loop itself sends each new parameter sample as a SETPOINT frame,
  from its device stage (``drivers.dac.device_io``, ``IO_CAN``: compiled codec, libc
  ``send`` on the SocketCAN socket with ``MSG_DONTWAIT``, or the simulated bus's frame
  FIFO), and the ARM just before the first one: a board's 5 ms watchdog then hears the
  loop, never whether the interpreter ran a Python thread in time (a drain thread here
  once went unrun 29-238 ms on a busy 2-vCPU host and tripped it);
* the drain (:meth:`CanDac.poll`, on the backend's own thread in real time, called
  between kernel chunks in lockstep) reads the board's STATUS heartbeats and FAULT
  frames and the controller's error frames, and tells the board DISARM when the tick
  cut off; in lockstep it also sends the setpoints (the same quantisation,
  ``can_protocol.encode_setpoint``, and the hand codec, byte-identical to cantools on
  ``configs/amp_board.dbc``), so a lockstep run stays deterministic. It never blocks.

Errors: bus-off / tx-timeout / missing ACK error frames, ``tx_error_limit`` failed
sends in a row (``can.CanOperationError``: transmit buffer full, ENOBUFS, closed bus), a
failed receive, the board reporting FAULT or disarming itself, or no heartbeat for
``heartbeat_timeout_s`` while armed set ``can_protocol.ERR_*`` bits in the driver-health
word (``drivers.dac.ring.H_DRIVER_ERROR``) of both rings (read every tick by the safety
supervisor, as for any backend, so it cuts off with cause ``driver-error``), move the
driver to ERROR and run ``safe()``.
Safe state: both rings disarmed, a DISARM command and a zero setpoint (so a board that
misses the DISARM still drives nothing); a board that hears neither zeroes its outputs
on its own watchdog within ``watchdog_s``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import ring
from drivers.dac.base import BackendConfigError, DacCapabilities, DacDriver, LifecycleState
from drivers.dac.device_io import (
    DIO_ARM_PENDING,
    DIO_CMD_SEQ,
    DIO_CURSOR,
    DIO_FAIL_LIMIT,
    DIO_LAST_ERROR,
    DIO_LAST_SEND_NS,
    DIO_MAX_GAP_NS,
    DIO_SEQ,
    DIO_WRITES,
    DeviceIO,
    can_stage,
    device_counters,
    device_io_none,
)
from drivers.dac.waveform import PUB_ACTIVE, PUB_TARGET, new_param_ring, param_values
from hil.core.config import RigConfig, require, section, shipped
from hil.core.sched import RealtimeSetup

__all__ = ["CanConfig", "CanDac", "sim_frames"]

@dataclass(frozen=True)
class CanConfig:
    """The ``[can]`` table (host and board keys; also read by firmware_sim.can_board),
    with the tick period and the setpoint source the drive's update rule implies."""

    interface: str  # python-can interface; "socketcan" on a lab machine
    channel: str  # "can0" with socketcan; any name for virtual
    bitrate: int
    fd: bool
    rate_hz: float  # SETPOINT frames per second
    watchdog_s: float  # board: no valid setpoint this long => outputs zero, FAULT
    heartbeat_s: float  # board STATUS period
    heartbeat_timeout_s: float  # host: no STATUS this long while armed => driver error
    max_seq_gap: int  # board: accept a SEQ jump of up to this (frames lost)
    tx_error_limit: int  # host: consecutive failed sends => driver error
    bus_error_limit: int  # host: non-fatal error frames since arm => driver error
    poll_s: float  # drain thread period (real time)
    dt_s: float  # sim.dt_s
    setpoint_source: str  # "target" with drive.update = "smooth", else "active"

    @classmethod
    def from_config(cls, cfg: RigConfig) -> CanConfig:
        """From a full loaded config (``[can]``, ``sim.dt_s``, ``drive.update``).

        With the drive's ``smooth`` update rule the setpoints carry the drive's targets
        and the board's ramp does the smoothing (``drivers.dac.waveform.publish_params``); with
        the ``wingbeat`` rule the parameters in effect (they change at wingbeat
        boundaries). A missing key is a ``ConfigError`` naming it.
        """
        c = section(cfg, "can")
        smooth = require(cfg, "drive.update") == "smooth"
        return cls(
            interface=str(c["interface"]),
            channel=str(c["channel"]),
            bitrate=int(c["bitrate"]),
            fd=bool(c["fd"]),
            rate_hz=float(c["rate_hz"]),
            watchdog_s=float(c["watchdog_s"]),
            heartbeat_s=float(c["heartbeat_s"]),
            heartbeat_timeout_s=float(c["heartbeat_timeout_s"]),
            max_seq_gap=int(c["max_seq_gap"]),
            tx_error_limit=int(c["tx_error_limit"]),
            bus_error_limit=int(c["bus_error_limit"]),
            poll_s=float(c["poll_s"]),
            dt_s=float(require(cfg, "sim.dt_s")),
            setpoint_source="target" if smooth else "active",
        )

    @classmethod
    def shipped(cls) -> CanConfig:
        """The shipped defaults (configs/default.toml), for callers without a config."""
        return cls.from_config(shipped())


_sim_channels = itertools.count()  # sim_link: one virtual channel per simulated flight

# Linux SocketCAN error-frame classes (linux/can/error.h), as python-can reports them
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL_TX_PASSIVE = 0x20  # data[1] of a CRTL error frame


def sim_frames() -> tuple[np.ndarray, ...]:
    """The compiled bus of one simulated flight: frame FIFOs (host loop -> board, host
    Python -> board, board clock -> host, board Python -> host)."""
    return tuple(CF.fifo_new() for _ in range(4))


class _BusFault(Exception):
    """A condition of the bus or the board that the driver turns into ERROR."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


class CanDac(DacDriver):
    """DAC backend whose hardware is an amplifier board on a CAN bus (protocol in the DBC)."""

    name = "can"
    needs_voltage_path = True  # it carries the drive's waveform parameters
    sim_board = "firmware_sim.can_board:CanBoard"  # the board's firmware, simulated
    # the longest host pause the single loop flies through with the board holding its
    # last setpoint (measured, docs/can.md "Host pauses": stalls of 10-30 ms left the
    # hover's errors unchanged; a pose gap of 20 ms is the world-late bound's)
    PAUSE_SURVIVED_S = 0.02

    def __init__(
        self,
        capabilities: DacCapabilities | None = None,
        n_slots: int = 1024,
        config: CanConfig | None = None,
        threaded: bool = True,
        bus: can.BusABC | None = None,
        trace: bool = False,
        frames: tuple[np.ndarray, ...] | None = None,
        **overrides: Any,
    ) -> None:
        """``config`` (default: the shipped one, :meth:`CanConfig.shipped`) with
        ``overrides`` of its fields (``channel=``, ``poll_s=``, ...). ``frames``: a
        simulated bus's compiled link (four FIFOs, :meth:`sim_link`: the loop's and this
        side's frames to the board, the board clock's and its Python side's back) for
        the ``virtual`` interface in real time."""
        c = dataclasses.replace(config if config is not None else CanConfig.shipped(),
                                **overrides)
        self.config = c
        interface, channel, bitrate, fd = c.interface, c.channel, c.bitrate, c.fd
        rate_hz, dt_s, setpoint_source = c.rate_hz, c.dt_s, c.setpoint_source
        heartbeat_timeout_s, poll_s = c.heartbeat_timeout_s, c.poll_s
        tx_error_limit, bus_error_limit = c.tx_error_limit, c.bus_error_limit
        if interface == "udp_multicast":
            # it sends to a multicast group on the default interface, not loopback
            raise ValueError("can: interface 'udp_multicast' is not supported; use 'virtual'")
        every = int(round(1.0 / (float(rate_hz) * float(dt_s))))
        if every < 1:
            raise ValueError(f"can: rate_hz {rate_hz} above the tick rate {1.0 / dt_s}")
        self.interface, self.channel, self.bitrate, self.fd = interface, channel, bitrate, fd
        self.dt_s = float(dt_s)
        self.every_ticks = every
        self.rate_hz = 1.0 / (every * self.dt_s)
        self.hb_timeout_ticks = int(round(heartbeat_timeout_s / self.dt_s))
        self.tx_error_limit = int(tx_error_limit)
        self.bus_error_limit = int(bus_error_limit)
        self.poll_s = float(poll_s)
        self.threaded = bool(threaded)
        self._bus_arg = bus
        self.bus: can.BusABC | None = None
        if setpoint_source not in ("active", "target"):
            raise ValueError(f"can: setpoint_source must be 'active' or 'target', "
                             f"got {setpoint_source!r}")
        self.setpoint_source = setpoint_source
        self.param_buf = new_param_ring(
            every, source=PUB_TARGET if setpoint_source == "target" else PUB_ACTIVE)
        self._pcursor = ring.new_cursor()
        self._praw = np.zeros(P.N_RAW, np.int64)
        self._newest = np.zeros(P.N_RAW, np.int64)
        self._newest_values = param_values(self._newest)  # a float64 view of it
        self._sp_raw = np.zeros(P.N_RAW, np.int64)
        self._sp_seq = 0
        self._cmd_seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames = frames
        self._stage: DeviceIO | None = None  # real time: the loop's sending stage
        self._rx_slot = np.zeros(CF.FQ_N, np.int64)
        self.trace: list[tuple[int, int, int]] | None = [] if trace else None
        self._reset_counters()
        super().__init__(capabilities, n_slots=n_slots)

    # -- config --------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: RigConfig, **overrides: Any) -> CanDac:
        """From a full config: ``[dac]`` capabilities, ``[can]`` bus and rates; ``overrides``
        are constructor arguments (``threaded=``) or :class:`CanConfig` fields."""
        caps = DacCapabilities.from_section(section(cfg, "dac"))
        return cls(caps, n_slots=int(require(cfg, "dac.ring_slots")),
                   config=CanConfig.from_config(cfg), **overrides)

    @classmethod
    def check_config(cls, cfg: RigConfig) -> None:
        """The voltage path (as every parameter backend), and an interface on this machine."""
        super().check_config(cfg)
        if section(cfg, "can")["interface"] == "udp_multicast":
            raise BackendConfigError("can.interface", "udp_multicast is not supported (it "
                                     "leaves this machine); use virtual or socketcan")

    @classmethod
    def sim_link(cls, cfg: RigConfig) -> dict[str, Any]:
        """The bus channel of one simulated flight, for driver and board alike.

        On python-can's ``virtual`` interface every bus of a channel name in the process
        is connected, so each simulated flight gets a channel of its own; a real
        interface keeps the configured channel.
        """
        c = section(cfg, "can")
        chan = str(c["channel"])
        if c["interface"] != "virtual":
            return {"channel": chan}
        chan = f"{chan}-{os.getpid()}-{next(_sim_channels)}"
        # and the compiled frames the loop and the board's clock exchange in real time
        return {"channel": chan, "frames": sim_frames()}

    @classmethod
    def describe(cls, link: dict[str, Any]) -> str | None:
        """The human summary line of a flight's ``{"driver": .., "board": ..}`` counters."""
        d, b = link["driver"], link.get("board")
        if b is None:
            return (f"CAN        {d['sent']} setpoints sent; errors "
                    f"{', '.join(d['error']) or 'none'}")
        return (f"CAN        {d['sent']} setpoints sent, board {b['state']}: "
                f"{b['rx_ok']} ok, {sum(b['rejects'].values())} rejected, "
                f"{b['watchdog_trips']} watchdog trips; errors "
                f"{', '.join(d['error']) or 'none'}")

    def _reset_counters(self) -> None:
        self.sent = 0  # setpoint frames sent
        self.tx_failed = 0  # sends that raised
        self._tx_fail_run = 0
        self.bus_errors = 0  # non-fatal error frames
        self.status: P.Status | None = None
        self.board_faults: dict[str, int] = {}  # FAULT frames by name -> board's count
        self._status_tick = -(1 << 62)
        self._arm_tick = 0
        self._confirmed = False
        self.max_poll_gap_ns = 0  # real time: longest gap between drain steps while armed

    # -- observation ---------------------------------------------------------------
    @property
    def error(self) -> int:
        """The driver-health word: 0 healthy, else ``can_protocol.ERR_*`` bits."""
        return int(self.out_buf[ring.H_DRIVER_ERROR])

    def _now_tick(self) -> int:
        return int(max(self.out_buf[ring.H_LAST_TICK], self.param_buf[ring.H_LAST_TICK]))

    # -- hooks ---------------------------------------------------------------------
    def _on_configure(self) -> None:
        self.out_buf[ring.H_DRIVER_ERROR] = 0
        self.param_buf[ring.H_DRIVER_ERROR] = 0
        self._reset_counters()
        # the drain's encoder compiled (or loaded from the cache) now, not in its first send
        P.encode_setpoint(self._newest_values, self._sp_raw)
        if self._bus_arg is not None:
            self.bus = self._bus_arg
        else:
            self.bus = can.Bus(interface=self.interface, channel=self.channel,
                               bitrate=self.bitrate, fd=self.fd)
        if self.threaded:
            self._stage = self._build_stage()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="can-dac-drain", daemon=True)
            self._thread.start()

    def _build_stage(self) -> DeviceIO:
        """The loop's sending stage: the SocketCAN socket python-can opened (one socket,
        so the Python side's DISARM and the loop's setpoints keep their order), or the
        simulated bus's FIFO (a virtual bus with no simulated board gets one nobody
        reads: its sends fail once it is full, as on a bus with no receiver)."""
        limit = self.tx_error_limit
        if self.interface == "socketcan":
            import ctypes

            sock = getattr(self.bus, "socket", None)
            if sock is None:
                raise BackendConfigError("can.interface", "socketcan bus without a socket")
            send = ctypes.CDLL(None, use_errno=True).send
            addr = ctypes.cast(send, ctypes.c_void_p).value
            return can_stage(self.param_buf, None, fd=sock.fileno(), send_fn=int(addr),
                             fail_limit=limit)
        if self.interface != "virtual":
            raise BackendConfigError(
                "can.interface", f"{self.interface!r}: in real time the loop sends the "
                "setpoints itself, on a SocketCAN socket ('socketcan', which PEAK, Kvaser "
                "and most adapters offer on Linux) or on the simulated bus ('virtual')")
        fifo = self.frames[0] if self.frames is not None else CF.fifo_new()
        return can_stage(self.param_buf, fifo, fail_limit=limit)

    def device_io(self) -> DeviceIO:
        """Real time: the stage the loop sends its setpoints with (lockstep: none, the
        executive's ``poll`` sends them)."""
        if self._stage is None or self.state is LifecycleState.FINALIZED:
            return device_io_none()
        return self._stage

    def _on_arm(self) -> None:
        self._send_command(P.CMD_CLEAR_FAULT)
        st = self._stage
        if st is None:
            self._send_command(P.CMD_ARM)
        else:  # the loop sends ARM with its first setpoint; nothing stale before it
            w = st.words
            w[DIO_CURSOR] = self.param_buf[ring.H_WSEQ]
            w[DIO_LAST_SEND_NS] = 0
            w[DIO_ARM_PENDING] = 1
        self._arm_tick = self._now_tick()
        self._confirmed = False
        self.bus_errors = 0
        self._tx_fail_run = 0
        self._pcursor[0] = self.param_buf[ring.H_WSEQ]  # nothing stale from before arm
        self.param_buf[ring.H_ARMED] = 1

    def _on_safe(self) -> None:
        """Disarm the setpoint ring, then DISARM + a zero setpoint (signal-safe: no locks)."""
        if self._stage is not None:
            w = self._stage.words
            w[DIO_ARM_PENDING] = 0  # an ARM not yet sent never will be
            if w[DIO_LAST_SEND_NS] > 0:  # the silence the board heard up to this DISARM
                w[DIO_MAX_GAP_NS] = max(int(w[DIO_MAX_GAP_NS]),
                                        time.monotonic_ns() - int(w[DIO_LAST_SEND_NS]))
                w[DIO_LAST_SEND_NS] = 0
        self.param_buf[ring.H_ARMED] = 0
        ring.write_safe(self.param_buf, int(self.param_buf[ring.H_LAST_TICK]) + 1)
        if self.bus is None:
            return
        try:
            self._send_command(P.CMD_DISARM)
            self._send_setpoint(np.zeros(P.N_RAW, np.int64), -1)
        except can.CanError as exc:
            self._set_error(P.ERR_TX)
            if self.state is not LifecycleState.ERROR:
                raise
            # already failing: the board's watchdog zeroes its outputs
            self.last_error = f"{self.last_error}; safe: {type(exc).__name__}: {exc}"

    def _on_close(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None
        if self.bus is not None and self._bus_arg is None:
            self.bus.shutdown()
        self.bus = None  # the stage stays, for its counters; configure builds a new one

    def _fail(self, op: str, exc: BaseException) -> None:
        self._set_error(P.ERR_HOOK)
        super()._fail(op, exc)

    def reset(self) -> CanDac:
        """ERROR -> UNCONFIGURED: stop the drain, release the bus, clear the error word."""
        super().reset()
        self._on_close()
        self.out_buf[ring.H_DRIVER_ERROR] = 0
        self.param_buf[ring.H_DRIVER_ERROR] = 0
        return self

    # -- frames ----------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        if self.frames is not None and self._stage is not None:
            # the simulated bus: this side's frames keep their order with the loop's
            if not CF.fifo_push(self.frames[1], time.monotonic_ns(), can_id, len(data),
                                CF.bytes_word(data)):
                raise can.CanOperationError("simulated bus: the board's receive FIFO is full")
            return
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                          is_fd=self.fd)
        self.bus.send(msg, timeout=0)  # never wait: a full queue is an error, not a stall

    def _next_seq(self, attr: str, word: int) -> int:
        """The next 4-bit SEQ of a message: the stage's counter when the loop sends too
        (one stream per message to the board), else this side's own."""
        if self._stage is not None:
            w = self._stage.words
            w[word] = (int(w[word]) + 1) & 0xF
            return int(w[word])
        seq = (getattr(self, attr) + 1) & 0xF
        setattr(self, attr, seq)
        return seq

    def _send_command(self, cmd: int) -> None:
        self._send(P.ID_COMMAND, P.pack_command(self._next_seq("_cmd_seq", DIO_CMD_SEQ), cmd))

    def _send_setpoint(self, raw: np.ndarray, tick: int) -> None:
        self._sp_seq = self._next_seq("_sp_seq", DIO_SEQ)
        self._send(P.ID_SETPOINT, P.pack_setpoint(self._sp_seq, raw))
        if self.trace is not None:
            self.trace.append((self._sp_seq, tick, time.perf_counter_ns()))

    def _set_error(self, code: int) -> None:
        self.out_buf[ring.H_DRIVER_ERROR] |= code
        self.param_buf[ring.H_DRIVER_ERROR] |= code

    def _bus_fault(self, code: int, reason: str) -> None:
        """The error path: error word first (the tick sees it next tick), then ERROR + safe."""
        self._set_error(code)
        self.last_error = f"{P.ERR_NAMES.get(code, code)}: {reason}"
        self.state = LifecycleState.ERROR
        self.safe()

    def _on_rx(self, msg: can.Message, now: int) -> None:
        if msg.is_error_frame:
            cls = msg.arbitration_id & 0x1FFFFFFF
            if cls & CAN_ERR_BUSOFF:
                raise _BusFault(P.ERR_BUS_OFF, "controller is bus-off")
            if cls & (CAN_ERR_TX_TIMEOUT | CAN_ERR_ACK):
                raise _BusFault(P.ERR_BUS, f"error frame class 0x{cls:x} (tx timeout / no ACK)")
            if cls & CAN_ERR_CRTL and len(msg.data) > 1 and msg.data[1] & CAN_ERR_CRTL_TX_PASSIVE:
                raise _BusFault(P.ERR_BUS, "controller is error-passive on transmit")
            self.bus_errors += 1
            if self.bus_errors > self.bus_error_limit:
                raise _BusFault(P.ERR_BUS, f"{self.bus_errors} bus error frames since arm")
            return
        cid = msg.arbitration_id
        data = msg.data
        if cid == P.ID_STATUS:
            if len(data) != 8 or not P.check_frame(cid, data):
                return
            st = P.unpack_status(data)
            self.status = st
            self._status_tick = now
            if self.state is LifecycleState.ACTIVE:
                if st.state == P.ST_FAULT:
                    raise _BusFault(P.ERR_BOARD_FAULT,
                                    f"board reports FAULT (bits 0x{st.faults:x})")
                if st.state == P.ST_ARMED:
                    self._confirmed = True
                elif self._confirmed:
                    raise _BusFault(P.ERR_BOARD_FAULT, "board disarmed itself")
        elif cid == P.ID_FAULT:
            if len(data) != 8 or not P.check_frame(cid, data):
                return
            f = P.unpack_fault(data)
            self.board_faults[f.name] = f.count
            if f.code == P.BF_WATCHDOG and self.state is LifecycleState.ACTIVE:
                raise _BusFault(P.ERR_BOARD_FAULT, "board watchdog tripped")

    def clear_fault(self) -> bool:
        """Nothing to clear by hand: this backend clears its own ERR_* bits once the
        link has recovered (``reset``), and the board's fault is cleared by the
        CLEAR_FAULT it sends at every arm."""
        return False

    # -- the drain -------------------------------------------------------------------
    def poll(self) -> int:
        """One drain step: board frames in, the newest setpoint out. Returns frames sent.

        Never blocks (``recv(timeout=0)``, ``send(timeout=0)``). In real time the
        drain thread calls it every ``poll_s``; in lockstep (``threaded=False``) the
        executive calls it between kernel chunks, which keeps the run deterministic.
        """
        if self.bus is None or self.state in (LifecycleState.ERROR, LifecycleState.FINALIZED,
                                              LifecycleState.UNCONFIGURED):
            return 0
        now = self._now_tick()
        try:
            while True:
                msg = self.bus.recv(timeout=0)
                if msg is None:
                    break
                self._on_rx(msg, now)
            if self.frames is not None and self._stage is not None:
                self._receive_simulated(now)
            if self.state is not LifecycleState.ACTIVE:
                return 0
            if self._stage is not None and self.param_buf[ring.H_DRIVER_ERROR] & P.ERR_TX:
                w = self._stage.words
                raise _BusFault(P.ERR_TX, f"the loop's sends failed {int(w[DIO_FAIL_LIMIT])} "
                                          f"times in a row (last {int(w[DIO_LAST_ERROR])})")
            if self.out_buf[ring.H_ARMED] == 0 or self.param_buf[ring.H_ARMED] == 0:
                # the tick cut off (write_safe on its ring): tell the board now
                self.safe()
                return 0
            if not self._confirmed and now - self._arm_tick > self.hb_timeout_ticks:
                raise _BusFault(P.ERR_BOARD_LOST, "board did not confirm ARM")
            if self._confirmed and now - self._status_tick > self.hb_timeout_ticks:
                raise _BusFault(P.ERR_BOARD_LOST,
                                f"no heartbeat for {(now - self._status_tick) * self.dt_s:.3f} s")
            if self._stage is not None:  # the loop sends the setpoints
                return 0
            tick = -1
            while True:  # only the freshest setpoint is worth sending
                r = ring.ring_read(self.param_buf, self._pcursor, self._praw)
                if r < 0:
                    break
                tick = r
                self._newest[:] = self._praw
            if tick < 0:
                return 0
            P.encode_setpoint(self._newest_values, self._sp_raw)
            try:
                self._send_setpoint(self._sp_raw, tick)
            except can.CanOperationError as exc:
                self.tx_failed += 1
                self._tx_fail_run += 1
                if self._tx_fail_run >= self.tx_error_limit:
                    raise _BusFault(P.ERR_TX, f"{self._tx_fail_run} sends failed: {exc}") from exc
                return 0
            self._tx_fail_run = 0
            self.sent += 1
            return 1
        except _BusFault as f:
            self._bus_fault(f.code, str(f))
        except can.CanError as exc:
            self._bus_fault(P.ERR_BUS, f"{type(exc).__name__}: {exc}")
        return 0

    def _receive_simulated(self, now: int) -> None:
        """The simulated board's frames (its clock's and its Python side's FIFOs), in
        the order it sent them."""
        clock, py, slot = self.frames[2], self.frames[3], self._rx_slot
        while True:
            a, b = CF.fifo_head_arrival(clock), CF.fifo_head_arrival(py)
            if min(a, b) == CF.NONE_PENDING or not CF.fifo_pop(clock if a <= b else py,
                                                               np.inf, slot):
                return
            self._on_rx(can.Message(
                arbitration_id=int(slot[CF.FQ_ID]), is_extended_id=False,
                data=CF.word_bytes(int(slot[CF.FQ_WORD]), int(slot[CF.FQ_DLC]))), now)

    def _run(self) -> None:
        if self.thread_cpus or self.thread_fifo_priority:
            RealtimeSetup(cpus=self.thread_cpus,
                          fifo_priority=self.thread_fifo_priority or None).apply()
        # the longest time between two drain steps while armed: a host that does not
        # run this thread for the board's watchdog time trips it (a stall, measured)
        last = time.monotonic_ns()
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if self.state is LifecycleState.ACTIVE:
                self.max_poll_gap_ns = max(self.max_poll_gap_ns, now - last)
            last = now
            self.poll()
            if self.state in (LifecycleState.ERROR, LifecycleState.FINALIZED):
                return
            self._stop.wait(self.poll_s)

    def host_pause_tolerance_s(self) -> float:
        """The board synthesises the waveform from the last setpoint until its watchdog
        (``can.watchdog_s``) zeroes it: a host pause is ridden through for that long,
        up to what the controller survives (``PAUSE_SURVIVED_S``)."""
        return min(float(self.config.watchdog_s), self.PAUSE_SURVIVED_S)

    def counters(self) -> dict[str, Any]:
        """Drain and board-link counters (for the flight summary). ``stall_ms``: the
        longest silence the board heard while armed -- between two setpoints the loop
        sent, or (lockstep, no stage) between two drain steps."""
        st = self._stage
        stage = device_counters(st) if st is not None else None
        sent = int(st.words[DIO_WRITES]) if st is not None else self.sent
        return {
            "sent": sent, "tx_failed": self.tx_failed + (stage["errors"] if stage else 0),
            "bus_errors": self.bus_errors,
            "error": P.error_names(self.error), "last_error": self.last_error,
            "board_state": P.STATE_NAMES[self.status.state] if self.status else None,
            "board_rx_ok": self.status.rx_ok if self.status else None,
            "board_rx_reject": self.status.rx_reject if self.status else None,
            "board_faults": dict(self.board_faults),
            "setpoints_refused": int(self.param_buf[ring.H_REFUSED]),
            "max_poll_gap_ms": self.max_poll_gap_ns / 1e6,
            "max_send_gap_ms": stage["max_gap_ms"] if stage else None,
            "stall_ms": stage["max_gap_ms"] if stage else self.max_poll_gap_ns / 1e6,
        }

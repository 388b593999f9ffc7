"""Simulated amplifier board on the CAN bus: setpoint frames in, 10 kHz DAC codes out.

What the firmware does (protocol in ``configs/amp_board.dbc`` / ``drivers.dac.can_protocol``):

* validates every frame it receives -- DLC, CRC-8, sequence, ranges -- and counts the
  rejects per reason (``rejects``); a rejected frame changes nothing;
* SEQUENCE: a SETPOINT is accepted when ``(SEQ - last) mod 16`` is 1..``max_seq_gap``
  (gaps are counted in ``lost``); a repeat or an older frame is rejected; two
  consecutive in-order frames after a reject resynchronise; the first setpoint after
  ARM is accepted whatever its SEQ. A COMMAND whose SEQ repeats the last one is a
  replay and is rejected;
* RANGE: ``V_amp <= amp_max``, ``|u_roll|``, ``|u_pitch|``, ``|u_yaw|`` within the
  drive's clamps and ``bias <= V_b``, compared in the raw domain (see ``quantize``);
* synthesises the waveform (docs/drive_signals.md) with the one waveform function
  there is, ``drivers.dac.waveform.synth_sample``, which the runtime's
  ``hil.runtime.drive.drive_tick`` calls too (phase ``2 pi (k mod N)/N`` from its own sample
  counter, scaled by bias/V_b, per-sample slew limit, rails [0, bias], DAC codes
  through the amplifier gain); each new setpoint is reached linearly over
  ``interp_ticks`` samples (one setpoint period), so amplitude and offset never step
  inside a wingbeat; the bias additionally slews at most ``bias_slew_V_per_s``;
* WATCHDOG: armed and no valid setpoint for ``watchdog_s`` -> outputs to the safe codes
  at once (its ring is disarmed), FAULT latched until CLEAR_FAULT;
* reports a STATUS heartbeat every ``heartbeat_s`` and on every state change, and a
  FAULT frame when a fault latches or a frame is rejected (at most one per reason per
  heartbeat period, so a babbling host cannot make it flood the bus).

Its outputs are a ring in the layout of :mod:`drivers.dac.ring` (3 channels: bias,
left, right), so the loopback world's ``world_actuators`` reads it unchanged with
``ring_read``; pass a :class:`~drivers.dac.loopback.LoopbackEndpoint` to put it in shared
memory for a world in another process. One sample per board tick while armed; while not
armed the ring is disarmed and readers get the safe codes.

Two ways to run it: :meth:`CanBoard.step` / :meth:`CanBoard.step_until` (deterministic,
no threads: process what is on the bus, then synthesise samples -- for lockstep) and
:meth:`CanBoard.start` (its own compiled clock thread, paced by the monotonic clock -- for
real time; with ``frames`` that thread also takes the host loop's frames and sends the
heartbeats, ``firmware_sim.board_rx``). The compiled state and synthesis live in
``firmware_sim.board_core``, the clock in ``firmware_sim.board_clock``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Any

import can
import numpy as np

from drivers.dac import can_frames as CF
from drivers.dac import can_protocol as P
from drivers.dac import ring
from drivers.dac import waveform as WF
from drivers.dac.can import CanConfig
from drivers.dac.drive_signal import DriveParams
from drivers.dac.loopback import LoopbackEndpoint
from firmware_sim import board_rx as RX
from firmware_sim.board_clock import BoardLink, board_rt_loop
from firmware_sim.board_core import (
    B_ARMED,
    B_BIAS,
    B_CUR,
    B_K,
    B_LEN,
    B_REMAIN,
    B_SINCE,
    B_TGT,
    B_TRIPPED,
    B_VL,
    B_VR,
    BP_BIAS_SLEW_TICK,
    BP_INTERP,
    BP_LEN,
    BP_WD_TICKS,
    CMD_ARM_RT,
    CMD_DISARM_RT,
    MB_AIR,
    MB_AIR_VALUES,
    MB_ARRIVED,
    MB_CMD,
    MB_MAX_SKIP,
    MB_N,
    MB_SEQ,
    MB_SKIPPED,
    MB_STOP,
    MB_T0,
    MB_TRIPS,
    MB_VALUES,
    board_airborne,
    board_apply,
    board_synth,
)
from hil.core.config import RigConfig


def board_params(drive: DriveParams, watchdog_s: float, interp_ticks: int,
                 bias_slew_V_per_s: float | None = None) -> np.ndarray:
    """Board parameter array; the waveform constants are the drive synthesis's own."""
    p = np.zeros(BP_LEN)
    WF.pack_params(p, drive.period_ticks, drive.bias_V, drive.slew_V_per_s * drive.dt,
                   drive.gain, drive.dac_range_V, drive.dac_bits)
    if bias_slew_V_per_s is None:
        # twice the fastest ramp the drive commands (its ramp-down)
        bias_slew_V_per_s = 2.0 * drive.bias_V / drive.bias_ramp_down_s
    p[BP_BIAS_SLEW_TICK] = bias_slew_V_per_s * drive.dt
    p[BP_WD_TICKS] = max(1, round(watchdog_s / drive.dt))
    p[BP_INTERP] = max(1, int(interp_ticks))
    return p


class CanBoard:
    """The amplifier board's firmware on a python-can bus (virtual in tests and simulation)."""

    def __init__(
        self,
        drive: DriveParams,
        bus: can.BusABC | None = None,
        config: CanConfig | None = None,
        interp_ticks: int | None = None,
        bias_slew_V_per_s: float | None = None,
        out: LoopbackEndpoint | np.ndarray | None = None,
        n_slots: int = 1024,
        trace: bool = False,
        frames: tuple[np.ndarray, ...] | None = None,
        **overrides: Any,
    ) -> None:
        """``config`` (default: the shipped one, ``CanConfig.shipped()``) with ``overrides``
        of its fields (``channel=``, ``watchdog_s=``, ...); the board reads the bus keys,
        ``rate_hz``, ``watchdog_s``, ``heartbeat_s`` and ``max_seq_gap``. ``frames``: the
        compiled bus (``CanDac.sim_link``: FIFOs host loop -> board, host Python ->
        board, board clock -> host, board Python -> host): in real time its clock thread
        takes the host's frames in the order they were sent and sends the heartbeats,
        and this side's frames keep their order with those."""
        c = dataclasses.replace(config if config is not None else CanConfig.shipped(),
                                **overrides)
        interface, channel, rate_hz = c.interface, c.channel, c.rate_hz
        watchdog_s, heartbeat_s, max_seq_gap = c.watchdog_s, c.heartbeat_s, c.max_seq_gap
        if interface == "udp_multicast":
            raise ValueError("can_board: interface 'udp_multicast' is not supported")
        self.drive = drive
        self.dt = drive.dt
        every = max(1, int(round(1.0 / (rate_hz * drive.dt))))
        self.bp = board_params(drive, watchdog_s, interp_ticks or every, bias_slew_V_per_s)
        self.bs = np.zeros(B_LEN)
        self.hb_ticks = max(1, int(round(heartbeat_s / drive.dt)))
        self.max_seq_gap = int(max_seq_gap)
        self._own_bus = bus is None
        self.bus = bus if bus is not None else can.Bus(interface=interface, channel=channel)
        self.endpoint: LoopbackEndpoint | None = None
        if isinstance(out, LoopbackEndpoint):
            self.endpoint = out
            self.out_buf = out.buf
        elif out is not None:
            self.out_buf = out
        else:
            self.out_buf = ring.new_ring(3, n_slots, [0, 0, 0])
        self.out_buf[ring.H_ARMED] = 0
        # raw-domain range limits (monotone rounding: see can_protocol.quantize)
        self.raw_max = (
            P.quantize(P.RAW_VAMP, drive.amp_max_V),
            P.quantize(P.RAW_UR, drive.u_roll_max),
            P.quantize(P.RAW_UP, drive.u_pitch_max_V),
            P.quantize(P.RAW_UY, drive.u_yaw_max),
            P.quantize(P.RAW_BIAS, drive.bias_V),
        )
        self.state = P.ST_DISARMED
        self.faults = 0  # latched fault bits (code - 1)
        self.rejects = {name: 0 for name in P.FAULT_NAMES.values() if name != "watchdog"}
        self.trips = 0
        self.rx_ok = 0  # valid setpoints applied
        self.ignored = 0  # valid setpoints while not armed, foreign IDs, error frames
        self.lost = 0  # setpoints skipped (sequence gaps accepted)
        self.tx_failed = 0
        self.skipped = 0  # real time: samples a late thread did not synthesise (start())
        self.max_bus_gap_ns = 0  # real time: longest gap between bus-side steps while armed
        # the receive state, shared with the compiled path (firmware_sim.board_rx)
        self.rx = RX.rx_new(self.raw_max, self.max_seq_gap, self.hb_ticks)
        unused = np.zeros(1, np.int64)
        self.frames = frames
        down, host, up = frames[:3] if frames is not None else (unused, unused, unused)
        self.link = BoardLink(self.rx, down, host, up, np.zeros(CF.FQ_N, np.int64),
                              np.zeros(5, np.int64))
        self._seen = {"arms": 0, "disarms": 0, "clears": 0}
        self._rej_seen = np.zeros(8, np.int64)
        self._seq = 0
        self._fault_seq = 0
        self._next_hb = 0
        self._last_fault_k: dict[int, int] = {}
        self._codes = np.zeros(3, np.int64)
        self._vals = np.zeros(5)
        self.trace: list[tuple[int, int, int]] | None = [] if trace else None
        self._thread: threading.Thread | None = None
        self._rt_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.mb = np.zeros(MB_N)  # real-time mailbox (start())
        self._rt = False
        self._trips_seen = 0

    @classmethod
    def from_config(cls, cfg: RigConfig, **overrides: Any) -> CanBoard:
        """From a full config: the drive's waveform constants and the ``[can]`` section;
        ``overrides`` are constructor arguments (``out=``) or ``CanConfig`` fields."""
        return cls(DriveParams.from_config(cfg), config=CanConfig.from_config(cfg), **overrides)

    # -- observation ---------------------------------------------------------------
    @property
    def k(self) -> int:
        """Samples synthesised so far (the board's clock)."""
        return int(self.bs[B_K])

    def _rx_word(i: int):  # noqa: N805  (a property factory over self.rx)
        def get(self) -> int | None:
            v = int(self.rx[i])
            return None if v < 0 else v

        def put(self, v: int | None) -> None:
            self.rx[i] = -1 if v is None else int(v)

        return property(get, put)

    # the SEQ state both receive paths share (None: nothing yet)
    _sp_last = _rx_word(RX.RX_SP_LAST)
    _sp_cand = _rx_word(RX.RX_SP_CAND)
    _cmd_last = _rx_word(RX.RX_CMD_LAST)

    @property
    def bias_V(self) -> float:
        return float(self.bs[B_BIAS])

    @property
    def rx_reject(self) -> int:
        return sum(self.rejects.values())

    def _total(self, name: str) -> int:
        """A counter over both receive paths (Python's attribute + the compiled word)."""
        word = {"rx_ok": RX.RX_OK, "ignored": RX.RX_IGNORED, "lost": RX.RX_LOST}[name]
        return int(getattr(self, name)) + int(self.rx[word])

    def _rejects_total(self) -> dict[str, int]:
        out = dict(self.rejects)
        for code, name in P.FAULT_NAMES.items():
            if name in out:
                out[name] += int(self.rx[RX.RX_REJ + code])
        return out

    def setpoint(self) -> tuple[float, ...]:
        """The interpolated setpoint in use: (V_amp, u_roll, u_pitch, u_yaw, bias target)."""
        return tuple(float(x) for x in self.bs[B_CUR : B_CUR + 5])

    # -- bus out ---------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        if self.frames is not None and self._rt:  # in order with the clock's heartbeats
            if not CF.fifo_push(self.frames[3], time.monotonic_ns(), can_id, len(data),
                                CF.bytes_word(data)):
                self.tx_failed += 1
            return
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                          timeout=0)
        except can.CanError:
            self.tx_failed += 1  # the host notices the missing heartbeat

    def _status(self) -> None:
        self._seq = (self._seq + 1) & 0xF
        bias_raw = min(255, int(math.floor(self.bs[B_BIAS] / P.SETPOINT_SCALE[P.RAW_BIAS] + 0.5)))
        self._send(P.ID_STATUS, P.pack_status(self._seq, self.state, bias_raw, self.faults,
                                              self._total("rx_ok"),
                                              sum(self._rejects_total().values())))

    def _fault(self, code: int, detail: int, count: int) -> None:
        self.faults |= 1 << (code - 1)
        self.rx[RX.RX_FAULTS] = self.faults
        last = self._last_fault_k.get(code)
        if last is not None and self.k - last < self.hb_ticks and code != P.BF_WATCHDOG:
            return  # rate limit: one FAULT frame per reason per heartbeat period
        self._last_fault_k[code] = self.k
        self._fault_seq = (self._fault_seq + 1) & 0xF
        self._send(P.ID_FAULT, P.pack_fault(self._fault_seq, self.state, code, detail, count,
                                            self.k))

    def _reject(self, code: int, detail: int = 0) -> None:
        name = P.FAULT_NAMES[code]
        self.rejects[name] += 1
        self.rx[RX.RX_PY_REJ] += 1
        self._fault(code, detail, self._rejects_total()[name])

    # -- state machine ---------------------------------------------------------------
    def _set_state(self, st: int) -> None:
        if st != self.state:
            self.state = st
            self.rx[RX.RX_STATE] = st
            self._status()

    def _arm(self) -> None:
        if self._rt:  # the compiled loop owns the ring: it performs the ARM
            self._sp_last = None
            self._sp_cand = None
            self.mb[MB_CMD] = CMD_ARM_RT
            self._set_state(P.ST_ARMED)
            return
        bs = self.bs
        bs[B_ARMED] = 1.0
        bs[B_SINCE] = 0.0
        bs[B_REMAIN] = 0.0
        bs[B_CUR : B_CUR + 5] = 0.0
        bs[B_TGT : B_TGT + 5] = 0.0
        bs[B_BIAS] = 0.0
        bs[B_VL] = bs[B_VR] = 0.0
        self._sp_last = None
        self._sp_cand = None
        self.out_buf[ring.H_ARMED] = 1
        self._set_state(P.ST_ARMED)

    def _disarm(self, st: int) -> None:
        if self._rt:
            self.mb[MB_CMD] = CMD_DISARM_RT
            self._set_state(st)
            return
        self.bs[B_ARMED] = 0.0
        ring.write_safe(self.out_buf, self.k)
        self._set_state(st)

    def airborne_start(self, setpoint=None) -> None:
        """Simulation only: bias already at V_b (as lockstep presets the drive's S_BIAS).

        ``setpoint`` (V_amp, u_roll, u_pitch, u_yaw, bias), e.g. the prerolled drive's
        waveform parameters, quantised here as a SETPOINT frame carries them, is taken as
        already reached, so a flight that starts in the air does not ramp its amplitude
        up from zero first. Armed already: applied now; not yet (the host's loop sends
        the ARM with its first setpoint): applied by the ARM (``board_rx``).
        """
        mb = self.mb
        mb[MB_AIR] = 0.0
        if setpoint is not None:
            values = P.setpoint_values([P.quantize(i, float(x)) for i, x in enumerate(setpoint)])
            mb[MB_AIR_VALUES:MB_AIR_VALUES + 5] = values
            mb[MB_AIR] = 1.0
        if self.bs[B_ARMED] != 0.0 or self.state == P.ST_ARMED:
            board_airborne(self.bp, self.bs, mb)
            mb[MB_AIR] = 0.0
        elif setpoint is None:
            mb[MB_AIR_VALUES:MB_AIR_VALUES + 5] = 0.0

    # -- bus in ----------------------------------------------------------------------
    def _on_command(self, data: bytes | bytearray) -> None:
        if len(data) != P.DLC[P.ID_COMMAND]:
            self._reject(P.BF_LENGTH)
            return
        if not P.check_frame(P.ID_COMMAND, data):
            self._reject(P.BF_CHECKSUM)
            return
        _, seq, cmd = P.unpack_command(data)
        if self._cmd_last is not None and seq == self._cmd_last:
            self._reject(P.BF_SEQUENCE, seq)
            return
        self._cmd_last = seq
        if cmd == P.CMD_ARM:
            if self.state == P.ST_FAULT:
                self._reject(P.BF_COMMAND, cmd)  # arm refused while a fault is latched
            elif self.state != P.ST_ARMED:
                self._arm()
        elif cmd == P.CMD_DISARM:
            if self.state == P.ST_ARMED:
                self._disarm(P.ST_DISARMED)
        elif cmd == P.CMD_CLEAR_FAULT:
            if self.state == P.ST_FAULT:
                self.bs[B_TRIPPED] = 0.0
                self.faults = 0
                self._set_state(P.ST_DISARMED)
            else:
                self.faults = 0
        elif cmd != P.CMD_NOP:
            self._reject(P.BF_COMMAND, cmd)

    def _on_setpoint(self, data: bytes | bytearray) -> None:
        if len(data) != P.DLC[P.ID_SETPOINT]:
            self._reject(P.BF_LENGTH)
            return
        if not P.check_frame(P.ID_SETPOINT, data):
            self._reject(P.BF_CHECKSUM)
            return
        if self.state != P.ST_ARMED:
            self.ignored += 1
            return
        _, seq, raw = P.unpack_setpoint(data)
        last = self._sp_last
        if last is not None:
            d = P.seq_delta(seq, last)
            if 1 <= d <= self.max_seq_gap:
                self.lost += d - 1
            elif self._sp_cand is not None and P.seq_delta(seq, self._sp_cand) == 1:
                pass  # two consecutive in-order frames: resynchronise
            else:
                self._sp_cand = seq
                self._reject(P.BF_SEQUENCE, seq)
                return
        self._sp_last = seq
        self._sp_cand = None
        mx = self.raw_max
        if (raw[P.RAW_VAMP] > mx[0] or abs(raw[P.RAW_UR]) > mx[1] or abs(raw[P.RAW_UP]) > mx[2]
                or abs(raw[P.RAW_UY]) > mx[3] or raw[P.RAW_BIAS] > mx[4]):
            self._reject(P.BF_RANGE, seq)
            return
        v = self._vals
        for i in range(P.N_RAW):
            v[i] = raw[i] * P.SETPOINT_SCALE[i]
        if self._rt:  # hand it to the compiled loop (seqlock: odd while writing)
            mb = self.mb
            mb[MB_SEQ] += 1.0
            mb[MB_VALUES:MB_VALUES + 5] = v
            mb[MB_ARRIVED] = float(time.monotonic_ns())
            mb[MB_SEQ] += 1.0
        else:
            board_apply(self.bs, v, int(self.bp[BP_INTERP]))
        self.rx_ok += 1
        self.rx[RX.RX_PY_OK] += 1
        if self.trace is not None:
            self.trace.append((seq, self.k, time.perf_counter_ns()))

    def receive(self) -> int:
        """Process every frame waiting on the bus (never blocks); returns how many."""
        n = 0
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return n
            n += 1
            if msg.is_error_frame or msg.is_remote_frame:
                self.ignored += 1
            elif msg.arbitration_id == P.ID_SETPOINT:
                self._on_setpoint(msg.data)
            elif msg.arbitration_id == P.ID_COMMAND:
                self._on_command(msg.data)
            else:
                self.ignored += 1

    # -- stepping --------------------------------------------------------------------
    def step(self, n: int) -> None:
        """Deterministic: take the frames on the bus, then synthesise ``n`` samples.

        Heartbeats go out on the sample grid (every ``heartbeat_s``); frames sent after
        this call are seen by the next one, i.e. with one chunk of transport latency.
        """
        with self._lock:
            self.receive()
            done = 0
            while done < n:
                m = n - done
                to_hb = self._next_hb - self.k
                if to_hb <= 0:
                    self._status()
                    self._next_hb = self.k + self.hb_ticks
                    to_hb = self.hb_ticks
                m = min(m, to_hb)
                if board_synth(self.bp, self.bs, m, self.out_buf, self._codes):
                    self.trips += 1
                    self._fault(P.BF_WATCHDOG, 0, self.trips)
                    self._set_state(P.ST_FAULT)
                done += m

    def step_until(self, k: int) -> None:
        """Deterministic: process the bus, then synthesise samples up to (excluding) ``k``."""
        self.step(max(0, int(k) - self.k))

    def start(self, period_s: float = 5e-4, t0_ns: int | None = None,
              fifo_priority: int = 0, strategy: str = "sleep",
              cpus: list[int] | None = None, wait_t0: bool = False) -> None:
        """Real time: the firmware's clock on its own compiled ``nogil`` thread.

        Sample k is synthesised at ``t0_ns`` + k dt + dt/4 on CLOCK_MONOTONIC (between
        the runtime's tick and the world's read), one per tick, so a busy interpreter
        cannot leave holes in the 10 kHz output. A Python thread takes the frames off
        the bus every ``period_s`` (validation, sequence, range: as in lockstep) and
        hands each valid setpoint to the compiled loop through a seqlocked mailbox; it
        also sends the heartbeats and reports watchdog trips. ``fifo_priority`` > 0
        runs the compiled thread at SCHED_FIFO and the bus side one below it; ``cpus``
        pins both threads (off the runtime's CPU, hil.rig.placement). ``wait_t0``: the
        clock waits for :meth:`set_t0` (started before the loop picked its t0, so no
        thread is created once the outputs are armed).
        """
        if self._thread is not None:
            return
        from hil.core.pacing import strategy_code
        from hil.core.sched import RealtimeSetup

        self.warm()  # compiled before the clock starts (cheap when cached)
        self._stop.clear()
        self.mb[MB_STOP] = 0.0
        t0 = time.monotonic_ns() if t0_ns is None else int(t0_ns)
        period_ns = int(round(self.dt * 1e9))
        if wait_t0:  # set_t0, before or after this
            t0 = 0
        else:  # the board's clock: sample B_K is due at t0 + B_K * period
            self.bs[B_K] = float(max(self.bs[B_K], (time.monotonic_ns() - t0) // period_ns, 0))
        self._rt = True
        if self.frames is not None:  # heartbeats from the compiled clock from here on
            self.rx[RX.RX_HB_NEXT] = int(self.bs[B_K])
            self.rx[RX.RX_HB_ON] = 1
        code = strategy_code(strategy)
        vals = np.zeros(5)

        def run_rt() -> None:
            RealtimeSetup(cpus=cpus, fifo_priority=fifo_priority or None,
                          timer_slack_ns=1).apply()
            board_rt_loop(self.bp, self.bs, self.out_buf, self._codes, self.mb, vals, t0,
                          period_ns, code, 20_000, period_ns // 4, self.link)

        def run_bus() -> None:
            # below the synthesis, above ordinary threads: frames must reach the
            # mailbox within the watchdog time on a busy machine
            if cpus or fifo_priority > 1:
                RealtimeSetup(cpus=cpus, fifo_priority=fifo_priority - 1 if fifo_priority > 1
                              else None).apply()
            next_hb = time.monotonic()
            hb_s = self.hb_ticks * self.dt
            last = time.monotonic_ns()
            while not self._stop.is_set():
                t = time.monotonic_ns()
                if self.state == P.ST_ARMED:
                    self.max_bus_gap_ns = max(self.max_bus_gap_ns, t - last)
                last = t
                with self._lock:
                    self.receive()
                    self._sync_compiled()
                    now = time.monotonic()
                    if now >= next_hb and not self.rx[RX.RX_HB_ON]:
                        self._status()
                        next_hb = now + hb_s
                    trips = int(self.mb[MB_TRIPS])
                    if trips > self._trips_seen:
                        self._trips_seen = trips
                        self.trips += 1
                        self._fault(P.BF_WATCHDOG, 0, self.trips)
                        self._set_state(P.ST_FAULT)
                self._stop.wait(period_s)

        self._rt_thread = threading.Thread(target=run_rt, name="can-board-rt", daemon=True)
        self._rt_thread.start()
        self._thread = threading.Thread(target=run_bus, name="can-board-bus", daemon=True)
        self._thread.start()

    def set_t0(self, t0_ns: int) -> None:
        """The flight's t0, for a clock started with ``wait_t0`` (its first sample is due
        then)."""
        self.mb[MB_T0] = float(t0_ns)

    def _sync_compiled(self) -> None:
        """What the compiled receive path did since the last call, told in Python: the
        state (STATUS on a change) and a FAULT frame for each new kind of reject."""
        rx = self.rx
        for code in range(1, 8):
            n = int(rx[RX.RX_REJ + code])
            if n > self._rej_seen[code]:
                self._rej_seen[code] = n
                self._fault(code, int(rx[RX.RX_REJ_DETAIL + code]),
                            self._rejects_total()[P.FAULT_NAMES[code]])
        clears = int(rx[RX.RX_CLEARS])
        if clears > self._seen["clears"]:
            self._seen["clears"] = clears
            self.faults = 0
            rx[RX.RX_FAULTS] = 0
            if self.state == P.ST_FAULT and self.bs[B_TRIPPED] == 0.0:
                self._set_state(P.ST_DISARMED)
        moved = False
        for key, word in (("arms", RX.RX_ARMS), ("disarms", RX.RX_DISARMS)):
            n = int(rx[word])
            if n > self._seen[key]:
                self._seen[key] = n
                moved = True
        if moved:
            if self.bs[B_ARMED] != 0.0:
                self._set_state(P.ST_ARMED)
            elif self.state == P.ST_ARMED and self.bs[B_TRIPPED] == 0.0:
                self._set_state(P.ST_DISARMED)

    def warm(self, realtime: bool = True) -> None:
        """Compile (or load from the cache) the synthesis, and with ``realtime`` the
        real-time loop, before any clock starts."""
        board_synth(self.bp, self.bs.copy(), 0, ring.new_ring(3, 4, [0, 0, 0]),
                    self._codes.copy())
        if not realtime:
            return
        stop = np.zeros(MB_N)
        stop[MB_STOP] = 1.0
        board_rt_loop(self.bp, self.bs.copy(), ring.new_ring(3, 4, [0, 0, 0]),
                      self._codes.copy(), stop, np.zeros(5), 0, 100_000, 2, 0, 0, self.link)

    def stop(self) -> None:
        """Stop the real-time threads (outputs stay as they are; the ring is not touched)."""
        self._stop.set()
        self.mb[MB_STOP] = 1.0
        for th in (self._thread, self._rt_thread):
            if th is not None:
                th.join(timeout=1.0)
        self._thread = None
        self._rt_thread = None
        self._rt = False

    def close(self) -> None:
        """Power off: stop, outputs safe, release the bus."""
        self.stop()
        self.bs[B_ARMED] = 0.0
        ring.write_safe(self.out_buf, self.k)
        if self._own_bus:
            self.bus.shutdown()

    def counters(self) -> dict[str, Any]:
        """Frame accounting (for tests and the flight summary); ``stall_ms``: the
        longest time either thread was not run while armed."""
        synth_ms = float(self.mb[MB_MAX_SKIP]) * self.dt * 1e3
        return {"state": P.STATE_NAMES[self.state], "rx_ok": self._total("rx_ok"),
                "rejects": self._rejects_total(), "ignored": self._total("ignored"),
                "lost": self._total("lost"),
                "watchdog_trips": self.trips, "tx_failed": self.tx_failed, "k": self.k,
                "skipped": self.skipped + int(self.mb[MB_SKIPPED]),
                "max_bus_gap_ms": self.max_bus_gap_ns / 1e6, "max_synth_stall_ms": synth_ms,
                # with the compiled bus no frame waits for the bus thread: only the
                # clock thread's stall is silence the watchdog hears
                "stall_ms": synth_ms if self.frames is not None and self._rt
                else max(self.max_bus_gap_ns / 1e6, synth_ms)}

    def __enter__(self) -> CanBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

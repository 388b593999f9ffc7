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
:meth:`CanBoard.start` (its own thread, paced by the monotonic clock -- for real time).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Any

import can
import numpy as np
from numba import njit

from drivers.dac import can_protocol as P
from drivers.dac import ring
from drivers.dac import waveform as WF
from drivers.dac.can import CanConfig
from drivers.dac.drive_signal import DriveParams
from drivers.dac.loopback import LoopbackEndpoint
from drivers.dac.waveform import synth_sample
from hil.core.clock import monotonic_ns
from hil.core.fields import Layout
from hil.core.pacing import wait_until

# ---- board parameters (float64): the waveform's block (drivers.dac.waveform) first ----
BOARD_PARAMS = Layout("BP_", (
    *WF.WAVEFORM_TABLE,  # nper, vb, slew_tick, gain, dac_lo, dac_hi, code_max
    ("bias_slew_tick", 1),
    ("wd_ticks", 1),
    ("interp", 1),
))
BP_NPER = BOARD_PARAMS.NPER
BP_VB = BOARD_PARAMS.VB
BP_SLEW_TICK = BOARD_PARAMS.SLEW_TICK
BP_GAIN = BOARD_PARAMS.GAIN
BP_DAC_LO = BOARD_PARAMS.DAC_LO
BP_DAC_HI = BOARD_PARAMS.DAC_HI
BP_CODE_MAX = BOARD_PARAMS.CODE_MAX
BP_BIAS_SLEW_TICK = BOARD_PARAMS.BIAS_SLEW_TICK
BP_WD_TICKS = BOARD_PARAMS.WD_TICKS
BP_INTERP = BOARD_PARAMS.INTERP
BP_LEN = BOARD_PARAMS.size

# ---- board state (float64) ------------------------------------------------------------
BOARD_STATE = Layout("B_", (
    ("k", 1, "samples synthesised so far (the board's clock)"),
    ("armed", 1),
    ("since", 1, "samples since the last valid setpoint"),
    ("tripped", 1, "watchdog tripped (latched until CLEAR_FAULT)"),
    ("cur", 5, "V_amp, u_roll, u_pitch, u_yaw, bias (interpolated setpoint)"),
    ("tgt", 5, "the latest valid setpoint"),
    ("step", 5, "per-sample interpolation step"),
    ("remain", 1, "interpolation samples left"),
    ("vl", 1, "last left / right signal volts (slew limit)"),
    ("vr", 1),
    ("bias", 1, "bias volts actually output (slew-limited toward B_CUR + 4)"),
))
B_K = BOARD_STATE.K
B_ARMED = BOARD_STATE.ARMED
B_SINCE = BOARD_STATE.SINCE
B_TRIPPED = BOARD_STATE.TRIPPED
B_CUR = BOARD_STATE.CUR
B_TGT = BOARD_STATE.TGT
B_STEP = BOARD_STATE.STEP
B_REMAIN = BOARD_STATE.REMAIN
B_VL = BOARD_STATE.VL
B_VR = BOARD_STATE.VR
B_BIAS = BOARD_STATE.BIAS
B_LEN = BOARD_STATE.size


@njit(cache=True)
def board_apply(bs: np.ndarray, values: np.ndarray, interp: int) -> None:
    """A valid setpoint: ramp to ``values`` over ``interp`` samples, feed the watchdog."""
    for i in range(5):
        bs[B_TGT + i] = values[i]
        bs[B_STEP + i] = (values[i] - bs[B_CUR + i]) / interp
    bs[B_REMAIN] = interp
    bs[B_SINCE] = 0.0


@njit(cache=True)
def board_synth(bp: np.ndarray, bs: np.ndarray, n: int, out: np.ndarray,
                codes: np.ndarray) -> int:
    """Synthesise ``n`` samples into ring ``out``; returns 1 if the watchdog tripped.

    Each sample is ``drivers.dac.waveform.synth_sample`` -- the runtime's drive calls the
    same function -- at the board's own phase ``k mod N`` with the interpolated setpoint
    and the slew-limited bias; the clamp flags it returns have no one to go to here.
    """
    tripped = 0
    nper = np.int64(bp[WF.WF_NPER])
    db = bp[BP_BIAS_SLEW_TICK]
    for _ in range(n):
        k = np.int64(bs[B_K])
        bs[B_K] += 1.0
        if bs[B_ARMED] == 0.0:
            continue
        bs[B_SINCE] += 1.0
        if bs[B_SINCE] > bp[BP_WD_TICKS]:
            bs[B_TRIPPED] = 1.0
            bs[B_ARMED] = 0.0
            ring.write_safe(out, k)
            tripped = 1
            continue
        # setpoint interpolation
        if bs[B_REMAIN] > 0.0:
            bs[B_REMAIN] -= 1.0
            for i in range(5):
                if bs[B_REMAIN] > 0.0:
                    bs[B_CUR + i] += bs[B_STEP + i]
                else:
                    bs[B_CUR + i] = bs[B_TGT + i]
        b = bs[B_BIAS]
        bt = bs[B_CUR + 4]
        if bt > b + db:
            b += db
        elif bt < b - db:
            b -= db
        else:
            b = bt
        bs[B_BIAS] = b
        _, vl, vr, cb, cl, cr = synth_sample(bp, k % nper, b, bs[B_CUR], bs[B_CUR + 1],
                                             bs[B_CUR + 2], bs[B_CUR + 3], bs[B_VL], bs[B_VR])
        bs[B_VL] = vl
        bs[B_VR] = vr
        codes[WF.CH_BIAS] = cb
        codes[WF.CH_LEFT] = cl
        codes[WF.CH_RIGHT] = cr
        ring.dac_write(out, codes, k)
    return tripped


# ---- real-time mailbox (float64): Python (bus side) -> the compiled paced loop ---------
MAILBOX = Layout("MB_", (
    ("seq", 1, "seqlock: odd while the bus side writes the setpoint"),
    ("values", 5, "the latest valid setpoint"),
    ("cmd", 1, "command word: 1 arm, 2 disarm (the loop performs it and clears it)"),
    ("stop", 1),
    ("trips", 1, "loop: watchdog trips seen"),
    ("k", 1, "loop: samples synthesised"),
    ("skipped", 1, "loop: samples a late wake made late (caught up, as the firmware's "
                   "own clock made them)"),
    ("max_skip", 1, "loop: the most samples one late wake caught up (the thread's stall)"),
    ("arrived", 1, "CLOCK_MONOTONIC ns the bus side handed the latest setpoint over"),
), size=16)
MB_SEQ = MAILBOX.SEQ
MB_VALUES = MAILBOX.VALUES
MB_CMD = MAILBOX.CMD
MB_STOP = MAILBOX.STOP
MB_TRIPS = MAILBOX.TRIPS
MB_K = MAILBOX.K
MB_SKIPPED = MAILBOX.SKIPPED
MB_MAX_SKIP = MAILBOX.MAX_SKIP
MB_ARRIVED = MAILBOX.ARRIVED
MB_N = MAILBOX.size
CMD_NONE, CMD_ARM_RT, CMD_DISARM_RT = 0, 1, 2


@njit(cache=True)
def board_arm(bs: np.ndarray, out: np.ndarray) -> None:
    """ARM (the state half of ``CanBoard._arm``), done by whoever writes the ring."""
    bs[B_ARMED] = 1.0
    bs[B_SINCE] = 0.0
    bs[B_REMAIN] = 0.0
    for i in range(5):
        bs[B_CUR + i] = 0.0
        bs[B_TGT + i] = 0.0
    bs[B_BIAS] = 0.0
    bs[B_VL] = 0.0
    bs[B_VR] = 0.0
    out[ring.H_ARMED] = 1


@njit(cache=True, nogil=True)
def board_take_setpoint(bp: np.ndarray, bs: np.ndarray, mb: np.ndarray, vals: np.ndarray,
                        last_seq: float, by_ns: float) -> float:
    """The mailbox's setpoint, if new, complete (seqlock) and handed over by ``by_ns``:
    applied. Returns the sequence taken."""
    s1 = mb[MB_SEQ]
    if s1 != last_seq and np.int64(s1) % 2 == 0 and mb[MB_ARRIVED] <= by_ns:
        for i in range(5):
            vals[i] = mb[MB_VALUES + i]
        if mb[MB_SEQ] == s1:
            board_apply(bs, vals, np.int64(bp[BP_INTERP]))
            return s1
    return last_seq


@njit(cache=True, nogil=True)
def board_catch_up(bp: np.ndarray, bs: np.ndarray, out: np.ndarray, codes: np.ndarray,
                   mb: np.ndarray, vals: np.ndarray, last_seq: float, n: int, t0_ns: int,
                   period_ns: int, offset_ns: int) -> float:
    """The ``n`` samples a late wake missed, made now as the firmware made them on its
    own clock: from the setpoint it had, a setpoint handed over during the pause taking
    effect at the sample it arrived (``MB_ARRIVED``), the watchdog counting as the real
    board's (a host pause longer than it trips it). Returns the mailbox sequence taken."""
    for _ in range(n):
        k = np.int64(bs[B_K])
        last_seq = board_take_setpoint(bp, bs, mb, vals, last_seq,
                                       t0_ns + k * period_ns + offset_ns)
        if board_synth(bp, bs, 1, out, codes):
            mb[MB_TRIPS] += 1.0
    return last_seq


@njit(cache=True, nogil=True)
def board_rt_loop(bp: np.ndarray, bs: np.ndarray, out: np.ndarray, codes: np.ndarray,
                  mb: np.ndarray, vals: np.ndarray, t0_ns: int, period_ns: int,
                  strategy: int, margin_ns: int, offset_ns: int) -> int:
    """The board's firmware clock: one sample per tick, paced on CLOCK_MONOTONIC.

    Runs ``nogil`` on its own thread so the 10 kHz synthesis never waits for Python; the
    bus side hands it each valid setpoint through the seqlocked mailbox and its ARM /
    DISARM through the command word, so the output ring keeps a single writer. Sample k
    is made at t0 + k period + ``offset_ns`` (after the runtime's tick, before the
    world reads it). Returns samples synthesised.

    A real board's firmware has its own clock: a pause of the host does not stop its
    waveform. This thread runs on the host, so after a late wake it makes the samples
    the firmware would have made meanwhile (``board_catch_up``), and the world, which
    reads them by tick stamp, sees what hardware would have done across the pause.
    """
    last_seq = mb[MB_SEQ]
    n = 0
    nch = np.int64(out[ring.H_NCH])
    cap = (out.shape[0] - ring.HDR - nch) // (ring.SL_CODES + nch) - 1  # ring slots
    while mb[MB_STOP] == 0.0:
        k = np.int64(bs[B_K])
        late = (monotonic_ns() - t0_ns - offset_ns) // period_ns - k
        if late > 1:
            mb[MB_SKIPPED] += late
            if bs[B_ARMED] != 0.0:  # a stall the watchdog could see
                mb[MB_MAX_SKIP] = max(mb[MB_MAX_SKIP], late)
            if late > cap:  # older than the ring can hold: no reader can take them
                bs[B_K] += late - cap
                late = cap
            last_seq = board_catch_up(bp, bs, out, codes, mb, vals, last_seq, late, t0_ns,
                                      period_ns, offset_ns)
            n += late
            k = np.int64(bs[B_K])
        wait_until(t0_ns + k * period_ns + offset_ns, strategy, margin_ns)
        cmd = np.int64(mb[MB_CMD])
        if cmd == CMD_ARM_RT:
            board_arm(bs, out)
            mb[MB_CMD] = 0.0
        elif cmd == CMD_DISARM_RT:
            bs[B_ARMED] = 0.0
            ring.write_safe(out, k)
            mb[MB_CMD] = 0.0
        last_seq = board_take_setpoint(bp, bs, mb, vals, last_seq, np.inf)
        if board_synth(bp, bs, 1, out, codes):
            mb[MB_TRIPS] += 1.0
        n += 1
        mb[MB_K] = bs[B_K]
    return n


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
        **overrides: Any,
    ) -> None:
        """``config`` (default: the shipped one, ``CanConfig.shipped()``) with ``overrides``
        of its fields (``channel=``, ``watchdog_s=``, ...); the board reads the bus keys,
        ``rate_hz``, ``watchdog_s``, ``heartbeat_s`` and ``max_seq_gap``."""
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
        self._sp_last: int | None = None
        self._sp_cand: int | None = None
        self._cmd_last: int | None = None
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
    def from_config(cls, cfg: dict[str, Any], **overrides: Any) -> CanBoard:
        """From a full config: the drive's waveform constants and the ``[can]`` section;
        ``overrides`` are constructor arguments (``out=``) or ``CanConfig`` fields."""
        return cls(DriveParams.from_config(cfg), config=CanConfig.from_config(cfg), **overrides)

    # -- observation ---------------------------------------------------------------
    @property
    def k(self) -> int:
        """Samples synthesised so far (the board's clock)."""
        return int(self.bs[B_K])

    @property
    def bias_V(self) -> float:
        return float(self.bs[B_BIAS])

    @property
    def rx_reject(self) -> int:
        return sum(self.rejects.values())

    def setpoint(self) -> tuple[float, ...]:
        """The interpolated setpoint in use: (V_amp, u_roll, u_pitch, u_yaw, bias target)."""
        return tuple(float(x) for x in self.bs[B_CUR : B_CUR + 5])

    # -- bus out ---------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                          timeout=0)
        except can.CanError:
            self.tx_failed += 1  # the host notices the missing heartbeat

    def _status(self) -> None:
        self._seq = (self._seq + 1) & 0xF
        bias_raw = min(255, int(math.floor(self.bs[B_BIAS] / P.SETPOINT_SCALE[P.RAW_BIAS] + 0.5)))
        self._send(P.ID_STATUS, P.pack_status(self._seq, self.state, bias_raw, self.faults,
                                              self.rx_ok, self.rx_reject))

    def _fault(self, code: int, detail: int, count: int) -> None:
        self.faults |= 1 << (code - 1)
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
        self._fault(code, detail, self.rejects[name])

    # -- state machine ---------------------------------------------------------------
    def _set_state(self, st: int) -> None:
        if st != self.state:
            self.state = st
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
        up from zero first. Call after ARM.
        """
        self.bs[B_BIAS] = self.bp[WF.WF_VB]
        self.bs[B_CUR + 4] = self.bs[B_TGT + 4] = self.bp[WF.WF_VB]
        self.bs[B_VL] = self.bs[B_VR] = 0.5 * self.bp[WF.WF_VB]
        if setpoint is not None:
            values = P.setpoint_values([P.quantize(i, float(x)) for i, x in enumerate(setpoint)])
            for i in range(5):
                self.bs[B_CUR + i] = self.bs[B_TGT + i] = values[i]
            self.bs[B_REMAIN] = 0.0
            self.bs[B_SINCE] = 0.0
            self.bs[B_BIAS] = self.bs[B_CUR + 4]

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
              cpus: list[int] | None = None) -> None:
        """Real time: the firmware's clock on its own compiled ``nogil`` thread.

        Sample k is synthesised at ``t0_ns`` + k dt + dt/4 on CLOCK_MONOTONIC (between
        the runtime's tick and the world's read), one per tick, so a busy interpreter
        cannot leave holes in the 10 kHz output. A Python thread takes the frames off
        the bus every ``period_s`` (validation, sequence, range: as in lockstep) and
        hands each valid setpoint to the compiled loop through a seqlocked mailbox; it
        also sends the heartbeats and reports watchdog trips. ``fifo_priority`` > 0
        runs the compiled thread at SCHED_FIFO and the bus side one below it; ``cpus``
        pins both threads (off the runtime's CPU, hil.rig.placement).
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
        # the board's clock: sample B_K is due at t0 + B_K * period
        self.bs[B_K] = float(max(self.bs[B_K], (time.monotonic_ns() - t0) // period_ns, 0))
        self._rt = True
        code = strategy_code(strategy)
        vals = np.zeros(5)

        def run_rt() -> None:
            RealtimeSetup(cpus=cpus, fifo_priority=fifo_priority or None,
                          timer_slack_ns=1).apply()
            board_rt_loop(self.bp, self.bs, self.out_buf, self._codes, self.mb, vals, t0,
                          period_ns, code, 20_000, period_ns // 4)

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
                    now = time.monotonic()
                    if now >= next_hb:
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
                      self._codes.copy(), stop, np.zeros(5), 0, 100_000, 2, 0, 0)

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
        return {"state": P.STATE_NAMES[self.state], "rx_ok": self.rx_ok,
                "rejects": dict(self.rejects), "ignored": self.ignored, "lost": self.lost,
                "watchdog_trips": self.trips, "tx_failed": self.tx_failed, "k": self.k,
                "skipped": self.skipped + int(self.mb[MB_SKIPPED]),
                "max_bus_gap_ms": self.max_bus_gap_ns / 1e6, "max_synth_stall_ms": synth_ms,
                "stall_ms": max(self.max_bus_gap_ns / 1e6, synth_ms)}

    def __enter__(self) -> CanBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

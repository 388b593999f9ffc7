"""The real :class:`~hil.daemon.vehicle.Vehicle`: the 10 kHz daemon loop and its world.

``RigVehicle`` runs ``hil.rig.rig_loop.rig_loop`` on its own thread for the daemon's
whole life and, with ``world="loopback"``, the simulated world as its own process (the
robot sitting on the pad, on the ground). With ``world="lockstep"`` the loop steps the
simulated robot itself, on its own virtual time paced to the wall clock (PX4 SITL's
lockstep): the host's stalls delay robot and drive alike, so a ground station flies
the full physics on a machine that cannot hold 10 kHz. Commands from the MAVLink side
become requests the loop serves at its next tick boundary:

- arm / disarm: the DAC driver's lifecycle (outputs stay at the safe drive until a
  flight is commanded);
- takeoff, start_flight, land: a minimum-snap reference built here and swapped in
  (the loop shifts it to start at the current tick); after its end the reference
  holds its last point, so the robot hovers until the next command;
- hold: a constant reference at the point the current one has reached (the speed the
  reference had is the controller's to absorb: missions fly at centimetres a second);
- land ends at the floor: at touchdown (estimate within 4 mm of the floor, slow) the
  loop goes idle, the drive ramps down, the driver is made safe;
- kill: the kill word (cut-off in the next tick); reset: a re-arm request the loop
  refuses while the cause persists;
- parameters: a new config is packed into pending gain and limit arrays the loop
  copies at one tick boundary.

Every flight (takeoff to touchdown, or to a cut-off) is recorded by a crash-safe
``hil.core.recorder.Recorder`` fed from the loop's ring.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.dac.base import LifecycleState
from drivers.dac.ring import ERR_AMP_TRIPPED, H_DRIVER_ERROR
from hil.core import histogram
from hil.core.config import ConfigError, RigConfig, validate
from hil.core.pacing import SLEEP
from hil.core.recorder import C_HEAD, Recorder, flight_log_path
from hil.daemon import params as P
from hil.daemon.takeoff_watch import TakeoffWatch
from hil.rig.daemon_host import (
    D_ACKS,
    D_LOG_START,
    D_MODE,
    D_N,
    D_PARAMS_ROW,
    D_PARAMS_TICK,
    D_PEND_NSEG,
    D_REARM_RESULT,
    D_REQ_PARAMS,
    D_REQ_REARM,
    D_REQ_REF,
    MODE_FLY,
    MODE_IDLE,
    SN_CAUSE,
    SN_CUT_TICK,
    SN_DETAIL,
    SN_K,
    SN_LAST_POSE,
    SN_N,
    SN_OMEGA,
    SN_POS,
    SN_R,
    SN_REF,
    SN_SAT_FLAGS,
    SN_TET_NS,
    SN_VEL,
    DaemonHost,
    Pending,
    read_snapshot,
)
from hil.rig.loop_stages import Clock, Net, Pacing, Timing
from hil.rig.rig import RIG_WORLDS, START_DELAY_NS, Rig, RigError
from hil.rig.rig_loop import CTL_STOP, UNBOUNDED, Stages, new_loop_control, rig_loop
from hil.rig.world import WC_MAX_LATE
from hil.rig.world_watch import WW_LAG, WW_SUSTAINED, lag_summary, world_watch_rearm
from hil.runtime import flightlog
from hil.runtime.control.layout import CS_A_HAT, controller_params
from hil.runtime.flight import (
    BIAS_SETTLE_S,
    CLIMB_MIN_S,
    CLIMB_S_PER_M,
    Flight,
    FlightLimits,
    check_feasible,
    flight_from_dict,
)
from hil.runtime.safety import (
    CAUSE_NAMES,
    CAUSE_WORLD_LATE,
    KILL_OPERATOR,
    SI_KILL,
    TOUCHDOWN_VZ_M_S,
    TOUCHDOWN_Z_M,
    detail_name,
    safety_params,
)
from hil.runtime.tick import runtime_bundle

MAX_SEG = 16
SNAP_EVERY = 500  # 20 Hz telemetry
TRUTH_ROWS = 100_000  # the world's truth record: a ring of the newest 10 s


def _quat_euler(rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = rot.reshape(3, 3)
    w = math.sqrt(max(1e-12, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    q = np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                  (r[1, 0] - r[0, 1]) / (4 * w)])
    q /= np.linalg.norm(q)
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return q, np.array([roll, pitch, yaw])


class RigVehicle:
    """The executive as a Vehicle; ``start()`` it, ``close()`` it (every exit path)."""

    def __init__(self, cfg: RigConfig, world: str = "loopback", log_dir: str | Path = "flights",
                 pad: Sequence[float] = (0.0, 0.0, 0.0), max_hours: float = 4.0,
                 world_report: str | Path | None = None, progress=None) -> None:
        if world not in RIG_WORLDS:
            raise RigError(f"unknown world {world!r}; use {', '.join(RIG_WORLDS)}")
        self.progress = progress or (lambda m: None)
        # each flight's recorder hands its written rows here (the daemon's live scope)
        self.scope_tap: Callable[[np.ndarray, int], None] | None = None
        self.cfg = validate(cfg).replace({"sim.start": "ground", "sim.actuators": "volts"})
        self.world = world
        self.log_dir = Path(log_dir)
        self.pad = np.asarray(pad, np.float64)
        self.dt = float(self.cfg["sim"]["dt_s"])
        self.max_ticks = int(max_hours * 3600 / self.dt)
        self.values = P.initial_values(self.cfg)
        self._lock = threading.RLock()
        self._armed = False
        self._landing = False
        self._landed = True
        self._flight_name: str | None = None
        self._flight_k0 = 0
        self._flight_s = 0.0  # the current reference's length
        self._fresh_since_k: int | None = None  # tick the pose became fresh (sampled)
        self._rec: Recorder | None = None
        self.log_failed: str | None = None  # this flight's log failed (why), for SYS_STATUS
        self._thread: threading.Thread | None = None
        self._watch: threading.Thread | None = None
        self._closed = False
        self._world_late_at_close: float | None = None
        self.wc: np.ndarray | None = None  # the world process's control words, once up
        self.watch = None  # the loop's judge of the world process's lag (off but loopback)
        self._world_process = False  # a simulated world process: the world-late rule is on
        self._takeoff: TakeoffWatch | None = None  # the current take-off's judge
        self._sat_polls = [0, 0]  # watchdog polls while flying: [with the drive saturated, all]
        self._notices: deque[tuple[str, str]] = deque(maxlen=64)  # (level, text) to report
        self.errors: list[str] = []
        self.world_report = str(world_report) if world_report else None

    # ------------------------------------------------------------------ bring-up
    def _pad_flight(self) -> Flight:
        return flight_from_dict(self._pad_dict(), "pad")

    def start(self, ready_timeout_s: float = 180.0) -> RigVehicle:
        """Warm up, start the world and the loop; returns when the loop is running.

        The rig's lifecycle (``hil.rig.rig.Rig``): configure (driver, arrays, socket,
        the world's shared memory), this loop compiled, activate (the world started
        and ready, the pre-flight check), the loop thread started.
        """
        cfg = self.cfg
        # the daemon's loop publishes no waveform parameters: the loopback DAC even under a
        # backend with a simulated board (dac.backend "can")
        self.rig = Rig(cfg, self.world, progress=self.progress, sim_board=False,
                       world_report=self.world_report)
        self.rig.configure(self._pad_flight(), None, truth_rows=TRUTH_ROWS,
                           world_ticks=self.max_ticks, world_flight={
                               "flight_dict": self._pad_dict(), "flight_name": "pad"})
        self.drv = self.rig.driver
        r = self.r = self.rig.r
        # each flight may last safety.max_flight_s from its own start (D_K_START)
        r["sp"][:] = safety_params(cfg, self.dt, float(cfg["safety"]["max_flight_s"]))
        self.si = r["si"]
        self.dctl = np.zeros(D_N, np.int64)
        self.ctl = new_loop_control()  # the loop's own words (stop, progress)
        self.snap = np.zeros(SN_N)
        self.coef = np.zeros((MAX_SEG, 3, 10))
        self.knots = np.zeros(MAX_SEG + 1)
        self.pend_coef = np.zeros_like(self.coef)
        self.pend_knots = np.zeros_like(self.knots)
        self.pend_cp = r["cp"].copy()
        self.pend_sp = r["sp"].copy()
        self.rec_ring = np.zeros((int(cfg["recorder"]["ring_rows"]), flightlog.LOG_N))
        self.rec_ctr = np.zeros(3, np.int64)
        self.h_wake = histogram.hist_new()
        self.h_tet = histogram.hist_new()
        self.ov = self.rig.ov
        self.sock, self.allow = self.rig.sock, self.rig.allow
        self.period = int(round(self.dt * 1e9))
        self.wc = self.rig.wc if self.world == "loopback" else None
        self.watch = self.rig.world_watch()
        self.device = self.drv.device_io()  # a card the loop writes itself, or none
        self._world_process = self.world == "loopback"
        stop = new_loop_control()
        stop[CTL_STOP] = 1
        self._loop(stop, time.monotonic_ns() + START_DELAY_NS)  # compile (or load the cache)
        # measured with the world up and idle; refusing raises PreflightRefused (exit 2)
        self.rig.activate()
        self.plan = self.rig.plan
        self.rig.start_loop(lambda t0: self._loop(self.ctl, t0), "hil-daemon-loop",
                            on_error=lambda exc: self.errors.append(
                                f"loop: {type(exc).__name__}: {exc}"))
        self._thread = self.rig.thread
        deadline = time.monotonic() + ready_timeout_s
        while self.snap[SN_K] < 1 and time.monotonic() < deadline:
            if (code := self.rig.world_exited()) is not None:
                raise RigError(f"the world process exited (code {code})")
            time.sleep(0.01)
        self._watch = threading.Thread(target=self._watchdog, name="hil-daemon-watch",
                                       daemon=True)
        self._watch.start()
        return self

    def _pad_dict(self) -> dict[str, Any]:
        return {"waypoints_m": [self.pad.tolist()], "segment_times_s": [],
                "hover_before_s": 0.0, "hover_after_s": 1.0}

    def _loop(self, ctl: np.ndarray, t0: int) -> None:
        """The rig's loop, paced, with the daemon's host stage, until ``ctl[CTL_STOP]``."""
        r = self.r
        plan = getattr(self, "plan", None)
        r["si"] = self.si
        pace = Pacing(self.period, t0, plan.strategy_code if plan else SLEEP,
                      plan.margin_ns if plan else 0)
        net = world = None
        if self.sock is not None:  # poses from the socket
            net = Net(self.sock.fileno(), r["dgram"], np.zeros(16, np.uint8),
                      np.zeros(1, np.uint32), self.allow)
        else:  # lockstep: from the simulated robot the loop steps itself
            world = self.rig.lockstep
        host = DaemonHost(self.dctl, self.snap, SNAP_EVERY,
                          Pending(self.coef, self.knots, self.pend_coef, self.pend_knots,
                                  self.pend_cp, self.pend_sp),
                          self.rec_ring, self.rec_ctr, np.zeros(4))
        # the runtime does not know the true state: the logs' truth columns (pos, zaxis)
        # are NaN, never zeros that read as data (the world's truth stays the world's);
        # in lockstep the world is in the loop, and its plant's state is the truth
        truth = self.rig.lockstep_truth if world is not None else np.full(32, np.nan)
        clock = Clock(pace, Timing(self.h_wake, self.h_tet, histogram.hist_new(), self.ov,
                                   self.watch), self.device)
        rig_loop((0, UNBOUNDED, 0), ctl, runtime_bundle(r), (self.coef, self.knots, 0),
                 (np.zeros((1, flightlog.LOG_N)), truth),
                 *Stages(clock=clock, net=net, world=world, host=host))

    # ------------------------------------------------------------------ internals
    def _snap(self) -> np.ndarray:
        s = read_snapshot(self.snap)
        return s if s is not None else self.snap.copy()

    def _request(self, word: int, timeout_s: float = 0.5) -> bool:
        """Raise a request flag and wait (briefly) until the loop served it."""
        acks = int(self.dctl[D_ACKS])
        self.dctl[word] = 1
        deadline = time.monotonic() + timeout_s
        while self.dctl[D_ACKS] == acks and time.monotonic() < deadline:
            time.sleep(0.0002)
        return self.dctl[D_ACKS] != acks

    def _swap_reference(self, flight: Flight) -> bool:
        nseg = flight.coef.shape[0]
        if nseg > MAX_SEG:
            raise ValueError(f"flight has {nseg} segments; at most {MAX_SEG}")
        self.pend_coef[:nseg] = flight.coef
        self.pend_knots[:nseg + 1] = flight.knots
        self.dctl[D_PEND_NSEG] = nseg
        served = self._request(D_REQ_REF)
        self._flight_s = float(flight.duration_s)
        return served

    def _flight_from(self, name: str, a: np.ndarray, b: np.ndarray, seg_s: float,
                     before: float = 0.0, after: float = 0.5) -> Flight:
        pts = [a.tolist(), b.tolist()]
        return flight_from_dict({"waypoints_m": pts, "segment_times_s": [seg_s],
                                 "hover_before_s": before, "hover_after_s": after}, name)

    def _open_recorder(self, name: str, start: int) -> None:
        """A new flight file fed from the loop's ring from ring index ``start`` (the
        loop's ``D_LOG_START`` for the flight's reference): the rows before it (a
        cut-off's latched ticks after its file closed) belong to no file."""
        self._close_recorder()
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.log_failed = None
        rec = self.cfg["recorder"]
        self._rec = Recorder(flight_log_path(self.log_dir, name), flightlog.LOG_N,
                             dtype=flightlog.LOG_DTYPE, ring=self.rec_ring, ctr=self.rec_ctr,
                             start=start, flush_s=float(rec["flush_s"]),
                             fsync=bool(rec["fsync"]),
                             meta={"flight": name, "robot": self.cfg["robot"]["name"]},
                             tap=self.scope_tap)

    def _close_recorder(self) -> None:
        """Close the flight's file; ``_rec`` is None only once it is closed and
        ``last_log`` names it (the watchdog thread and close() may both get here: the
        lock makes it once)."""
        with self._lock:
            rec = self._rec
            if rec is not None:
                with contextlib.suppress(Exception):
                    rec.meta.update(self._flight_figures())
                with contextlib.suppress(Exception):
                    rec.close()
                self.last_log = rec.path
                self._rec = None

    def _go_idle(self) -> None:
        self.dctl[D_MODE] = MODE_IDLE
        self._flight_name = None

    def _watchdog(self) -> None:
        """Touchdown after a landing; flight logs closed after a cut-off; the take-off's
        verdict."""
        while not self._closed:
            time.sleep(0.01)
            with self._lock:
                s = self._snap()
                self._judge_takeoff(s)
                if self._landing and s[SN_POS + 2] < TOUCHDOWN_Z_M \
                        and abs(s[SN_VEL + 2]) < TOUCHDOWN_VZ_M_S \
                        and s[SN_REF + 2] <= 1e-6:
                    self._go_idle()  # the drive ramps down: cut at touchdown
                    time.sleep(0.06)
                    self.drv.safe()
                    self._armed = False
                    self._landing = False
                    self._close_recorder()
                    # landed only with the flight's file complete: a ground station that
                    # sees ON_GROUND may take the file
                    self._landed = True
                elif s[SN_CAUSE] != 0 and self._rec is not None:
                    time.sleep(0.06)
                    self._close_recorder()
            self._judge_recorder()

    def _judge_recorder(self) -> None:
        """A flight log whose writer failed (a full disk): an ERROR notice once, the
        LOGGING health bit down until the next flight's file, and a landing where
        ``recorder.on_failure`` asks for one. The file itself says failed in its header."""
        rec = self._rec
        if rec is None or rec.failed is None or self.log_failed is not None:
            return
        self.log_failed = rec.failed
        land = self.cfg["recorder"]["on_failure"] == "land"
        then = "landing (recorder.on_failure)" if land else "the flight goes on unrecorded"
        self._notice("error", f"flight log {rec.path.name} failed after {rec.rows_written} "
                              f"rows: {rec.failed}; {then}")
        if land and not self._landing:
            self.land()

    def _judge_takeoff(self, s: np.ndarray) -> None:
        """The take-off's verdict, reported once (reached, or failed with the figures)."""
        if self.dctl[D_MODE] == MODE_FLY:
            self._sat_polls[0] += int(s[SN_SAT_FLAGS] != 0)
            self._sat_polls[1] += 1
        w = self._takeoff
        if w is None or w.state != "climbing":
            return
        if s[SN_CAUSE] != 0:
            w.end()  # the cut-off is reported as one, with its figures
            return
        got = w.update(int(s[SN_K]), float(s[SN_POS + 2]))
        if got == "reached":
            self._notice("info", f"take-off: at {w.altitude_m:.3f} m {w.reached_s:.2f} s after "
                                 "the command")
        elif got == "failed":
            self._notice("error", f"take-off to {w.altitude_m:.3f} m failed: {w.why}; "
                                  f"{self._figures()}")

    def _notice(self, level: str, text: str) -> None:
        self._notices.append((level, text))
        self.progress(text)

    def notices(self) -> list[tuple[str, str]]:
        """What the rig found out by itself since the last call ((level, text): level
        "info", "warning" or "error"), for the ground station's STATUSTEXT."""
        out = []
        while self._notices:
            out.append(self._notices.popleft())
        return out

    def _figures(self) -> str:
        """The figures that tell a machine's stall from a fault of ours, in one line."""
        from hil.core.overload import overload_summary

        ov = overload_summary(self.ov)
        wake = histogram.summary(self.h_wake)
        parts = []
        lag = self._lag()
        if lag is not None:
            parts.append(f"world {lag['lag_ms']:.1f} ms behind the wall clock (max "
                         f"{lag['max_ms']:.1f} ms this flight)")
        worst_wake_ms = (wake.get("max") or 0.0) / 1e3
        parts.append(f"loop: longest DAC hold {ov['max_hold_ms']:.1f} ms, {ov['overruns']} "
                     f"overruns, worst wake since start {worst_wake_ms:.1f} ms late")
        sat, polls = self._sat_polls
        if polls:
            parts.append(f"drive saturated {100.0 * sat / polls:.0f}% of the flight")
        cs = self.r["cs"]
        parts.append(f"T_o_hat {cs[CS_A_HAT]:+.3f} m/s^2")
        return "; ".join(parts)

    def cutoff_figures(self) -> str:
        """The latched cut-off's detail and the figures, for its STATUSTEXT ("" if none)."""
        s = self._snap()
        c = int(s[SN_CAUSE])
        if c == 0:
            return ""
        detail = detail_name(c, int(s[SN_DETAIL]))
        return (f"{detail}; " if detail else "") + self._figures()

    def _flight_figures(self) -> dict[str, Any]:
        """What the flight file's sidecar keeps of how the flight went (hil-log shows it)."""
        from hil.core.overload import overload_summary

        s = self._snap()
        c = int(s[SN_CAUSE])
        out: dict[str, Any] = {
            "world_lag": self._lag(),
            "overload": {k: v for k, v in overload_summary(self.ov).items()
                         if k in ("max_hold_ms", "overruns", "skipped", "max_late_us")},
            "drive_saturated_fraction": (self._sat_polls[0] / self._sat_polls[1]
                                         if self._sat_polls[1] else None)}
        if c != 0:
            out["cutoff"] = {"cause": CAUSE_NAMES[c], "t_s": float(s[SN_CUT_TICK]) * self.dt,
                             "detail": detail_name(c, int(s[SN_DETAIL])),
                             "figures": self._figures()}
        if self._takeoff is not None:
            out["takeoff"] = self._takeoff.as_dict()
            if self._takeoff.state == "failed":
                out["takeoff"]["figures"] = self._figures()
        return out

    # ------------------------------------------------------------------ Vehicle
    def pose_fresh(self) -> bool:
        s = self._snap()
        stale = self.cfg["safety"]["stale_pose_s"] / self.dt
        fresh = bool(s[SN_K] > 0 and (s[SN_K] - s[SN_LAST_POSE]) <= stale
                     and s[SN_LAST_POSE] > 0)
        # sampled at the callers' rate (the endpoint polls at 100 Hz): a gap shorter
        # than that between two samples is the stale-pose cut-off's to see, not this
        if not fresh:
            self._fresh_since_k = None
        elif self._fresh_since_k is None:
            self._fresh_since_k = int(s[SN_K])
        return fresh

    def telemetry(self) -> dict[str, Any]:
        s = self._snap()
        q, eul = _quat_euler(s[SN_R:SN_R + 9])
        k = int(s[SN_K])
        fresh = self.pose_fresh()
        since = self._fresh_since_k
        flight_t = (k - self._flight_k0) * self.dt if self._flight_name else 0.0
        return {"t": k * self.dt, "pos": s[SN_POS:SN_POS + 3].copy(),
                "vel": s[SN_VEL:SN_VEL + 3].copy(), "quat": q, "euler": eul,
                "rates": s[SN_OMEGA:SN_OMEGA + 3].copy(), "ref": s[SN_REF:SN_REF + 3].copy(),
                "armed": self._armed, "landed": self._landed, "pose_fresh": fresh,
                "pose_fresh_s": (k - since) * self.dt if fresh and since is not None else 0.0,
                "flight": self._flight_name, "flight_t": flight_t,
                "flight_done": bool(self._flight_name) and not self._landing
                and flight_t >= self._flight_s,
                "load": float(s[SN_TET_NS]) / self.period,
                "world_lag_ms": (int(self.watch.state[WW_LAG]) / 1e6 if self._world_process
                                 else None),
                "world_keeps_up": self.world_keeps_up(),
                "log_ok": self.log_failed is None,
                "takeoff": self._takeoff.state if self._takeoff is not None else None}

    def _lag(self) -> dict[str, Any] | None:
        """The world-late judge's figures (None without a world process)."""
        return lag_summary(self.watch.state, self.dt) if self._world_process else None

    def world_keeps_up(self) -> bool | None:
        """The simulated world is within the sustained-lag bound now (None: no world
        process; the lockstep world and a real robot never fall behind)."""
        if not self._world_process:
            return None
        st = self.watch.state
        return bool(st[WW_LAG] <= st[WW_SUSTAINED])

    def _driver_fault(self) -> str | None:
        """What the DAC driver's health word says, or None when it is clear."""
        err = int(self.drv.out_buf[H_DRIVER_ERROR])
        if err == 0:
            return None
        if err & ERR_AMP_TRIPPED:
            return ("the amplifier's watchdog tripped again at once (no DAC update for "
                    f"{self.cfg['amplifier']['watchdog_timeout_s'] * 1e3:.0f} ms): is the "
                    "loop starved?")
        return f"the DAC driver reports a fault (error word 0x{err:x})"

    def arm(self) -> tuple[bool, str]:
        with self._lock:
            if self.cutoff() is not None:
                return False, f"cut off ({self.cutoff()[0]})"
            # a trip while idle (nothing driven; a stall of the loop starved the board)
            # is reset by the arm, and the arm says so
            amp = self._clear_amp_fault()
            if (fault := self._driver_fault()) is not None:
                return False, fault
            if not self.pose_fresh():
                return False, "pose stale"
            if self._armed:
                return False, "already armed"
            if self.drv.state is not LifecycleState.INACTIVE:
                self.drv.safe()
            self.drv.arm()
            self._armed = True
            return True, ("armed; the amplifier's watchdog trip (latched while idle) was reset"
                          if amp else "armed")

    def disarm(self) -> tuple[bool, str]:
        with self._lock:
            s = self._snap()
            if self.dctl[D_MODE] == MODE_FLY and s[SN_POS + 2] > 0.005:
                return False, f"airborne (z = {s[SN_POS + 2]:.3f} m)"
            self._go_idle()
            self.drv.safe()
            self._armed = False
            self._close_recorder()
            if self._clear_amp_fault():
                return True, "disarmed; the amplifier's latched fault was reset"
            return True, "disarmed"

    def _clear_amp_fault(self) -> bool:
        """The operator's reset of a latched amplifier trip, through the driver (never
        silently: the caller says so). Waits for the board to clear its latch."""
        if not int(self.drv.out_buf[H_DRIVER_ERROR]) & ERR_AMP_TRIPPED:
            return False
        self.drv.clear_fault()
        time.sleep(max(0.002, 4 * self.dt))  # the board sees it within a few ticks
        return True

    def kill(self) -> tuple[bool, str]:
        self.si[SI_KILL] = KILL_OPERATOR
        with self._lock:
            self._armed = False
            self._landing = False
        return True, "killed"

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        with self._lock:
            if not self._armed:
                return False, "not armed"
            if (fault := self._driver_fault()) is not None:
                # tripped since the arm (a stall starved the board while armed on the pad):
                # the first flying tick would cut off for it; disarm resets it
                return False, f"{fault}; disarm to reset it"
            top = float(self.cfg["safety"]["volume_max_m"][2])
            low = 2.0 * TOUCHDOWN_Z_M  # below it a hover reads as landed: no take-off
            if not (math.isfinite(altitude_m) and low <= altitude_m < top):
                return False, (f"altitude {altitude_m:.4g} m outside [{low:g}, {top:g}) m "
                               f"(twice the touchdown height up to the geofence's top)")
            s = self._snap()
            a = s[SN_POS:SN_POS + 3].copy()
            b = np.array([a[0], a[1], altitude_m])
            seg = max(CLIMB_MIN_S, CLIMB_S_PER_M * abs(altitude_m - a[2]))
            a[2] = max(a[2], 0.0)
            fl = self._flight_from("takeoff", a, b, seg, before=BIAS_SETTLE_S)
            try:  # the flight rules every flight file meets (speed, tilt, thrust, volume)
                check_feasible(fl, FlightLimits.from_config(self.cfg))
            except ValueError as exc:
                return False, f"take-off to {altitude_m:.4g} m refused: {exc}"
            # the previous file is complete before the new reference is taken, and the new
            # file starts at the ring row the loop marks with it: each file holds exactly
            # its own flight, whatever the previous one left in the ring
            self._close_recorder()
            if self.wc is not None:
                self.wc[WC_MAX_LATE] = 0  # the world's lateness is judged per flight
            if self.watch is not None:
                world_watch_rearm(self.watch.state)
            self._sat_polls = [0, 0]
            served = self._swap_reference(fl)
            self._open_recorder("takeoff", int(self.dctl[D_LOG_START]) if served
                                else int(self.rec_ctr[C_HEAD]))
            self._flight_k0 = int(self._snap()[SN_K])
            self._takeoff = TakeoffWatch(altitude_m, float(s[SN_POS + 2]), self._flight_k0,
                                         self.dt, BIAS_SETTLE_S, seg)
            self._flight_name = "takeoff"
            self.dctl[D_MODE] = MODE_FLY
            self._landed = False
            self._landing = False
            return True, "taking off"

    def land(self) -> tuple[bool, str]:
        with self._lock:
            if not self._armed or self.dctl[D_MODE] != MODE_FLY:
                return False, "not flying"
            s = self._snap()
            a = s[SN_POS:SN_POS + 3].copy()
            a[2] = max(a[2], 0.0)  # on the floor the estimate may read a little below it
            speed = float(self.values["LND_SPEED"])
            seg = max(0.5, a[2] / max(speed, 1e-3))
            fl = self._flight_from("land", a, np.array([a[0], a[1], 0.0]), seg, after=2.0)
            self._end_takeoff()
            self._swap_reference(fl)
            self._flight_name = "land"
            self._landing = True
            return True, "landing"

    def hold(self) -> tuple[bool, str]:
        with self._lock:
            if not self._armed or self.dctl[D_MODE] != MODE_FLY:
                return False, "not flying"
            here = self._snap()[SN_REF:SN_REF + 3].copy()
            fl = flight_from_dict({"waypoints_m": [here.tolist()], "segment_times_s": [],
                                   "hover_before_s": 0.0, "hover_after_s": 1.0}, "hold")
            self._end_takeoff()
            self._swap_reference(fl)
            self._flight_k0 = int(self._snap()[SN_K])
            self._flight_name = "hold"
            self._landing = False
            return True, "holding"

    def start_flight(self, flight: Flight) -> tuple[bool, str]:
        with self._lock:
            if not self._armed or self.dctl[D_MODE] != MODE_FLY:
                return False, "not flying: take off first"
            s = self._snap()
            d = float(np.linalg.norm(s[SN_POS:SN_POS + 3] - flight.start))
            if d > 0.02:
                return False, (f"{d * 100:.1f} cm from the flight's start "
                               f"{np.round(flight.start, 3).tolist()}: fly there first")
            self._end_takeoff()
            self._swap_reference(flight)
            self._flight_k0 = int(self._snap()[SN_K])
            self._flight_name = flight.name
            return True, f"flying {flight.name}"

    def last_takeoff(self) -> dict[str, Any] | None:
        """The latest take-off's verdict (hil.daemon.takeoff_watch), None before one."""
        return self._takeoff.as_dict() if self._takeoff is not None else None

    def _end_takeoff(self) -> None:
        if self._takeoff is not None:
            self._takeoff.end()

    def cutoff(self) -> tuple[str, float] | None:
        s = self._snap()
        c = int(s[SN_CAUSE])
        return None if c == 0 else (CAUSE_NAMES[c], float(s[SN_CUT_TICK]) * self.dt)

    def reset_cutoff(self) -> tuple[bool, str]:
        with self._lock:
            if self.cutoff() is None:
                return True, "no cut-off latched"
            if self.cutoff()[0] == CAUSE_NAMES[CAUSE_WORLD_LATE] and \
                    self.world_keeps_up() is False:
                return False, (f"refused: world-late still true (the world is "
                               f"{int(self.watch.state[WW_LAG]) / 1e6:.1f} ms behind)")
            self._go_idle()  # no controller runs against a stale reference while we re-arm
            self.si[SI_KILL] = 0  # the operator's reset is what clears a kill
            if self.watch is not None:
                world_watch_rearm(self.watch.state)
            amp = self._clear_amp_fault()
            self._request(D_REQ_REARM)
            if self.dctl[D_REARM_RESULT] != 1:
                return False, f"refused: {self.cutoff()[0]} still true"
            self.drv.safe()
            self._armed = False
            return True, ("cut-off cleared; the amplifier's latched fault was reset" if amp
                          else "cut-off cleared")

    def param_table(self) -> Sequence[P.ParamSpec]:
        return P.PARAMS

    def get_param(self, name: str) -> float | None:
        return self.values.get(name)

    def set_param(self, name: str, value: float) -> tuple[bool, str]:
        with self._lock:
            ok, why = P.check_value(name, float(value), self.values)
            if not ok:
                return False, why
            values = {**self.values, name: float(value)}
            try:  # the config's own rules too: the same ones a --set meets
                cfg = P.apply_to_config(self.cfg, values)
            except ConfigError as exc:
                return False, f"{name}: {exc.detail} ({exc.key})"
            self.pend_cp[:] = controller_params(cfg, self.dt)
            self.pend_sp[:] = safety_params(cfg, self.dt, float(cfg["safety"]["max_flight_s"]))
            if not self._request(D_REQ_PARAMS):
                return False, "the loop did not take the parameters"
            self.values = values
            self.cfg = cfg
            self._note_param(name, float(value))
            return True, "applied at a tick boundary"

    def _note_param(self, name: str, value: float) -> None:
        """A set during a flight goes into its log's sidecar with the tick it took effect
        at and that tick's row in the file (written at once: a crash keeps it)."""
        rec = self._rec
        if rec is None:
            return
        row = int(self.dctl[D_PARAMS_ROW]) - rec.first_index
        with contextlib.suppress(OSError):  # the log's own failure is reported elsewhere
            rec.note("params", {"tick": int(self.dctl[D_PARAMS_TICK]), "row": row,
                                "name": name, "value": value})

    # ------------------------------------------------------------------ shutdown
    def stats(self) -> dict[str, Any]:
        from hil.core.overload import overload_summary

        # after close the segment is gone: the figure it last held (the exit JSON needs it
        # to tell a machine's stall from a fault of ours)
        world_late = (int(self.wc[WC_MAX_LATE]) / 1e6) if self.wc is not None else \
            self._world_late_at_close
        return {"wake_us": histogram.summary(self.h_wake),
                "tet_us": histogram.summary(self.h_tet), **overload_summary(self.ov),
                "world_max_late_ms": world_late,
                "world_lag": self._lag(),
                "pacing": self.plan.as_dict() if getattr(self, "plan", None) else None}

    def close(self) -> None:
        """Every exit path: cut off if flying, outputs safe, log closed, world stopped."""
        if self._closed:
            return
        self._closed = True
        rig = getattr(self, "rig", None)
        if rig is None:
            return
        dctl = getattr(self, "dctl", None)
        if dctl is not None:
            if dctl[D_MODE] == MODE_FLY and self.cutoff() is None:
                self.si[SI_KILL] = KILL_OPERATOR  # a shutdown mid-flight is a kill
                time.sleep(0.06)  # the latched ticks ramp the bias down and get logged
            self._go_idle()

        def stop_loop() -> None:
            ctl = getattr(self, "ctl", None)
            if ctl is not None:
                ctl[CTL_STOP] = 1

        if self.wc is not None:  # read while the segment is still mapped
            self._world_late_at_close = int(self.wc[WC_MAX_LATE]) / 1e6
        try:
            # outputs safe, the loop stopped and joined, the world's confirmation, the
            # world stopped; then the driver closed and every segment unlinked
            rig.shutdown(stop_loop)
        finally:
            self.wc = None
            if self.watch is not None:  # its figures stay; no view of a closed segment
                self.watch = self.watch._replace(ticks=np.zeros(1, np.int64))
            self._close_recorder()

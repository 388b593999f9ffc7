"""The rig as one object with a lifecycle: the runtime's arrays, the DAC driver, the
Vicon socket and the loopback world process, brought up and taken down in one place.

Modelled on ros2_control's hardware-interface lifecycle (and the DAC driver's own,
``drivers.dac.base``)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
    ACTIVE --deactivate()--> INACTIVE --cleanup()--> UNCONFIGURED

- ``configure(flight, ...)``: validate the config, build the runtime's arrays
  (``hil.rig.assembly.build_runtime``), create the DAC driver through the registry (and
  the backend's simulated board when it declares one: ``can``'s amplifier board), open
  the Vicon socket, make
  the overload state, and allocate the world's shared memory (control words, truth
  record, send table) with every size checked against the limits below.
- ``activate(interrupt=...)``: start ``python -m hil.rig.world`` and wait (with a
  deadline) until it is ready, run the pre-flight check (``plan_pacing``: it may
  refuse) and prepare the loop thread's real-time set-up. Not armed: the caller arms
  (``arm()``) when it means to drive the outputs.
- ``start_loop(body)``: the loop thread (set-up applied, t0 picked and handed to the
  world, ``body(t0)``, set-up restored).
- ``deactivate(stop_loop=...)``: outputs safe first, then stop the loop (the caller's
  stop word) and join its thread, then let the world see the safe ring for a few
  hundred ticks (``outputs_safe``, from the world's own record), then stop the world
  (killed after a timeout) and read its report. The shared memory stays mapped so the
  caller can read the world's record.
- ``cleanup()``: close the driver (and board), the socket, unlink every shared-memory
  segment, remove the temporary files.

Every exit path ends with the outputs safe and nothing left behind: a stage that
raises undoes itself (a failing ``configure`` frees what it made; a failing
``activate`` takes the world down again and stays INACTIVE), and ``with Rig(...) as
rig:`` (or ``shutdown()``) runs whatever of deactivate and cleanup is still due. An
operation not allowed in the current state raises :class:`RigStateError`.

``hil-run --flight`` (``hil.rig.realtime``) and the daemon (``hil.daemon.rig``) fly on
it; lockstep (``hil.rig.lockstep``) has no world process and no socket, and shares
the driver creation (``open_driver``).
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from drivers.dac import registry as dac_registry
from drivers.dac.base import BackendConfigError, DacCapabilities
from drivers.dac.loopback import LoopbackDac, LoopbackEndpoint
from firmware_sim.plant import unknowns_from_config
from hil.core.config import RigConfig
from hil.core.faultspec import FaultDefaults, new_schedule
from hil.core.net import allowlist_array, udp_socket
from hil.core.overload import overload_from_config
from hil.rig.assembly import build_runtime, build_world, lockstep_world
from hil.rig.can_rig import board_airborne, open_with_board
from hil.rig.lockstep_stages import LockstepWorld
from hil.rig.placement import plan as placement_plan
from hil.rig.preflight import (
    DeviceTooSlow,
    PacingPlan,
    check_device,
    lockstep_pacing,
    plan_pacing,
    process_setup,
    rt_setup,
    world_pacing,
)
from hil.rig.world import (
    SEND_TAB,
    TR_N,
    TR_U,
    TR_VAMP,
    WC_N,
    WC_READY,
    WC_STOP,
    WC_T0,
    WC_TICKS,
)
from hil.rig.world_watch import WorldWatch, world_watch_new, world_watch_off
from hil.runtime.flight import Flight
from hil.runtime.safety import SafetyConfig, safety_inputs

WORLDS = ("loopback", "none")  # a real-time flight's worlds
LOCKSTEP = "lockstep"  # the daemon's third: the simulated robot inside the loop itself
RIG_WORLDS = (*WORLDS, LOCKSTEP)
START_DELAY_NS = 20_000_000  # t0 this far after the loop thread is ready
WORLD_READY_S = 180.0  # the world compiles (or loads its cache) before it says ready
WORLD_STOP_S = 10.0  # then killed
SAFE_SETTLE_S = 0.03  # the world sees the safe ring for this long before it is stopped
SAFE_ROWS = 50  # world ticks judged for outputs_safe at deactivate
LOOP_JOIN_S = 5.0
# limits on what the rig allocates from config and flight length
MAX_TRUTH_ROWS = 40_000_000  # > an hour at 10 kHz (3.5 GB of truth); the daemon's is a ring
MAX_RING_SLOTS = 1 << 20


class RigError(RuntimeError):
    """The rig could not be brought up (world did not start, port busy, bad size, ...)."""


class RigStateError(RigError):
    """An operation not allowed in the rig's current lifecycle state."""


class RigState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"


def _shm(n_bytes: int) -> shared_memory.SharedMemory:
    """A new shared-memory segment (this process owns it and unlinks it at cleanup)."""
    return shared_memory.SharedMemory(create=True, size=max(8, n_bytes))


def _checked(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi], or RigError naming it (sizes come from here)."""
    try:
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        raise RigError(f"{name} must be an integer, got {value!r}") from None
    if v != value or not lo <= v <= hi:
        raise RigError(f"{name} = {value!r} outside [{lo}, {hi}]")
    return v


def _check_shm_room(n_bytes: int) -> None:
    """A segment is sparse until written: one larger than /dev/shm's free space would
    be created fine and then kill the process (SIGBUS) when the rig fills it."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:  # pragma: no cover - no /dev/shm: let the allocation decide
        return
    free = st.f_bavail * st.f_frsize
    if n_bytes > free:
        raise RigError(f"the world's shared memory needs {n_bytes / 1e6:.0f} MB, /dev/shm has "
                       f"{free / 1e6:.0f} MB free (shorten the flight)")


def _below(cfg: RigConfig, n: int) -> int:
    """A SCHED_FIFO priority ``n`` under the loop's (0: none, as the loop's)."""
    prio = int(cfg["executive"]["fifo_priority"])
    return max(0, prio - n) if prio > 0 else 0


def with_device_delay(cfg: RigConfig, delay_s: float) -> RigConfig:
    """``cfg`` with the backend's own output delay added to ``predictor.output_delay_s``
    (the config's value is the amplifier's path; a card adds its sample clock or queue).
    Unchanged (the same object) when there is none."""
    if not delay_s > 0:
        return cfg
    return cfg.replace({"predictor.output_delay_s":
                        float(cfg["predictor"]["output_delay_s"]) + float(delay_s)})


def _merged(process: dict[str, Any], thread: dict[str, Any]) -> dict[str, Any]:
    """One set-up report of the process's and the loop thread's settings."""
    out = {**process, **thread}
    out["warnings"] = list(process.get("warnings", ())) + list(thread.get("warnings", ()))
    return out


def open_driver(cfg: RigConfig, world: str, sim_board: bool = True):
    """The configured DAC backend, UNCONFIGURED: ``(driver, board, endpoint)``.

    ``world`` is where the codes go: ``"lockstep"`` (this process, no threads),
    ``"loopback"`` (the world process: the ring in shared memory) or ``"none"`` (the
    configured backend itself). A backend that declares a simulated board
    (``DacDriver.sim_board``: the ``can`` backend's amplifier board) gets it too when
    ``sim_board`` (``board``; threaded beside a real-time loop, its output ring
    ``endpoint`` shared with the world process); ``endpoint`` is otherwise the driver's
    own loopback endpoint, or None. Nothing here knows a backend by its name.
    """
    cls = dac_registry.driver_class(cfg["dac"]["backend"])
    cls.check_config(cfg)
    if cls.hardware and world != "none":
        raise RigError(f"dac.backend {cls.name!r} drives a real card, and a simulated robot "
                       f"cannot read it (world {world!r}): fly the real robot with --world "
                       "none, or the simulated one with the loopback backend")
    caps = DacCapabilities.from_section(cfg["dac"])
    slots = _checked("dac.ring_slots", cfg["dac"]["ring_slots"], 4, MAX_RING_SLOTS)
    if sim_board and cls.sim_board is not None:
        if world == "lockstep":
            drv, board = open_with_board(cfg, threaded=False)
            return drv, board, None
        if world == "loopback":
            # the board runs in this process on its own thread; its outputs go to the
            # world process through a loopback endpoint
            ep = LoopbackEndpoint.create(n_channels=caps.channels, n_slots=slots,
                                         safe_codes=list(caps.safe_codes))
            try:
                drv, board = open_with_board(cfg, threaded=True, out=ep)
            except BaseException:
                ep.close()
                raise
            return drv, board, ep
        return cls.from_config(cfg), None, None  # the real board: the backend's own drain
    if world == "loopback":  # the world process reads the ring: in shared memory
        drv = LoopbackDac(caps, n_slots=slots, shared=True)
    elif world == LOCKSTEP and cls.sim_board is not None:
        # a simulated board's backend without its board (the daemon publishes no
        # waveform parameters): the loopback DAC, the world in this process reads it
        drv = LoopbackDac(caps, n_slots=slots)
    else:  # the configured backend, from its own config section
        drv = cls.from_config(cfg)
    return drv, None, getattr(drv, "endpoint", None)


class Rig:
    """One rig: runtime arrays, DAC driver, Vicon socket, world process; see the module
    docstring for the states. ``with Rig(cfg) as rig:`` guarantees deactivate + cleanup.

    ``sim_board=False`` keeps the loopback DAC under a backend with a simulated board
    (``dac.backend = "can"``: the daemon's loop publishes no waveform parameters).
    ``world_report`` is where the world writes its own verdict (default a temporary
    file, read at deactivate, removed at cleanup).
    """

    def __init__(self, cfg: RigConfig, world: str = "loopback", *, progress=None,
                 sim_board: bool = True, world_report: str | Path | None = None) -> None:
        if world not in RIG_WORLDS:
            raise RigError(f"unknown world {world!r}; use {', '.join(RIG_WORLDS)}")
        self.cfg = cfg
        self.world = world
        self.say = progress or (lambda m: None)
        self.sim_board = sim_board
        self.world_report_path = str(world_report) if world_report else None
        self.state = RigState.UNCONFIGURED
        self._reset()

    def _reset(self) -> None:
        """Forget everything a configure made (after cleanup, or a failed configure)."""
        self.where = None
        self.driver = None
        self.board = None
        self.endpoint = None
        self.r: dict[str, Any] | None = None
        self.sock = None
        self.allow = None
        self.ov = None
        self.lockstep: LockstepWorld | None = None  # world "lockstep": the loop's world stage
        self.lockstep_truth: np.ndarray | None = None  # its plant state (the logs' truth)
        self.segments: list[shared_memory.SharedMemory] = []
        self.wc: np.ndarray | None = None
        self._watch: WorldWatch | None = None
        self.truth: np.ndarray | None = None
        self.sendtab: np.ndarray | None = None
        self._spec: dict[str, Any] = {}
        self._report = None  # the report file's path
        self._tmp_files: list[str] = []
        self.proc: subprocess.Popen | None = None
        self.plan: PacingPlan | None = None
        self.device_check: dict[str, Any] | None = None  # the card's write cost, measured
        self.device_delay_s = 0.0  # the backend's own output delay, compensated
        self.setup = None  # the loop thread's (rt_setup)
        self.process_setup = None  # the process's, applied from activate to wind-down
        self.process_report: dict[str, Any] = {}
        self.setup_report: dict[str, Any] = {}
        self.thread: threading.Thread | None = None
        self.loop_error: BaseException | None = None
        self.t0_ns = 0
        self.outputs_safe: bool | None = None
        self.world_report: dict | None = None
        self.link_counters: dict | None = None  # driver-board link ({"driver", "board"})

    # ------------------------------------------------------------------ helpers
    def _require(self, op: str, *allowed: RigState) -> None:
        if self.state not in allowed:
            want = " or ".join(s.value for s in allowed)
            raise RigStateError(f"rig: cannot {op} in state {self.state.value} "
                                f"(needs {want})")

    def world_watch(self) -> WorldWatch:
        """The loop's judge of the world process's lag (``hil.rig.world_watch``), made
        once per configure; off without a world process (lockstep, a real robot)."""
        if self._watch is None:
            if self.world == "loopback" and self.wc is not None:
                self._watch = world_watch_new(self.wc[WC_TICKS:WC_TICKS + 1],
                                              SafetyConfig.from_config(self.cfg),
                                              float(self.cfg["sim"]["dt_s"]))
            else:
                self._watch = world_watch_off()
        return self._watch

    @property
    def world_pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def world_exited(self) -> int | None:
        """The world process's exit code if it has exited (None: running, or no world)."""
        return self.proc.poll() if self.proc is not None else None

    # ------------------------------------------------------------------ configure
    def configure(self, flight: Flight, estimates: dict | None = None, *,
                  duration_s: float | None = None, truth_rows: int = 100_000,
                  world_ticks: int | None = None, sched: np.ndarray | None = None,
                  world_flight: dict[str, Any] | None = None) -> Rig:
        """UNCONFIGURED -> INACTIVE. ``truth_rows`` sizes the world's truth record (a
        ring when ``world_ticks`` runs longer); ``world_flight`` the spec's flight
        entries (default the flight file's path); ``sched`` the injected faults."""
        self._require("configure", RigState.UNCONFIGURED)
        self._reset()  # nothing is held here; forget the previous flight's outcome
        cfg = self.cfg
        try:
            dt = float(cfg["sim"]["dt_s"])
            if not dt > 0:
                raise RigError(f"sim.dt_s must be > 0, got {dt}")
            rows = _checked("the world's truth rows", truth_rows, 1, MAX_TRUTH_ROWS)
            self.where = placement_plan(cfg["executive"])
            self.driver, self.board, self.endpoint = open_driver(cfg, self.world,
                                                                 self.sim_board)
            # a backend's own threads (the CAN drain) beside the world, below its priority
            self.driver.place_threads(self.where.world, _below(cfg, 3))
            try:
                self.driver.configure()
            except BackendConfigError as exc:  # what the board has not: one line, exit 2
                raise RigError(str(exc)) from None
            # the device's own output delay (a card's sample clock, a write-ahead queue)
            # is compensated as the amplifier's is: the predictor spans it too
            self.device_delay_s = float(self.driver.output_delay_s())
            r = build_runtime(with_device_delay(cfg, self.device_delay_s), flight, estimates,
                              self.driver.out_buf, self.driver.param_buf,
                              duration_s=duration_s)
            if self.device_delay_s > 0:
                self.say(f"{self.driver.name}: the outputs show a tick's write "
                         f"{self.device_delay_s * 1e3:.2f} ms later; the latency compensation "
                         f"spans it (predictor.output_delay_s "
                         f"{cfg['predictor']['output_delay_s'] * 1e3:.2f} ms + that)")
            r["si"] = safety_inputs()
            r["drive"].check_dac(self.driver.capabilities)
            self.r = r
            vic = cfg["vicon"]
            if self.world != LOCKSTEP:
                try:
                    self.sock = udp_socket(vic["bind"], int(vic["port"]))
                except OSError as exc:  # a port in use, an address not on this machine
                    raise RigError(f"vicon.bind:vicon.port {vic['bind']}:{vic['port']}: "
                                   f"cannot receive there ({exc.strerror or exc})") from None
                self.allow = allowlist_array(vic["allowlist"])
            # a hold is judged by how long the device rides through a host pause
            self.ov = overload_from_config(cfg, self.driver.host_pause_tolerance_s())
            if self.world == "loopback":
                _check_shm_room((WC_N + rows * TR_N + SEND_TAB) * 8)
                wc_shm = self._segment(WC_N * 8)
                tr_shm = self._segment(rows * TR_N * 8)
                st_shm = self._segment(SEND_TAB * 8)
                self.wc = np.ndarray((WC_N,), np.int64, wc_shm.buf)
                self.truth = np.ndarray((rows, TR_N), np.float64, tr_shm.buf)
                self.sendtab = np.ndarray((SEND_TAB,), np.int64, st_shm.buf)
                if self.world_report_path:
                    self._report = self.world_report_path
                else:
                    fd, self._report = tempfile.mkstemp(prefix="hil-world-report-",
                                                        suffix=".json")
                    os.close(fd)
                    self._tmp_files.append(self._report)
                self._spec = {
                    "config": cfg.plain(), **(world_flight or {"flight": str(flight.source)}),
                    "estimates": estimates, "unknowns": unknowns_from_config(cfg).as_dict(),
                    "ring": self.endpoint.name, "wc": wc_shm.name, "truth": tr_shm.name,
                    "n_ticks": rows, "world_ticks": world_ticks, "dest_host": "127.0.0.1",
                    "dest_port": self.sock.getsockname()[1], **world_pacing(cfg, self.where),
                    "sched": sched.tolist() if sched is not None else None,
                    "sendtab": st_shm.name, "world_report": self._report,
                    # the world releases these itself if this process dies (SIGKILL)
                    "world_report_temp": not self.world_report_path,
                    "parent_pid": os.getpid()}
            else:  # no world process: the same words in private memory (t0, zero counts)
                if self.world == LOCKSTEP:
                    self._build_lockstep(flight, estimates, sched)
                self.wc = np.zeros(WC_N, np.int64)
                self.truth = np.zeros((0, TR_N))
                self.sendtab = np.zeros(SEND_TAB, np.int64)
            self.wc[:] = 0
            self.truth[:] = np.nan
            self.sendtab[:] = 0
        except BaseException:
            self._release()
            raise
        self.state = RigState.INACTIVE
        return self

    def _build_lockstep(self, flight: Flight, estimates: dict | None,
                        sched: np.ndarray | None) -> None:
        """The simulated robot as the loop's own world stage: no process, no socket; its
        emulator's datagrams go straight into the runtime's parser."""
        cfg = self.cfg
        if self.endpoint is not None:
            ring = self.endpoint.buf
        else:  # a dry-run backend: nothing it writes reaches the robot
            raise RigError(f"dac.backend {cfg['dac']['backend']!r} has no output the "
                           "lockstep world can read; use the loopback backend")
        w = build_world(cfg, flight, unknowns_from_config(cfg), estimates, ring)
        if sched is None:  # nothing injected
            sched = new_schedule(float(cfg["sim"]["dt_s"]), FaultDefaults.from_config(cfg))
        self.lockstep = lockstep_world(cfg, w, self.r["dgram"], sched)
        self.lockstep_truth = w["px"]

    def _segment(self, n_bytes: int) -> shared_memory.SharedMemory:
        seg = _shm(n_bytes)
        self.segments.append(seg)
        return seg

    # ------------------------------------------------------------------ activate
    def activate(self, interrupt: Callable[[], None] | None = None) -> Rig:
        """INACTIVE -> ACTIVE: world started and ready, pacing planned (the pre-flight
        check may raise ``PreflightRefused``), real-time set-up prepared.

        ``interrupt()`` is called while waiting for the world and after the check; it
        raises to abandon the activation. On any exception the world is stopped again,
        the outputs are safe and the rig stays INACTIVE (``cleanup`` still due).
        """
        self._require("activate", RigState.INACTIVE)
        poll = interrupt or (lambda: None)
        try:
            if self.world == "loopback":
                self._start_world(poll)
            if self.world == LOCKSTEP:
                self.plan = lockstep_pacing(self.cfg, self.where)
            else:
                self.plan = plan_pacing(self.cfg, self.where, progress=self.say,
                                        pause_tolerance_s=self.driver.host_pause_tolerance_s())
            poll()
            if self.plan.check is not None:
                self.say(self.plan.check.verdict)
            # a card the loop writes itself: does its write fit the period?
            try:
                self.device_check = check_device(
                    self.driver.device_io(), self.driver.out_buf,
                    int(round(float(self.cfg["sim"]["dt_s"]) * 1e9)), self.driver.name,
                    buffered=self.driver.host_pause_tolerance_s() > 0)
            except DeviceTooSlow as exc:
                raise RigError(str(exc)) from None
            if self.device_check is not None:
                d = self.device_check
                self.say(f"device check: {self.driver.name}'s write {d['p50_us']:.1f} us p50, "
                         f"{d['p99_us']:.1f} us p99 (limit {d['limit_us']:.0f} us)")
            self.setup = rt_setup(self.cfg, self.plan)
            # memory locked and collector frozen now, while nothing is armed
            self.process_setup = process_setup(self.cfg)
            self.process_report = self.process_setup.apply()
        except BaseException:
            self._wind_down(None)
            raise
        self.state = RigState.ACTIVE
        return self

    def _start_world(self, poll: Callable[[], None]) -> None:
        fd, spec_file = tempfile.mkstemp(prefix="hil-world-", suffix=".json")
        self._tmp_files.append(spec_file)
        with os.fdopen(fd, "w") as fh:
            json.dump(self._spec, fh)
        self.say("starting the loopback world process ...")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.rig.world", spec_file])
        deadline = time.monotonic() + WORLD_READY_S
        while self.wc[WC_READY] == 0:
            poll()
            if self.proc.poll() is not None:
                raise RigError(f"the world process exited early (code {self.proc.returncode})")
            if time.monotonic() > deadline:
                raise RigError(f"the world process did not become ready in {WORLD_READY_S:.0f} s")
            time.sleep(0.005)

    # ------------------------------------------------------------------ active
    def arm(self) -> None:
        """Enable the outputs (the driver's arm; a simulated board then takes off
        airborne); what the backend says of its safety net at arm is said too."""
        self._require("arm", RigState.ACTIVE)
        self.driver.arm()
        for note in self.driver.arm_notes():
            self.say(note)
        if self.board is not None:  # takes the ARM; the prerolled hover setpoint reached
            board_airborne(self.board, self.r["dstate"], self.driver.param_buf)
            if self.world != LOCKSTEP:
                # its threads now, their clock waiting for the loop's t0 (set_t0): no
                # thread is created while the loop starts
                self.board.start(period_s=5e-4, fifo_priority=_below(self.cfg, 2),
                                 cpus=self.plan.placement.world, wait_t0=True)

    def start_loop(self, body: Callable[[int], Any], name: str = "hil-rt-loop",
                   on_error: Callable[[BaseException], None] | None = None
                   ) -> threading.Thread:
        """The loop thread: real-time set-up applied, t0 picked (``START_DELAY_NS`` ahead,
        handed to the world), ``body(t0)``, set-up restored. An exception from the set-up
        or the body is kept in ``loop_error`` (and given to ``on_error``)."""
        self._require("start the loop", RigState.ACTIVE)
        if self.thread is not None:
            raise RigStateError("rig: the loop thread was already started")
        setup = self.setup

        def run() -> None:
            try:
                self.setup_report = _merged(self.process_report, setup.apply())
                # t0 after the set-up, with time for the world (polling every 1 ms) to see it
                t0 = time.monotonic_ns() + START_DELAY_NS
                self.t0_ns = t0
                self.wc[WC_T0] = t0
                if self.board is not None:
                    self.board.set_t0(t0)
                body(t0)
            except BaseException as exc:  # pragma: no cover - reported by the caller
                self.loop_error = exc
                if on_error is not None:
                    on_error(exc)
            finally:
                setup.restore()

        self.thread = threading.Thread(target=run, name=name, daemon=True)
        self.thread.start()
        return self.thread

    def wait_started(self) -> int:
        """Wait until the loop thread picked t0 (or ended). Returns t0 (0 when the thread
        ended first). (A simulated board's clock, started at arm, starts at that t0.)"""
        th = self.thread
        while self.t0_ns == 0 and th is not None and th.is_alive():
            time.sleep(0.0005)
        return self.t0_ns

    # ------------------------------------------------------------------ deactivate
    def deactivate(self, stop_loop: Callable[[], None] | None = None) -> Rig:
        """ACTIVE -> INACTIVE: outputs safe, ``stop_loop()`` and the thread joined, the
        world's confirmation (``outputs_safe``), the world stopped and its report read."""
        self._require("deactivate", RigState.ACTIVE)
        try:
            self._wind_down(stop_loop)
        finally:
            self.state = RigState.INACTIVE
        return self

    def _wind_down(self, stop_loop: Callable[[], None] | None) -> None:
        errors: list[BaseException] = []

        def step(fn, *args) -> None:
            try:
                fn(*args)
            except BaseException as exc:  # every step runs; the first error is raised
                errors.append(exc)

        if self.driver is not None:
            step(self.driver.safe)  # first, whatever else happens
        if stop_loop is not None:
            step(stop_loop)
        if self.thread is not None:
            step(self.thread.join, LOOP_JOIN_S)
        step(self._stop_world)
        if self.process_setup is not None:
            step(self.process_setup.restore)
            self.process_setup = None
        if self.board is not None and self.driver is not None:
            with contextlib.suppress(Exception):
                self.link_counters = {"driver": self.driver.counters(),
                                      "board": self.board.counters()}
        if errors:
            raise errors[0]

    def _stop_world(self) -> None:
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            k_safe = int(self.wc[WC_TICKS])
            time.sleep(SAFE_SETTLE_S)  # the world sees the disarmed ring for ~300 ticks
            k_end = int(self.wc[WC_TICKS])
            self.wc[WC_STOP] = 1
            try:
                proc.wait(timeout=WORLD_STOP_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=WORLD_STOP_S)
            if k_end > k_safe:  # the truth record is a ring when the world outlives it
                rows = np.arange(max(k_safe, k_end - SAFE_ROWS), k_end) % self.truth.shape[0]
                last = self.truth[rows]
                thr = float(self.cfg["safety"]["outputs_safe_V"])
                self.outputs_safe = bool(np.all(np.abs(last[:, TR_VAMP:TR_VAMP + 3]) < thr)
                                         and np.all(np.abs(last[:, TR_U]) < 1e-9))
        else:
            self.wc[WC_STOP] = 1
        if self._report:
            try:
                self.world_report = json.loads(Path(self._report).read_text() or "null")
            except (OSError, json.JSONDecodeError):
                self.world_report = None
            if not self.world_report_path:  # ours, read: gone now, not at cleanup (a
                with contextlib.suppress(OSError):  # SIGKILL in between would leave it)
                    os.unlink(self._report)

    # ------------------------------------------------------------------ cleanup
    def cleanup(self) -> Rig:
        """INACTIVE -> UNCONFIGURED: driver and board closed, socket closed, every shared
        segment unlinked, temporary files removed."""
        self._require("cleanup", RigState.INACTIVE)
        try:
            self._release()
        finally:
            self.state = RigState.UNCONFIGURED
        return self

    def _release(self) -> None:
        errors: list[BaseException] = []
        if self.proc is not None and self.proc.poll() is None:  # never left running
            with contextlib.suppress(Exception):
                self.proc.kill()
                self.proc.wait(timeout=WORLD_STOP_S)
        if self.sock is not None:
            self.sock.close()
        if self.driver is not None:
            try:
                self.driver.close()  # safe() first
            except BaseException as exc:
                errors.append(exc)
        if self.board is not None:  # after the driver: its DISARM reached the board first
            try:
                self.board.close()
            except BaseException as exc:
                errors.append(exc)
        if self.endpoint is not None and self.board is not None:
            self.endpoint.close()  # ours (the driver's own closes with the driver): unlink
        self.wc = self.truth = self.sendtab = None  # no views into closing segments
        self._watch = None
        for seg in self.segments:
            seg.close()
            with contextlib.suppress(FileNotFoundError):
                seg.unlink()
        for path in self._tmp_files:
            with contextlib.suppress(OSError):
                os.unlink(path)
        keep = {"outputs_safe": self.outputs_safe, "world_report": self.world_report,
                "link_counters": self.link_counters, "proc": self.proc, "plan": self.plan,
                "setup_report": self.setup_report, "loop_error": self.loop_error,
                "t0_ns": self.t0_ns}
        self._reset()
        for k, v in keep.items():  # the outcome stays readable after cleanup
            setattr(self, k, v)
        if errors:
            raise errors[0]

    # ------------------------------------------------------------------ context
    def shutdown(self, stop_loop: Callable[[], None] | None = None) -> None:
        """Whatever of deactivate and cleanup is still due (idempotent)."""
        try:
            if self.state is RigState.ACTIVE:
                self.deactivate(stop_loop)
        finally:
            if self.state is RigState.INACTIVE:
                self.cleanup()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

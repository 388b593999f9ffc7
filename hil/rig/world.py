"""The loopback world as its own process: physics paced on the wall clock, as physics is.

``python -m hil.rig.world SPEC.json`` is started by ``hil-run``. It attaches the
DAC driver's shared-memory ring, and every 100 us (half a tick after the runtime's
deadline, so the runtime's sample for that tick is normally there):

    DAC codes -> amplifier (gain, bandwidth, slew, rails, watchdog) -> the robot's
    actuators (per-wingbeat recovery, true map) -> plant (RK4) -> Vicon emulator
    (noise, latency, ...) -> Tracker datagrams sent over UDP to the runtime

It records the truth (position, amplifier volts, delivered wrench) per tick into a
shared array so the runtime can score the flight and verify ``outputs_safe`` from
the world's side. If the runtime process disappears (even SIGKILL), the world keeps
running briefly: its amplifier watchdog must zero the outputs on its own.

Nothing of a dead parent is left behind: the world deletes its spec file as soon as it
has read it (nobody reads it again, and a SIGKILLed parent cannot), and a watchdog
thread compares the parent's pid (``parent_pid`` in the spec) with ``os.getppid()``
from then on. Orphaned while it starts (importing, compiling: up to a minute), it
unlinks the parent's shared memory and temporary report and exits at once; orphaned
while it flies, it keeps the physics running for ``orphan_grace_s`` and then does the
same. Polling rather than ``PR_SET_PDEATHSIG``: that signal follows the *thread* that
spawned the world, and the daemon's spawning thread may end while the process lives.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.dac.loopback import LoopbackEndpoint, attach_untracked
from drivers.dac.ring import READ_EMPTY
from firmware_sim.amplifier import AS_TRIPPED
from firmware_sim.faults import (
    WorldFaults,
    flood_count,
    flood_datagram,
    malformed_count,
    malformed_datagram,
)
from firmware_sim.plant import PX_POS
from firmware_sim.stages import World, camera_frame, world_bundle, world_physics
from firmware_sim.vicon_emulator import (
    EF_LAST_FRAME_NUMBER,
    EI_FIRST_FRAME,
    EI_NEXT_K,
    EPS_T,
    EmulatorState,
    next_release_time,
    release,
)
from hil.core.clock import monotonic_ns
from hil.core.config import RigConfig, validate
from hil.core.fields import Layout
from hil.core.net import send_to, sockaddr_in, udp_socket
from hil.core.pacing import tick_start_ns, wait_until
from hil.core.unmanaged import unmanaged, unmanaged_all
from hil.rig.loop_stages import Pacing

# world control words (int64, shared memory)
WORLD_CONTROL = Layout("WC_", (
    ("stop", 1),
    ("ready", 1),
    ("t0", 1, "runtime's t0_ns; world tick k runs at t0 + k*period + period/2"),
    ("ticks", 1, "world ticks executed"),
    ("empty", 1, "ticks where no fresh DAC sample had arrived"),
    ("sent", 1, "datagrams sent"),
    ("send_fail", 1),
    ("tripped", 1, "amplifier watchdog trips seen"),
    ("pid", 1),
    ("last_fresh", 1, "last world tick that read a fresh DAC sample"),
    ("max_late", 1, "the world's own worst wake lateness, ns (a starved world stalls physics)"),
    ("late", 1, "the wake lateness of the world's latest tick, ns (hil.rig.world_watch judges "
                "the lag live from ticks and t0)"),
), size=16)
WC_STOP = WORLD_CONTROL.STOP
WC_READY = WORLD_CONTROL.READY
WC_T0 = WORLD_CONTROL.T0
WC_TICKS = WORLD_CONTROL.TICKS
WC_EMPTY = WORLD_CONTROL.EMPTY
WC_SENT = WORLD_CONTROL.SENT
WC_SEND_FAIL = WORLD_CONTROL.SEND_FAIL
WC_TRIPPED = WORLD_CONTROL.TRIPPED
WC_PID = WORLD_CONTROL.PID
WC_LAST_FRESH = WORLD_CONTROL.LAST_FRESH
WC_MAX_LATE = WORLD_CONTROL.MAX_LATE
WC_LATE = WORLD_CONTROL.LATE
WC_N = WORLD_CONTROL.size

# truth columns (float64, shared memory)
WORLD_TRUTH = Layout("TR_", (
    ("pos", 3),
    ("vamp", 3, "amplifier output volts (bias, left, right)"),
    ("u", 4, "the wrench the actuators produced"),
    ("tripped", 1),
    ("dac", 3, "the simulated analog input: the DAC codes (bias, left, right) the world's "
               "amplifier was fed at this tick, as a loopback wire to an ADC would read them"),
))
TR_POS = WORLD_TRUTH.POS
TR_VAMP = WORLD_TRUTH.VAMP
TR_U = WORLD_TRUTH.U
TR_TRIPPED = WORLD_TRUTH.TRIPPED
TR_DAC = WORLD_TRUTH.DAC
TR_N = WORLD_TRUTH.size



SEND_TAB = 8192  # send times by frame number modulo this (pose-to-drive latency)


class WorldNet(NamedTuple):
    """The world's network side: its socket, where the poses go, the flood socket."""

    fd: int
    dest: np.ndarray  # sockaddr_in of the runtime's socket
    fd_flood: np.ndarray  # int64[1]: a second source's socket, -1 none
    want: np.ndarray  # the object's name (for flood datagrams)
    sendtab: np.ndarray  # send time by frame number mod SEND_TAB (pose-to-drive latency)


@njit(cache=True, nogil=True)
def world_loop(n_ticks: int, pace: Pacing, dt: float, mode: int, out: WorldNet,
               wc: np.ndarray, truth: np.ndarray, W: World, emu: EmulatorState,
               F: WorldFaults, zero_wrench: np.ndarray) -> int:
    """Run the world's paced ticks until ``n_ticks`` or a stop request; returns ticks run.

    Faults scheduled in ``F.sched`` (hil.core.faultspec) act here as they would in the
    lab: on what the cameras see (teleport, NaN, the emulator stopping), on the robot
    (push, torque), and on the network (a storm of malformed datagrams from the
    emulator's own socket; a flood from another source address, ``out.fd_flood[0]``).
    """
    # caller-owned arrays, alive for the whole call: no refcount traffic downstream
    out = unmanaged_all(out)
    W = unmanaged_all(W)
    F = unmanaged_all(F)
    wc = unmanaged(wc)
    truth = unmanaged(truth)
    zero_wrench = unmanaged(zero_wrench)
    period_ns, t0_ns, strategy, margin_ns = pace
    fd, dest, fd_flood, want, sendtab = out
    sched, frng, fbuf = F.sched, F.frng, F.fbuf
    px, u, wclock, dgram = W.px, W.u, W.wclock, W.dgram
    half = period_ns // 2
    k = 0
    while k < n_ticks:
        if wc[WC_STOP] != 0:
            break
        due = tick_start_ns(t0_ns, k, period_ns) + half
        late = wait_until(due, strategy, margin_ns) - due
        wc[WC_LATE] = late
        if late > wc[WC_MAX_LATE]:
            wc[WC_MAX_LATE] = late
        t = k * dt
        r = world_physics(W, F, k, dt, mode, zero_wrench, k, True)
        if r == READ_EMPTY:
            wc[WC_EMPTY] += 1
        else:
            wc[WC_LAST_FRESH] = k
        if t + EPS_T >= wclock[0]:
            camera_frame(W, emu, t, k, sched, True)
        if t + EPS_T >= wclock[1]:
            while True:
                nb = release(emu, t, dgram)
                if nb <= 0:
                    break
                if send_to(fd, dgram, nb, dest) == nb:
                    wc[WC_SENT] += 1
                    frame = np.int64(emu.info[EF_LAST_FRAME_NUMBER])
                    sendtab[frame % SEND_TAB] = monotonic_ns()
                else:
                    wc[WC_SEND_FAIL] += 1
            wclock[1] = next_release_time(emu)
        frame_now = (emu.ints[EI_FIRST_FRAME] + emu.ints[EI_NEXT_K] - 1) & 0xFFFFFFFF
        for _ in range(malformed_count(sched, k)):
            nb = malformed_datagram(sched, k, frng, frame_now, fbuf)
            send_to(fd, fbuf, nb, dest)
        if fd_flood[0] >= 0:
            for _ in range(flood_count(sched, k)):
                nb = flood_datagram(sched, k, frng, want, frame_now + 1, fbuf)
                send_to(fd_flood[0], fbuf, nb, dest)
        row = truth[k % truth.shape[0]]  # a ring: the daemon's world runs for hours
        for i in range(3):
            row[TR_POS + i] = px[PX_POS + i]
            row[TR_VAMP + i] = W.vamp[i]
        for i in range(4):
            row[TR_U + i] = u[i]
        row[TR_TRIPPED] = W.ast[AS_TRIPPED]
        for i in range(3):
            row[TR_DAC + i] = W.got[i]
        k += 1
        wc[WC_TICKS] = k
    return k


def _shm_array(name: str, shape: tuple[int, ...], dtype) -> tuple[shared_memory.SharedMemory,
                                                                  np.ndarray]:
    shm = attach_untracked(name)  # the creator (hil-run) owns and unlinks it
    return shm, np.ndarray(shape, dtype, shm.buf)


def _write_report(spec: dict, cfg: RigConfig, wc: np.ndarray, truth: np.ndarray) -> None:
    """The world's own verdict, for when nobody is left to ask it (the runtime was killed).

    Outputs are safe when, from some tick after the last fresh DAC update on, every
    amplifier output stays below the threshold; ``safe_after_ticks`` counts from that
    last update (what the amplifier's watchdog has to cover on its own).
    """
    path = spec.get("world_report")
    if not path:
        return
    n = int(wc[WC_TICKS])
    last_fresh = int(wc[WC_LAST_FRESH])
    thr = float(cfg["safety"]["outputs_safe_V"])
    # truth is a ring (the daemon's world outlives it): tick t is row t % rows, and only
    # the newest ``rows`` ticks are still there
    first = max(0, n - truth.shape[0])
    rows = np.arange(first, n) % truth.shape[0]
    v = np.abs(truth[rows, TR_VAMP:TR_VAMP + 3])
    high = np.nonzero(np.any(v >= thr, axis=1))[0]
    safe_from = first + int(high[-1]) + 1 if len(high) else first
    rep = {"ticks": n, "last_fresh_tick": last_fresh, "safe_from_tick": safe_from,
           "safe_after_ticks": safe_from - last_fresh if safe_from < n else None,
           "final_volts": [float(x) for x in (v[-1] if n else [])],
           "outputs_safe": bool(n and safe_from < n),
           "watchdog_tripped": bool(n and truth[rows[-1], TR_TRIPPED] > 0),
           "pid": os.getpid()}  # so a test can tell this world from another run's
    with open(path, "w") as fh:
        json.dump(rep, fh)


ORPHAN_POLL_S = 0.02


def release_orphaned(spec: dict) -> None:
    """What a dead parent would have removed: its shared-memory segments (by name: this
    process may still map them, the names go now) and its temporary report file."""
    for key in ("sendtab", "truth", "wc", "ring"):
        name = spec.get(key)
        if name:
            with contextlib.suppress(FileNotFoundError, OSError, ValueError):
                shared_memory.SharedMemory(name=name).unlink()
    if spec.get("world_report_temp") and spec.get("world_report"):
        with contextlib.suppress(OSError):
            os.unlink(spec["world_report"])


def orphaned(parent: int) -> bool:
    """True once the process that started the world is gone (we were re-parented)."""
    return os.getppid() != parent


def watch_parent(spec: dict, parent: int, flying: threading.Event) -> threading.Thread:
    """Until ``flying`` is set: if the parent dies, release its resources and exit now
    (the world may be deep in a compile that would otherwise run for a minute)."""
    def run() -> None:
        while not flying.is_set():
            if orphaned(parent):
                release_orphaned(spec)
                os._exit(1)
            time.sleep(ORPHAN_POLL_S)

    th = threading.Thread(target=run, name="hil-world-orphan-watch", daemon=True)
    th.start()
    return th


def read_spec(path: str) -> dict:
    """The spec, and the file deleted: read once, and a killed parent cannot remove it."""
    try:
        with open(path) as fh:
            return json.load(fh)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)


def main(argv: list[str] | None = None) -> int:
    """Run the world described by a JSON spec written by ``hil.rig.rig``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m hil.rig.world SPEC.json", file=sys.stderr)
        return 2
    spec = read_spec(argv[0])
    parent = int(spec.get("parent_pid") or os.getppid())
    flying = threading.Event()
    watch_parent(spec, parent, flying)
    return _run(spec, parent, flying)


def _run(spec: dict, parent: int, flying: threading.Event) -> int:
    from firmware_sim.plant import RobotUnknowns
    from hil.core.pacing import strategy_code
    from hil.rig.assembly import build_world
    from hil.runtime.flight import load_flight

    cfg = validate(spec["config"])  # this process's edge: checked again, as any file read
    if spec.get("flight_dict"):
        from hil.runtime.flight import flight_from_dict

        flight = flight_from_dict(spec["flight_dict"], spec.get("flight_name", "daemon"))
    else:
        flight = load_flight(spec["flight"])
    unknowns = RobotUnknowns(**{**spec["unknowns"],
                                "torque_offset_N_m": tuple(spec["unknowns"]["torque_offset_N_m"])})
    ep = LoopbackEndpoint.attach(spec["ring"])
    wc_shm, wc_view = _shm_array(spec["wc"], (WC_N,), np.int64)
    tr_shm, truth_view = _shm_array(spec["truth"], (spec["n_ticks"], TR_N), np.float64)
    views = {"wc": wc_view, "truth": truth_view}  # released before the segments close
    wc = views["wc"]
    w = build_world(cfg, flight, unknowns, spec.get("estimates"), ep.buf)
    sock = udp_socket("127.0.0.1", 0)
    from drivers.mocap import vicon_wire
    from hil.core.faultspec import F_FLOOD, FS_N, FS_ONSET
    from hil.core.rng import new_stream

    sched = np.asarray(spec.get("sched") or [], np.float64)
    if sched.shape != (FS_N,):
        from hil.core.faultspec import FaultDefaults, new_schedule

        sched = new_schedule(float(cfg["sim"]["dt_s"]), FaultDefaults.from_config(cfg))
    flood_sock = None
    fd_flood = np.array([-1], np.int64)
    if sched[FS_ONSET + F_FLOOD] >= 0:
        # "another socket": a second source address on loopback, not on the allowlist
        flood_sock = udp_socket("127.0.0.2", 0)
        fd_flood[0] = flood_sock.fileno()
    st_shm, send_view = _shm_array(spec["sendtab"], (SEND_TAB,), np.int64)
    views_extra = {"sendtab": send_view}
    frng = new_stream(int(cfg["sim"]["seed"]), 41)
    want = vicon_wire.name_bytes(cfg["vicon"]["object"])
    dest = sockaddr_in(spec["dest_host"], int(spec["dest_port"]))
    dt = float(cfg["sim"]["dt_s"])
    period = int(round(dt * 1e9))
    # the spawner's hil.rig.preflight.world_pacing entries ([executive])
    strategy = strategy_code(spec["strategy"])
    margin = int(spec["margin_ns"])
    mode = ACT_VOLTS
    zero = np.zeros(4)

    out = WorldNet(sock.fileno(), dest, fd_flood, want, views_extra["sendtab"])
    world = world_bundle(w, np.zeros(2048, np.uint8))
    faults = WorldFaults(sched, frng, np.zeros(512, np.uint8), np.zeros(3), np.zeros(3))

    def call(n: int, t0: int) -> int:
        return world_loop(n, Pacing(period, t0, strategy, margin), dt, mode, out,
                          views["wc"], views["truth"], world, w["emu"], faults, zero)

    cpus = spec.get("cpus")
    if cpus:  # off the runtime's CPU (hil.rig.placement); threads made later inherit it
        os.sched_setaffinity(0, [int(c) for c in cpus])
    call(0, 0)  # compile (or load from cache) before saying ready
    prio = int(spec["fifo_priority"])
    # physics must not be starved by the rest of the machine either: its loop thread
    # runs SCHED_FIFO one level below the runtime's (see run() below)
    wc[WC_PID] = os.getpid()
    wc[WC_READY] = 1
    deadline = time.monotonic() + float(spec.get("start_timeout_s", 60.0))
    while wc[WC_T0] == 0 and wc[WC_STOP] == 0:
        if time.monotonic() > deadline:
            return 1  # the parent is alive (the watchdog would have seen): it cleans up
        time.sleep(0.001)
    flying.set()  # from here the loop below handles a dead parent, with its grace period
    result: list[int] = []
    t0 = int(wc[WC_T0])
    def run() -> None:
        if prio > 0:  # SCHED_FIFO applies per thread: the loop thread needs it
            from hil.core.sched import RealtimeSetup

            RealtimeSetup(fifo_priority=prio, timer_slack_ns=1).apply()
        result.append(call(int(spec.get("world_ticks") or spec["n_ticks"]), t0))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    orphaned_at = None
    while th.is_alive():
        th.join(0.01)
        if orphaned(parent) and orphaned_at is None:
            orphaned_at = time.monotonic()  # the runtime died: keep physics running briefly
        if orphaned_at is not None and time.monotonic() - orphaned_at > spec.get(
                "orphan_grace_s", 0.3):
            wc[WC_STOP] = 1
    sock.close()
    if flood_sock is not None:
        flood_sock.close()
    if orphaned_at is None or not spec.get("world_report_temp"):
        _write_report(spec, cfg, views["wc"], views["truth"])  # a temp one: nobody reads it
    views.clear()
    views_extra.clear()
    del wc
    segments = [st_shm, tr_shm, wc_shm]
    for seg in segments:
        seg.close()
    ep.close()
    if orphaned_at is not None:
        release_orphaned(spec)  # the runtime died without cleaning up
    return 0


if __name__ == "__main__":
    sys.exit(main())

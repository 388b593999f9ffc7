"""Lockstep's stages: the simulated world run inside the rig's loop, tick by tick.

In lockstep the rig's loop (``hil.rig.rig_loop``) takes its poses from a
:class:`LockstepWorld` instead of a socket: per tick, the world's cameras and network
(``firmware_sim.stages``, the fault injectors of ``firmware_sim.faults``) before the
runtime's tick, the world's actuators and physics after it. Every pose the runtime sees
has been encoded to datagram bytes by the emulator and parsed back by the receiver's
parser, so each simulated flight exercises the wire format. Time is virtual (t = k*dt
from an integer tick count), so the executive's overload rule is fed the timestamps an
injected stall would produce. Nothing here reads the wall clock, creates a Python
object or allocates; the stages are inlined into the loop (one call per tick each,
whose bundles would cost more to pass than most of their work).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.mocap.vicon_wire import VS_LAST_FRAME
from firmware_sim.faults import (
    WorldFaults,
    flood_count,
    flood_datagram,
    malformed_count,
    malformed_datagram,
)
from firmware_sim.safe_monitor import safe_monitor_update
from firmware_sim.stages import World, camera_frame, world_physics
from firmware_sim.vicon_emulator import EPS_T, EmulatorState, next_release_time, release
from hil.core.faultspec import F_SIGKILL, FS_ONSET
from hil.core.overload import CUTOFF as OV_CUTOFF
from hil.rig.loop_stages import ReplayRecord, record_datagram
from hil.runtime.fault_hooks import overload_on_time, runtime_alive, stall_at, stall_overload
from hil.runtime.safety import SS_CAUSE, SS_TICK, latch_overload
from hil.runtime.tick import Runtime, ingest_datagram


class LockstepWorld(NamedTuple):
    """The simulated world as the loop's source of poses and sink of drive (built by
    ``hil.rig.lockstep.build``)."""

    W: World  # plant, cameras' view, DAC ring the world reads, amplifier, actuators
    emu: EmulatorState  # the Vicon emulator
    F: WorldFaults  # the fault schedule and the world-side injectors' state
    mon: np.ndarray  # the world's view of the outputs after a cut-off (safe_monitor)
    ov: np.ndarray  # the executive's overload state (hil.core.overload), virtual time
    period_ns: int
    safe_v: float  # amplifier volts the outputs count as safe below
    rec: ReplayRecord  # the accepted datagrams, as a real-time flight records them
    # (room for none by default: a test replays a lockstep flight from them)


@njit(cache=True, inline="always")
def runtime_held(ctl: np.ndarray, stall_left: int, stall_onset: int, sched: np.ndarray,
                 k: int) -> bool:
    """Whether the runtime runs tick ``k``: not while an injected stall holds it
    (``ctl[stall_left]`` ticks left, ``ctl[stall_onset]`` its first tick), nor after
    an injected SIGKILL."""
    s_new = stall_at(sched, k)
    if s_new > 0:
        ctl[stall_left] = s_new
        ctl[stall_onset] = k
    return runtime_alive(sched, k) and ctl[stall_left] == 0


@njit(cache=True, inline="always")
def world_inputs(world: LockstepWorld, R: Runtime, k: int, t: float, alive: bool,
                 faulty: bool) -> bool:
    """The world's cameras (through the pose faults), the injected datagrams, then the
    emulator's datagrams due by ``t``, into the runtime's parser while it is alive.
    True when one carried a fresh pose. ``W.wclock`` caches (next camera frame time,
    next datagram release time) so the emulator is entered only when it has something
    to do."""
    W, emu, F = world.W, world.emu, world.F
    wclock, dgram = W.wclock, W.dgram
    if t + EPS_T >= wclock[0]:
        camera_frame(W, emu, t, k, F.sched, faulty)
    pose_new = False
    if alive and faulty:
        frame_now = R.vstate[VS_LAST_FRAME]
        for _ in range(malformed_count(F.sched, k)):
            nb = malformed_datagram(F.sched, k, F.frng, frame_now, F.fbuf)
            ingest_datagram(R, F.fbuf, nb, True)
        for _ in range(flood_count(F.sched, k)):
            nb = flood_datagram(F.sched, k, F.frng, R.want, frame_now + 1, F.fbuf)
            ingest_datagram(R, F.fbuf, nb, False)
    if t + EPS_T >= wclock[1]:
        while True:
            nb = release(emu, t, dgram)
            if nb <= 0:
                break
            if alive and ingest_datagram(R, dgram, nb, True):
                pose_new = True
                record_datagram(world.rec, k, dgram, nb, R.vstate[VS_LAST_FRAME])
        wclock[1] = next_release_time(emu)
    return pose_new


@njit(cache=True, inline="always")
def judge_virtual_time(world: LockstepWorld, ss: np.ndarray, ctl: np.ndarray,
                       stall_left: int, stall_onset: int, k: int, faulty: bool) -> None:
    """The executive's overload rule before tick ``k`` runs: an on-time tick, or the
    first tick after an injected stall, as late as that stall made it."""
    ov, period_ns = world.ov, world.period_ns
    if not faulty:
        if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
            latch_overload(ss, ov, k)
    elif ctl[stall_onset] >= 0 and ctl[stall_left] == 0 and ctl[stall_onset] < k:
        if stall_overload(ov, ctl[stall_onset], k - ctl[stall_onset], period_ns) == OV_CUTOFF:
            latch_overload(ss, ov, k)
        ctl[stall_onset] = -1
    else:
        if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
            latch_overload(ss, ov, k)


@njit(cache=True, inline="always")
def world_outputs(world: LockstepWorld, R: Runtime, k: int, faulty: bool) -> None:
    """The world's actuators and physics (disturbances on top), then its view of the
    outputs after a cut-off or the runtime's death."""
    W, F = world.W, world.F
    ss, mode, sched = R.ss, R.mode, F.sched
    world_physics(W, F, k, R.dt, mode, R.wrench, -1, faulty)
    ref_tick = -1
    if ss[SS_CAUSE] != 0:
        ref_tick = ss[SS_TICK]
    elif faulty and not runtime_alive(sched, k):
        ref_tick = sched[FS_ONSET + F_SIGKILL]
    if ref_tick >= 0:
        if mode == ACT_VOLTS:
            safe_monitor_update(world.mon, k, ref_tick, W.vamp, world.safe_v)
        else:
            safe_monitor_update(world.mon, k, ref_tick, W.u, 0.0)

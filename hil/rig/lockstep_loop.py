"""Lockstep: the runtime's tick and the world's stages interleaved in one compiled call.

``run_lockstep`` runs, per tick, the world's cameras and network (``firmware_sim.stages``,
the fault injectors of ``firmware_sim.faults``), the runtime's tick
(``hil.runtime.tick``), then the world's actuators and physics: every pose the runtime
sees has been encoded to datagram bytes by the emulator and parsed back by the
receiver's parser, so each simulated flight exercises the wire format. t = k*dt from an
integer tick count; nothing here reads the wall clock, creates a Python object or
allocates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.mocap.vicon_wire import VS_LAST_FRAME
from firmware_sim.faults import (
    WorldFaults,
    apply_driver_fault,
    flood_count,
    flood_datagram,
    malformed_count,
    malformed_datagram,
)
from firmware_sim.safe_monitor import safe_monitor_update
from firmware_sim.stages import World, camera_frame, world_physics
from firmware_sim.vicon_emulator import EPS_T, EmulatorState, next_release_time, release
from hil.core.faultspec import F_SIGKILL, FS_ONSET, N_FAULTS
from hil.core.overload import CUTOFF as OV_CUTOFF
from hil.core.unmanaged import unmanaged, unmanaged_all
from hil.runtime.fault_hooks import overload_on_time, runtime_alive, stall_at, stall_overload
from hil.runtime.safety import SS_CAUSE, SS_TICK, latch_overload
from hil.runtime.tick import Runtime, ingest_datagram, runtime_tick


@njit(cache=True)
def run_lockstep(k0: int, n_ticks: int, R: Runtime, W: World, emu: EmulatorState,
                 F: WorldFaults, ref: tuple, mon: np.ndarray, ov: np.ndarray,
                 lstate: np.ndarray, log: np.ndarray, limits: tuple) -> int:
    """Run ``n_ticks`` ticks from ``k0``; returns log rows written.

    ``R.ring`` is the DAC driver's output ring the runtime writes; ``W.ring`` the one the
    world reads (the same array for the loopback backend, a silent one for ``null``).
    ``W.wclock`` caches (next camera frame time, next datagram release time) so the
    emulator is only entered when it has something to do. ``ref`` is the reference
    (coef, knots, k_start). ``F.sched`` is the fault schedule (hil.core.faultspec);
    ``mon`` watches, from the world's side, that the outputs go and stay safe after a
    cut-off (or a runtime death). After a cut-off the world keeps running
    ``post_ticks`` ticks, the runtime latched, so the check can see it. ``lstate``
    (int64[4]) carries [rows written, stall ticks left, stall onset, post ticks left]
    across chunked calls. ``limits`` is (period_ns, outputs-safe volts, post_ticks).
    """
    # the caller owns every array for the whole call: drop the refcount traffic
    # (hil/core/unmanaged.py; halves what every compiled call costs)
    R = unmanaged_all(R)
    W = unmanaged_all(W)
    F = unmanaged_all(F)
    ref = unmanaged_all(ref)
    mon = unmanaged(mon)
    ov = unmanaged(ov)
    lstate = unmanaged(lstate)
    log = unmanaged(log)
    coef, knots, k_start = ref
    period_ns, safe_v, post_ticks = limits
    sched, ss, mode, dt = F.sched, R.ss, R.mode, R.dt
    wclock, dgram = W.wclock, W.dgram
    j = lstate[0]
    faulty = False  # nothing injected: the fault hooks are skipped (they cost ~20 % RTF)
    for i in range(N_FAULTS):
        if sched[FS_ONSET + i] >= 0:
            faulty = True
    for jj in range(n_ticks):
        k = k0 + jj
        t = k * dt
        if j >= log.shape[0] or lstate[3] == 0:
            break
        if faulty:
            apply_driver_fault(sched, k, R.ring)
        # world: cameras (through the pose faults), the network, the runtime
        if t + EPS_T >= wclock[0]:
            camera_frame(W, emu, t, k, sched, faulty)
        alive = True
        if faulty:
            s_new = stall_at(sched, k)
            if s_new > 0:
                lstate[1] = s_new
                lstate[2] = k
            alive = runtime_alive(sched, k) and lstate[1] == 0
        pose_new = False
        if alive and faulty:
            frame_now = R.vstate[VS_LAST_FRAME]
            for _ in range(malformed_count(sched, k)):
                nb = malformed_datagram(sched, k, F.frng, frame_now, F.fbuf)
                ingest_datagram(R, F.fbuf, nb, True)
            for _ in range(flood_count(sched, k)):
                nb = flood_datagram(sched, k, F.frng, R.want, frame_now + 1, F.fbuf)
                ingest_datagram(R, F.fbuf, nb, False)
        if t + EPS_T >= wclock[1]:
            while True:
                nb = release(emu, t, dgram)
                if nb <= 0:
                    break
                if alive and ingest_datagram(R, dgram, nb, True):
                    pose_new = True
            wclock[1] = next_release_time(emu)
        if alive:
            if not faulty:
                if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
            elif lstate[2] >= 0 and lstate[1] == 0 and lstate[2] < k:
                # the first tick after a stall: the executive sees how late it is
                if stall_overload(ov, lstate[2], k - lstate[2], period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
                lstate[2] = -1
            else:
                if overload_on_time(ov, k, period_ns) == OV_CUTOFF:
                    latch_overload(ss, ov, k)
            cause = runtime_tick(R, k, pose_new, coef, knots, k_start, W.px, log[j])
            j += 1
        else:
            cause = ss[SS_CAUSE]
            if lstate[1] > 0:
                lstate[1] -= 1
        # world: actuators and physics, disturbances on top
        world_physics(W, F, k, dt, mode, R.wrench, -1, faulty)
        # the world's view of the outputs after a cut-off (or the runtime's death)
        ref_tick = -1
        if ss[SS_CAUSE] != 0:
            ref_tick = ss[SS_TICK]
        elif faulty and not runtime_alive(sched, k):
            ref_tick = sched[FS_ONSET + F_SIGKILL]
        if ref_tick >= 0:
            if mode == ACT_VOLTS:
                safe_monitor_update(mon, k, ref_tick, W.vamp, safe_v)
            else:
                safe_monitor_update(mon, k, ref_tick, W.u, 0.0)
        if cause != 0 and lstate[3] < 0:
            lstate[3] = post_ticks
        elif lstate[3] > 0:
            lstate[3] -= 1
    lstate[0] = j
    return j

"""The world's stages: what physics does each tick, shared by lockstep and the world process.

``world_actuators``: the amplifier and the robot's actuators turn the DAC codes into a
wrench (or take the wrench directly). ``camera_frame``: the Vicon emulator captures the
plant's pose through the scheduled pose faults and refreshes its cached clocks. The
plant's own step is ``firmware_sim.plant.plant_step``. Nothing here reads the wall
clock, creates a Python object or allocates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.dac.ring import READ_DISARMED, READ_EMPTY, ring_peek_tick, ring_read
from firmware_sim.actuation import actuation_step
from firmware_sim.amplifier import amp_step
from firmware_sim.faults import apply_pose_faults, camera_running
from firmware_sim.plant import PX_POS, PX_R
from firmware_sim.vicon_emulator import capture, next_frame_time, next_release_time


@njit(cache=True)
def _due(ring: np.ndarray, cursor: np.ndarray, stamp_max: int) -> bool:
    """May the next unread sample be applied at tick ``stamp_max`` (-1: any tick)?"""
    if stamp_max < 0:
        return True
    nxt = ring_peek_tick(ring, cursor)
    return nxt == READ_DISARMED or 0 <= nxt <= stamp_max


@njit(cache=True)
def world_actuators(k: int, mode: int, wrench: np.ndarray, ring: np.ndarray,
                    cursor: np.ndarray, got: np.ndarray, got2: np.ndarray, ap: np.ndarray,
                    ast: np.ndarray, vamp: np.ndarray, actp: np.ndarray, acts: np.ndarray,
                    rec: np.ndarray, u: np.ndarray, stamp_max: int = -1) -> int:
    """What reaches the plant: the wrench itself, or what the DAC codes physically produce.

    The DAC is sampled as a real one is: the newest sample published by now counts,
    older unread ones are superseded, so a runtime that fell behind and caught up
    leaves no backlog (no added latency). ``stamp_max`` >= 0 takes only samples
    stamped up to that tick: a world process that wakes late then still applies the
    sample that was due at its tick, not a later one, so its own wake latency changes
    nothing it computes (lockstep passes -1: every sample there is due). ``got2`` is
    scratch for draining. Returns the read's result (the sample's tick stamp,
    READ_EMPTY or READ_DISARMED), 0 in wrench mode. An empty read is not a fresh
    update: the amplifier holds, and its watchdog counts towards zeroing the outputs.
    """
    if mode == ACT_VOLTS:
        r = ring_read(ring, cursor, got) if _due(ring, cursor, stamp_max) else READ_EMPTY
        while r >= 0 and _due(ring, cursor, stamp_max):
            nxt = ring_read(ring, cursor, got2)
            if nxt == READ_EMPTY:
                break
            r = nxt  # a newer sample, or READ_DISARMED with the safe codes
            for i in range(got.shape[0]):
                got[i] = got2[i]
            if nxt < 0:
                break
        amp_step(ap, ast, got, 0 if r == READ_EMPTY else 1, vamp)
        actuation_step(actp, acts, vamp, k, u, rec)
        return r
    for i in range(4):
        u[i] = wrench[i]
    return 0


@njit(cache=True)
def world_camera(t: float, emu, px: np.ndarray, epos: np.ndarray, erot: np.ndarray,
                 evis: np.ndarray) -> None:
    """The cameras see the plant: a Tracker frame is captured when one is due."""
    for i in range(3):
        epos[0, i] = px[PX_POS + i]
        for j in range(3):
            erot[0, i, j] = px[PX_R + 3 * i + j]
    capture(emu, t, epos, erot, evis)


@njit(cache=True)
def world_camera_faulted(t: float, k: int, emu, px: np.ndarray, epos: np.ndarray,
                         erot: np.ndarray, evis: np.ndarray, sched: np.ndarray) -> None:
    """The cameras see the plant, through the scheduled pose faults (teleport, NaN,
    the emulator stopping)."""
    for i in range(3):
        epos[0, i] = px[PX_POS + i]
        for j in range(3):
            erot[0, i, j] = px[PX_R + 3 * i + j]
    apply_pose_faults(sched, k, epos, erot)
    if camera_running(sched, k):
        capture(emu, t, epos, erot, evis)


@njit(cache=True)
def camera_frame(t: float, k: int, emu, px: np.ndarray, epos: np.ndarray, erot: np.ndarray,
                 evis: np.ndarray, sched: np.ndarray, faulty: bool,
                 wclock: np.ndarray) -> None:
    """Capture the due Tracker frame and refresh the cached emulator clocks.

    Call only when ``t + EPS_T >= wclock[0]``: ``wclock`` holds (next camera frame
    time, next datagram release time) precisely so that the emulator, whose array-tuple
    state costs ~0.8 us to pass into any call, is entered only when it has something to
    do. With ``faulty`` the pose faults of ``sched`` apply.
    """
    if faulty:
        world_camera_faulted(t, k, emu, px, epos, erot, evis, sched)
    else:
        world_camera(t, emu, px, epos, erot, evis)
    wclock[0] = next_frame_time(emu)
    wclock[1] = next_release_time(emu)

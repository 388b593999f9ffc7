"""The world's stages: what physics does each tick, shared by lockstep and the world process.

``world_actuators``: the amplifier and the robot's actuators turn the DAC codes into a
wrench (or take the wrench directly); ``world_physics`` adds the plant's step and the
scheduled disturbances. ``camera_frame``: the Vicon emulator captures the
plant's pose through the scheduled pose faults and refreshes its cached clocks. The
plant's own step is ``firmware_sim.plant.plant_step``. Nothing here reads the wall
clock, creates a Python object or allocates.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.drive_signal import ACT_VOLTS
from drivers.dac.ring import READ_DISARMED, READ_EMPTY, ring_peek_tick, ring_read
from firmware_sim.actuation import actuation_step
from firmware_sim.amplifier import amp_fault_line, amp_step
from firmware_sim.faults import (
    WorldFaults,
    apply_disturbance,
    apply_plant_faults,
    apply_pose_faults,
    camera_running,
)
from firmware_sim.plant import PX_POS, PX_R, plant_step
from firmware_sim.vicon_emulator import (
    EmulatorState,
    capture,
    next_frame_time,
    next_release_time,
)


class World(NamedTuple):
    """Every array of the simulated world but the emulator's, in one argument
    (``hil.rig.assembly`` builds them); lockstep and the world process run the same
    stages on it. The emulator (an ``EmulatorState``, costly to pass into a call) is
    its own argument, handed only to the stages that use it."""

    pp: np.ndarray  # plant parameters
    px: np.ndarray  # plant state (PX_*)
    pwork: np.ndarray  # integrator scratch
    u: np.ndarray  # the wrench reaching the plant
    epos: np.ndarray  # (1, 3) what the cameras see
    erot: np.ndarray  # (1, 3, 3)
    evis: np.ndarray  # (1,) visible
    wclock: np.ndarray  # (next camera frame, next datagram release), s
    dgram: np.ndarray  # uint8: the emulator's outgoing datagram
    ring: np.ndarray  # the DAC ring the world reads
    cursor: np.ndarray  # its read cursor
    got: np.ndarray  # the codes read
    got2: np.ndarray  # draining scratch
    ap: np.ndarray  # amplifier parameters
    ast: np.ndarray  # amplifier state
    vamp: np.ndarray  # amplifier output voltages
    actp: np.ndarray  # actuation parameters
    acts: np.ndarray  # actuation state
    rec: np.ndarray  # actuation record (per-wingbeat means)


def world_bundle(w: dict, dgram: np.ndarray) -> World:
    """The :class:`World` of ``build_world``'s dict, with the emulator's ``dgram``."""
    return World(**{name: w["world_ring" if name == "ring" else name]
                    for name in World._fields if name != "dgram"}, dgram=dgram)


@njit(cache=True)
def _due(ring: np.ndarray, cursor: np.ndarray, stamp_max: int) -> bool:
    """May the next unread sample be applied at tick ``stamp_max`` (-1: any tick)?"""
    if stamp_max < 0:
        return True
    nxt = ring_peek_tick(ring, cursor)
    return nxt == READ_DISARMED or 0 <= nxt <= stamp_max


@njit(cache=True)
def world_actuators(W: World, k: int, mode: int, wrench: np.ndarray,
                    stamp_max: int = -1) -> int:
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
    ring, cursor, got, got2, u = W.ring, W.cursor, W.got, W.got2, W.u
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
        amp_step(W.ap, W.ast, got, 0 if r == READ_EMPTY else 1, W.vamp)
        amp_fault_line(W.ast, ring)
        actuation_step(W.actp, W.acts, W.vamp, k, u, W.rec)
        return r
    for i in range(4):
        u[i] = wrench[i]
    return 0


@njit(cache=True, inline="always")  # one call per lockstep tick: no call overhead
def world_physics(W: World, F: WorldFaults, k: int, dt: float, mode: int, wrench: np.ndarray,
                  stamp_max: int, faulty: bool) -> int:
    """One tick of physics: the actuators (``world_actuators``), the plant's step, and
    with ``faulty`` the scheduled push/torque on top. Returns the DAC read's result."""
    r = world_actuators(W, k, mode, wrench, stamp_max)
    plant_step(W.pp, W.px, W.u, k * dt, dt, W.pwork)
    if faulty and apply_plant_faults(F.sched, k, F.fforce, F.ftorque):
        apply_disturbance(W.pp, W.px, F.fforce, F.ftorque, dt)
    return r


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
def camera_frame(W: World, emu: EmulatorState, t: float, k: int, sched: np.ndarray,
                 faulty: bool) -> None:
    """Capture the due Tracker frame and refresh the cached emulator clocks.

    Call only when ``t + EPS_T >= wclock[0]``: ``wclock`` holds (next camera frame
    time, next datagram release time) precisely so that the emulator, whose array-tuple
    state costs ~0.8 us to pass into any call, is entered only when it has something to
    do. With ``faulty`` the pose faults of ``sched`` apply.
    """
    if faulty:
        world_camera_faulted(t, k, emu, W.px, W.epos, W.erot, W.evis, sched)
    else:
        world_camera(t, emu, W.px, W.epos, W.erot, W.evis)
    W.wclock[0] = next_frame_time(emu)
    W.wclock[1] = next_release_time(emu)

"""Fault injection on the world's side: the per-tick injectors of the fault schedule.

Every helper here is ``@njit(cache=True)`` and allocation-free, so the lockstep loop
(and the real-time world) applies faults inside its compiled loop. Faults are applied
on the *world* side - the cameras, the network, the plant, the DAC backend - and the
runtime only ever sees their consequences; that is what makes a cut-off a test of
the supervisor rather than of the injector. The schedule and its spec syntax are
``hil.core.faultspec``; what a fault does to the runtime's own process (a stall, a
signal, its death) is ``hil.runtime.fault_hooks``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from drivers.dac.ring import H_DRIVER_ERROR
from drivers.mocap.vicon_wire import (
    HEADER_SIZE,
    ITEM_HEADER_SIZE,
    ITEM_OBJECT,
    NAME_SIZE,
    OBJECT_DATA_SIZE,
    OBJECT_ITEM_SIZE,
    REJ_FRAME_ORDER,
    REJ_ITEM_SIZE,
    REJ_ITEMS_OVERRUN,
    REJ_NON_FINITE,
    REJ_OUT_OF_BOUND,
    REJ_SHORT,
    REJ_SOURCE,
    wr_f64,
)
from firmware_sim.plant import PP_J, PP_MASS, PX_OMEGA, PX_VEL
from hil.core.faultspec import (
    F_DRIVER_ERROR,
    F_FLOOD,
    F_FLYAWAY,
    F_MALFORMED,
    F_NAN,
    F_STALE_POSE,
    F_TELEPORT,
    F_TILT,
    FS_DRIVER_CODE,
    FS_FLOOD_RATE,
    FS_MALFORMED_RATE,
    FS_ONSET,
    FS_PUSH,
    FS_TELEPORT,
    FS_TORQUE,
    fault_active,
)
from hil.core.rng import uniform

# ---- malformation classes (malformed_of_class) and the reject each must produce ------
MAL_SHORT = 0
MAL_ITEMS_OVERRUN = 1
MAL_ITEM_SIZE = 2
MAL_NON_FINITE = 3
MAL_OUT_OF_BOUND = 4
MAL_OLD_FRAME = 5
N_MAL = 6
MAL_NAMES = ("short", "items-overrun", "item-size-overrun", "non-finite", "out-of-bound",
             "old-frame")
MAL_REJECT = (REJ_SHORT, REJ_ITEMS_OVERRUN, REJ_ITEM_SIZE, REJ_NON_FINITE, REJ_OUT_OF_BOUND,
              REJ_FRAME_ORDER)
FLOOD_REJECT = REJ_SOURCE
MAL_DATAGRAM_BYTES = HEADER_SIZE + OBJECT_ITEM_SIZE  # every generator fits in 80 bytes
OUT_OF_BOUND_MM = 1.0e9  # 1000 km: beyond any pos_bound_m

class WorldFaults(NamedTuple):
    """The fault schedule and the injectors' scratch, in one argument."""

    sched: np.ndarray  # hil.core.faultspec schedule
    frng: np.ndarray  # the injected datagrams' random stream (hil.core.rng)
    fbuf: np.ndarray  # uint8: an injected datagram
    fforce: np.ndarray  # this tick's disturbance force, N
    ftorque: np.ndarray  # and torque, N m


@njit(cache=True)
def camera_running(sched: np.ndarray, k: int) -> bool:
    """False once ``stale-pose`` began: the emulator captures no more frames."""
    return not fault_active(sched, F_STALE_POSE, k)


@njit(cache=True)
def apply_pose_faults(sched: np.ndarray, k: int, pos: np.ndarray, rot: np.ndarray) -> None:
    """Corrupt the camera's true pose of object 0 (``pos[1, 3]``, ``rot[1, 3, 3]``).

    Call between filling the emulator's input arrays and ``capture``. ``teleport``
    adds its offset (the measurement stays jumped, like a marker swap); ``nan`` makes
    x non-finite (the emulator encodes it; the parser must reject it).
    """
    if fault_active(sched, F_TELEPORT, k):
        for i in range(3):
            pos[0, i] += sched[FS_TELEPORT + i]
    if fault_active(sched, F_NAN, k):
        pos[0, 0] = np.nan


@njit(cache=True)
def apply_plant_faults(sched: np.ndarray, k: int, force_out: np.ndarray,
                       torque_out: np.ndarray) -> bool:
    """This tick's disturbance: world force (N) and body torque (N m); True if any."""
    push = fault_active(sched, F_FLYAWAY, k)
    tip = fault_active(sched, F_TILT, k)
    for i in range(3):
        force_out[i] = sched[FS_PUSH + i] if push else 0.0
        torque_out[i] = sched[FS_TORQUE + i] if tip else 0.0
    return push or tip


@njit(cache=True)
def apply_disturbance(pp: np.ndarray, px: np.ndarray, force: np.ndarray,
                      torque: np.ndarray, dt: float) -> None:
    """Add the disturbance's impulse over one tick to the plant state (after plant_step).

    The plant has no disturbance input, so the world adds ``F dt / m`` to the velocity
    and ``tau dt / J`` to the body rates - first order in dt, exact for the impulse -
    rather than through ``u``, which must stay what the actuators produce (the world's
    outputs-safe check reads it).
    """
    m = pp[PP_MASS]
    for i in range(3):
        px[PX_VEL + i] += force[i] * dt / m
        px[PX_OMEGA + i] += torque[i] * dt / pp[PP_J + i]


@njit(cache=True)
def apply_driver_fault(sched: np.ndarray, k: int, ring: np.ndarray) -> bool:
    """While ``driver-error`` is active the backend reports its error in the ring header."""
    if fault_active(sched, F_DRIVER_ERROR, k):
        ring[H_DRIVER_ERROR] = np.int64(sched[FS_DRIVER_CODE])
        return True
    return False


@njit(cache=True)
def _count_at(sched: np.ndarray, kind: int, rate_slot: int, k: int) -> int:
    """Datagrams due at tick ``k`` for a rate (per tick) fault: stateless and exact."""
    if not fault_active(sched, kind, k):
        return 0
    j = k - sched[FS_ONSET + kind]
    r = sched[rate_slot]
    return int(np.floor((j + 1) * r + 1e-9) - np.floor(j * r + 1e-9))


@njit(cache=True)
def flood_count(sched: np.ndarray, k: int) -> int:
    """Foreign datagrams to deliver at tick ``k``."""
    return _count_at(sched, F_FLOOD, FS_FLOOD_RATE, k)


@njit(cache=True)
def malformed_count(sched: np.ndarray, k: int) -> int:
    """Malformed datagrams to deliver at tick ``k``."""
    return _count_at(sched, F_MALFORMED, FS_MALFORMED_RATE, k)


@njit(cache=True)
def _object_datagram(buf: np.ndarray, frame: int, n_items: int, size: int, x_mm: float,
                     y_mm: float, z_mm: float, a: float, b: float, c: float) -> int:
    """Header + one object item (80 bytes) with the given header fields and values.

    The 24 name bytes are left to the caller (``_put_name`` / ``_noise_name``).
    """
    fn = np.int64(frame) & np.int64(0xFFFFFFFF)
    for i in range(4):
        buf[i] = np.uint8((fn >> (8 * i)) & 0xFF)
    buf[4] = np.uint8(n_items)
    off = HEADER_SIZE
    buf[off] = np.uint8(ITEM_OBJECT)
    buf[off + 1] = np.uint8(size & 0xFF)
    buf[off + 2] = np.uint8((size >> 8) & 0xFF)
    body = off + ITEM_HEADER_SIZE + NAME_SIZE
    wr_f64(buf, body, x_mm)
    wr_f64(buf, body + 8, y_mm)
    wr_f64(buf, body + 16, z_mm)
    wr_f64(buf, body + 24, a)
    wr_f64(buf, body + 32, b)
    wr_f64(buf, body + 40, c)
    return MAL_DATAGRAM_BYTES


_NAME_OFF = HEADER_SIZE + ITEM_HEADER_SIZE
_VALUES_OFF = _NAME_OFF + NAME_SIZE


@njit(cache=True)
def _put_name(buf: np.ndarray, name: np.ndarray) -> None:
    for j in range(NAME_SIZE):
        buf[_NAME_OFF + j] = name[j] if j < name.shape[0] else np.uint8(0)


@njit(cache=True)
def _noise_name(rng: np.ndarray, buf: np.ndarray) -> None:
    """A random lower-case name: a malformed datagram names no real object."""
    for j in range(NAME_SIZE):
        buf[_NAME_OFF + j] = np.uint8(97 + int(uniform(rng) * 26.0))


@njit(cache=True)
def malformed_of_class(cls: int, rng: np.ndarray, frame_now: int, buf: np.ndarray) -> int:
    """One datagram of malformation class ``cls`` (MAL_*) in ``buf``; returns its bytes.

    Each is built to fail exactly one check of ``parse_datagram`` (``MAL_REJECT[cls]``),
    everything before it being valid, so the receiver's reject counters can be checked
    class by class. ``frame_now`` is the newest frame number the emulator has produced
    (the old-frame class goes 1000+ frames behind it).
    """
    x = (uniform(rng) - 0.5) * 200.0  # mm, inside any volume
    y = (uniform(rng) - 0.5) * 200.0
    z = uniform(rng) * 200.0
    fr = frame_now + 1 + int(uniform(rng) * 100.0)  # plausible (future) frame number
    if cls == MAL_SHORT:
        n = int(uniform(rng) * HEADER_SIZE)  # 0..4 bytes
        for i in range(n):
            buf[i] = np.uint8(int(uniform(rng) * 256.0))
        return n
    if cls == MAL_ITEMS_OVERRUN:
        # promises 2..255 items but carries one: the second item header is missing
        n_items = 2 + int(uniform(rng) * 254.0)
        nb = _object_datagram(buf, fr, n_items, OBJECT_DATA_SIZE, x, y, z, 0.0, 0.0, 0.0)
        _noise_name(rng, buf)
        return nb
    if cls == MAL_ITEM_SIZE:
        # ItemDataSize beyond the datagram, or an object body shorter than 72 bytes
        if uniform(rng) < 0.5:
            size = OBJECT_DATA_SIZE + 1 + int(uniform(rng) * 1000.0)
        else:
            size = int(uniform(rng) * OBJECT_DATA_SIZE)
        nb = _object_datagram(buf, fr, 1, size, x, y, z, 0.0, 0.0, 0.0)
        _noise_name(rng, buf)
        return nb
    if cls == MAL_NON_FINITE:
        nb = _object_datagram(buf, fr, 1, OBJECT_DATA_SIZE, x, y, z, 0.0, 0.0, 0.0)
        _noise_name(rng, buf)
        j = int(uniform(rng) * 6.0)
        u = uniform(rng)
        bad = np.nan if u < 0.5 else (np.inf if u < 0.75 else -np.inf)
        wr_f64(buf, _VALUES_OFF + 8 * j, bad)
        return nb
    if cls == MAL_OUT_OF_BOUND:
        j = int(uniform(rng) * 3.0)
        v = OUT_OF_BOUND_MM * (1.0 + uniform(rng))
        if uniform(rng) < 0.5:
            v = -v
        nb = _object_datagram(buf, fr, 1, OBJECT_DATA_SIZE, x, y, z, 0.0, 0.0, 0.0)
        _noise_name(rng, buf)
        wr_f64(buf, _VALUES_OFF + 8 * j, v)
        return nb
    # MAL_OLD_FRAME: a valid datagram whose frame number is well behind the stream
    old = frame_now - 1000 - int(uniform(rng) * 1.0e6)
    nb = _object_datagram(buf, old, 1, OBJECT_DATA_SIZE, x, y, z, 0.0, 0.0, 0.0)
    _noise_name(rng, buf)
    return nb


@njit(cache=True)
def malformed_datagram(sched: np.ndarray, k: int, rng: np.ndarray, frame_now: int,
                       buf: np.ndarray) -> int:
    """One malformed datagram of a random class (seeded ``rng``); 0 if the fault is off."""
    if not fault_active(sched, F_MALFORMED, k):
        return 0
    cls = int(uniform(rng) * N_MAL)
    if cls >= N_MAL:
        cls = N_MAL - 1
    return malformed_of_class(cls, rng, frame_now, buf)


@njit(cache=True)
def flood_datagram(sched: np.ndarray, k: int, rng: np.ndarray, name: np.ndarray,
                   frame_now: int, buf: np.ndarray) -> int:
    """A well-formed Tracker datagram for ``name`` with a wrong pose and a future frame.

    Deliver it with ``source_ok = False`` (it comes from another socket): the receiver
    must reject it by source before it can poison the pose or the frame-number state.
    """
    if not fault_active(sched, F_FLOOD, k):
        return 0
    x = (uniform(rng) - 0.5) * 2000.0
    y = (uniform(rng) - 0.5) * 2000.0
    z = uniform(rng) * 2000.0
    fr = frame_now + 1 + int(uniform(rng) * 1.0e6)
    nb = _object_datagram(buf, fr, 1, OBJECT_DATA_SIZE, x, y, z,
                          uniform(rng), uniform(rng), uniform(rng))
    _put_name(buf, name)
    return nb

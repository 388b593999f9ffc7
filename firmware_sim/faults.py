"""Fault injection: ``--inject FAULT@T_S`` specs -> a compiled schedule -> per-tick helpers.

The schedule is one float64 array (``FS_N``) the world's tick reads: the onset tick
and duration of each fault kind, then the fault parameters. Every helper here is
``@njit(cache=True)`` and allocation-free, so the lockstep kernel (and the real-time
world) applies faults inside its compiled loop. Faults are applied on the *world*
side - the cameras, the network, the plant, the DAC backend, the process - and the
runtime only ever sees their consequences; that is what makes a cut-off a test of
the supervisor rather than of the injector.

Spec syntax (repeatable, one onset per kind)::

    FAULT@T_S[:key=value[:key=value ...]]     e.g.  teleport@1.5:offset=0,0.3,0
                                                     stall@2:ticks=200  flood@1:rate=2e4

``DETECTION`` is the fault matrix's table: which condition is meant to catch each
fault, the cut-off cause expected, and the ticks from onset to cut-off expected under
the configuration (``expected_ticks``). ``detect_ticks``/``attribute`` turn a flight's
cut-off tick into the JSON ``cutoff.detect_ticks``; ``safe_monitor_*`` verify from the
world's side that the outputs really went safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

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
    _wr_f64,
)
from firmware_sim.plant import PP_J, PP_MASS, PX_OMEGA, PX_VEL
from hil.core.overload import overload_update
from hil.core.rng import uniform
from hil.runtime.safety import H_DRIVER_ERROR, KILL_SIGINT, KILL_SIGTERM

# ---- fault kinds (index into the schedule's onset/duration blocks) -------------------
F_STALE_POSE = 0  # the emulator stops producing frames
F_FLOOD = 1  # datagram flood from a foreign source
F_MALFORMED = 2  # storm of bad datagrams from the allowed source
F_TELEPORT = 3  # the measured pose jumps by an offset (and stays jumped)
F_NAN = 4  # the measured pose becomes non-finite
F_FLYAWAY = 5  # an external force pushes the robot out of the volume
F_TILT = 6  # an external torque tips the robot
F_STALL = 7  # the runtime loop is held for several periods
F_SIGTERM = 8
F_SIGINT = 9
F_SIGKILL = 10  # the runtime process dies: only the amplifier watchdog acts
F_DRIVER_ERROR = 11  # the DAC backend fails a write (sets ring[H_DRIVER_ERROR])
N_FAULTS = 12

FAULT_NAMES = ("stale-pose", "flood", "malformed", "teleport", "nan", "flyaway", "tilt",
               "stall", "sigterm", "sigint", "sigkill", "driver-error")
FAULT_KIND = {n: i for i, n in enumerate(FAULT_NAMES)}

# ---- schedule layout (float64[FS_N]) -------------------------------------------------
FS_ONSET = 0  # N_FAULTS onset ticks (-1 = not injected)
FS_DUR = N_FAULTS  # N_FAULTS durations in ticks (-1 = until the end of the flight)
FS_TELEPORT = 2 * N_FAULTS  # 3: position offset, m
FS_PUSH = FS_TELEPORT + 3  # 3: world-frame force, N
FS_TORQUE = FS_PUSH + 3  # 3: body torque, N m
FS_FLOOD_RATE = FS_TORQUE + 3  # datagrams per tick
FS_MALFORMED_RATE = FS_FLOOD_RATE + 1  # datagrams per tick
FS_DRIVER_CODE = FS_MALFORMED_RATE + 1  # error code the backend stores
FS_N = 40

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

# Defaults of the proposed [faults] config table (parameters a spec may override).
DEFAULTS: dict[str, Any] = {
    "teleport_offset_m": [0.3, 0.0, 0.0],  # leaves the 0.3 m volume from anywhere inside
    "flyaway_force_N": [2.0e-3, 0.0, 0.0],  # ~2.5 g on 80 mg: beyond the lateral authority
    "flyaway_s": 0.0,  # 0 = until the end
    "tilt_torque_N_m": [3.0e-6, 0.0, 0.0],  # 3x the roll authority (1e-6 N m)
    "tilt_s": 0.0,
    "stall_s": 0.015,  # 150 ticks: past the default overload rate limit (100 in 1 s)
    "flood_rate_hz": 2.0e4,  # 2 foreign datagrams per tick
    "flood_s": 0.0,
    "malformed_rate_hz": 5.0e3,  # one bad datagram every other tick
    "malformed_s": 0.0,
    "driver_error_code": 1,
}


class FaultSpecError(ValueError):
    """A bad ``--inject`` spec; the message is one line naming the spec."""


@dataclass(frozen=True)
class _Param:
    key: str
    slot: int
    n: int
    scale: str  # "": as is; "tick": seconds -> ticks of duration; "rate": Hz -> per tick


# spec keys per fault (dur: duration in seconds; ticks: duration in ticks)
_PARAMS: dict[int, tuple[_Param, ...]] = {
    F_TELEPORT: (_Param("offset", FS_TELEPORT, 3, ""),),
    F_FLYAWAY: (_Param("force", FS_PUSH, 3, ""), _Param("dur", FS_DUR + F_FLYAWAY, 1, "tick")),
    F_TILT: (_Param("torque", FS_TORQUE, 3, ""), _Param("dur", FS_DUR + F_TILT, 1, "tick")),
    F_STALL: (_Param("dur", FS_DUR + F_STALL, 1, "tick"),
              _Param("ticks", FS_DUR + F_STALL, 1, "")),
    F_FLOOD: (_Param("rate", FS_FLOOD_RATE, 1, "rate"),
              _Param("dur", FS_DUR + F_FLOOD, 1, "tick")),
    F_MALFORMED: (_Param("rate", FS_MALFORMED_RATE, 1, "rate"),
                  _Param("dur", FS_DUR + F_MALFORMED, 1, "tick")),
    F_DRIVER_ERROR: (_Param("code", FS_DRIVER_CODE, 1, ""),),
}


def _dur_ticks(s: float, dt: float) -> int:
    """Seconds -> duration ticks; 0 (or less) means until the end (-1)."""
    return -1 if s <= 0 else max(1, round(s / dt))


def new_schedule(dt: float, defaults: dict[str, Any] | None = None) -> np.ndarray:
    """An empty schedule (nothing injected) carrying the ``[faults]`` default parameters."""
    d = {**DEFAULTS, **(defaults or {})}
    s = np.zeros(FS_N)
    s[FS_ONSET:FS_ONSET + N_FAULTS] = -1.0
    s[FS_DUR:FS_DUR + N_FAULTS] = -1.0
    s[FS_TELEPORT:FS_TELEPORT + 3] = d["teleport_offset_m"]
    s[FS_PUSH:FS_PUSH + 3] = d["flyaway_force_N"]
    s[FS_TORQUE:FS_TORQUE + 3] = d["tilt_torque_N_m"]
    s[FS_DUR + F_FLYAWAY] = _dur_ticks(d["flyaway_s"], dt)
    s[FS_DUR + F_TILT] = _dur_ticks(d["tilt_s"], dt)
    s[FS_DUR + F_STALL] = max(1, round(d["stall_s"] / dt))
    s[FS_FLOOD_RATE] = d["flood_rate_hz"] * dt
    s[FS_DUR + F_FLOOD] = _dur_ticks(d["flood_s"], dt)
    s[FS_MALFORMED_RATE] = d["malformed_rate_hz"] * dt
    s[FS_DUR + F_MALFORMED] = _dur_ticks(d["malformed_s"], dt)
    s[FS_DRIVER_CODE] = int(d["driver_error_code"])
    return s


def _number(spec: str, what: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FaultSpecError(f"--inject {spec!r}: {what} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise FaultSpecError(f"--inject {spec!r}: {what} must be finite, got {text!r}")
    return v


def add_fault(sched: np.ndarray, spec: str, dt: float) -> int:
    """Parse one ``FAULT@T_S[:key=value...]`` into ``sched``; returns the fault kind."""
    text = spec.strip()
    head, _, rest = text.partition(":")
    name, at, t_text = head.partition("@")
    name = name.strip().lower()
    if not at or not name or not t_text.strip():
        raise FaultSpecError(f"--inject {spec!r}: expected FAULT@T_S (e.g. teleport@1.5)")
    if name not in FAULT_KIND:
        raise FaultSpecError(f"--inject {spec!r}: unknown fault {name!r}; "
                             f"one of {', '.join(FAULT_NAMES)}")
    kind = FAULT_KIND[name]
    t = _number(spec, "T_S", t_text.strip())
    if t < 0:
        raise FaultSpecError(f"--inject {spec!r}: T_S must be >= 0 s, got {t:g}")
    if sched[FS_ONSET + kind] >= 0:
        raise FaultSpecError(f"--inject {spec!r}: {name} already injected (one onset per fault)")
    params = {p.key: p for p in _PARAMS.get(kind, ())}
    for item in (rest.split(":") if rest else []):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise FaultSpecError(f"--inject {spec!r}: parameter {item!r} is not key=value")
        if key not in params:
            allowed = ", ".join(params) or "none"
            raise FaultSpecError(f"--inject {spec!r}: {name} has no parameter {key!r} "
                                 f"(allowed: {allowed})")
        p = params[key]
        parts = val.split(",")
        if len(parts) != p.n:
            raise FaultSpecError(f"--inject {spec!r}: {key} needs {p.n} value(s), "
                                 f"got {len(parts)}")
        vals = [_number(spec, key, x.strip()) for x in parts]
        if p.scale == "tick":
            sched[p.slot] = _dur_ticks(vals[0], dt)
        elif p.scale == "rate":
            if vals[0] < 0:
                raise FaultSpecError(f"--inject {spec!r}: rate must be >= 0 Hz")
            sched[p.slot] = vals[0] * dt
        elif p.n == 1:
            if key == "ticks" and (vals[0] < 1 or vals[0] != int(vals[0])):
                raise FaultSpecError(f"--inject {spec!r}: ticks must be a whole number >= 1")
            if key == "code" and (vals[0] == 0 or vals[0] != int(vals[0])):
                raise FaultSpecError(f"--inject {spec!r}: code must be a non-zero integer")
            sched[p.slot] = vals[0]
        else:
            sched[p.slot:p.slot + p.n] = vals
    sched[FS_ONSET + kind] = round(t / dt)
    return kind


def parse_injections(specs: list[str] | tuple[str, ...], dt: float,
                     defaults: dict[str, Any] | None = None) -> np.ndarray:
    """The schedule for a list of ``--inject`` specs (empty list: nothing injected)."""
    sched = new_schedule(dt, defaults)
    for spec in specs:
        add_fault(sched, spec, dt)
    return sched


def injected(sched: np.ndarray) -> list[tuple[str, int]]:
    """(fault name, onset tick) of every injected fault, by onset."""
    out = [(FAULT_NAMES[i], int(sched[FS_ONSET + i])) for i in range(N_FAULTS)
           if sched[FS_ONSET + i] >= 0]
    return sorted(out, key=lambda x: x[1])


def signal_onsets(sched: np.ndarray) -> list[tuple[int, int]]:
    """(onset tick, KILL_* code) of the sigint/sigterm faults, by onset.

    Lockstep runs one compiled call per chunk; the driver splits the run at each
    onset, sends the real signal to its own process (``os.kill``) so the installed
    handler runs, and continues: the next tick's ``supervise_inputs`` sees the word.
    """
    out = []
    for kind, code in ((F_SIGINT, KILL_SIGINT), (F_SIGTERM, KILL_SIGTERM)):
        if sched[FS_ONSET + kind] >= 0:
            out.append((int(sched[FS_ONSET + kind]), code))
    return sorted(out)


# ---- compiled per-tick helpers ---------------------------------------------------------
@njit(cache=True)
def fault_active(sched: np.ndarray, kind: int, k: int) -> bool:
    """True while fault ``kind`` is in effect at tick ``k`` (onset <= k < onset + dur)."""
    on = sched[FS_ONSET + kind]
    if on < 0 or k < on:
        return False
    d = sched[FS_DUR + kind]
    return d < 0 or k < on + d


@njit(cache=True)
def camera_running(sched: np.ndarray, k: int) -> bool:
    """False once ``stale-pose`` began: the emulator captures no more frames."""
    return not fault_active(sched, F_STALE_POSE, k)


@njit(cache=True)
def runtime_alive(sched: np.ndarray, k: int) -> bool:
    """False from the ``sigkill`` onset: the runtime process is gone, no tick runs."""
    on = sched[FS_ONSET + F_SIGKILL]
    return on < 0 or k < on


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
def stall_at(sched: np.ndarray, k: int) -> int:
    """Ticks the runtime is held for when a stall starts at tick ``k`` (else 0)."""
    if sched[FS_ONSET + F_STALL] == k:
        return int(sched[FS_DUR + F_STALL])
    return 0


@njit(cache=True)
def stall_overload(ov: np.ndarray, k: int, stall: int, period_ns: int) -> int:
    """Account a tick ``k`` that ended ``stall`` periods late; overload_update's action.

    Lockstep has no clock, so the executive's policy is fed the timestamps a real
    stall would produce: scheduled = start = k * period, end = (k + stall) * period + 1.
    """
    sched_ns = k * period_ns
    return overload_update(ov, sched_ns, sched_ns, sched_ns + stall * period_ns + 1, period_ns)


@njit(cache=True)
def overload_on_time(ov: np.ndarray, k: int, period_ns: int) -> int:
    """Account a lockstep tick that was on time (keeps the executive's window honest)."""
    sched_ns = k * period_ns
    return overload_update(ov, sched_ns, sched_ns, sched_ns, period_ns)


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
    _wr_f64(buf, body, x_mm)
    _wr_f64(buf, body + 8, y_mm)
    _wr_f64(buf, body + 16, z_mm)
    _wr_f64(buf, body + 24, a)
    _wr_f64(buf, body + 32, b)
    _wr_f64(buf, body + 40, c)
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
        _wr_f64(buf, _VALUES_OFF + 8 * j, bad)
        return nb
    if cls == MAL_OUT_OF_BOUND:
        j = int(uniform(rng) * 3.0)
        v = OUT_OF_BOUND_MM * (1.0 + uniform(rng))
        if uniform(rng) < 0.5:
            v = -v
        nb = _object_datagram(buf, fr, 1, OBJECT_DATA_SIZE, x, y, z, 0.0, 0.0, 0.0)
        _noise_name(rng, buf)
        _wr_f64(buf, _VALUES_OFF + 8 * j, v)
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


# ---- world-side verification that the outputs went safe ------------------------------------
MON_REF = 0  # reference tick (cut-off tick, or sigkill onset); -1 = none yet
MON_SAFE_TICK = 1  # first tick >= ref with every output below threshold (-1 = never)
MON_MAX_AFTER_SAFE = 2  # largest |output| seen after MON_SAFE_TICK (re-drive detector)
MON_MAX_AFTER_REF = 3  # largest |output| seen from ref on
MON_TICKS = 4  # ticks observed from ref on
MON_N = 8


def safe_monitor_new() -> np.ndarray:
    """World-side outputs-safe monitor state (float64[MON_N])."""
    m = np.zeros(MON_N)
    m[MON_REF] = -1.0
    m[MON_SAFE_TICK] = -1.0
    return m


@njit(cache=True)
def safe_monitor_update(mon: np.ndarray, k: int, ref_tick: int, outputs: np.ndarray,
                        threshold: float) -> None:
    """Watch what physically leaves the actuator stage, from ``ref_tick`` on.

    ``outputs`` is the world's own measurement: the amplifier's output volts (volts
    mode) or the wrench delivered to the plant (wrench mode) - never the runtime's
    codes - so a safe verdict cannot come from the runtime's belief.
    """
    if ref_tick < 0 or k < ref_tick:
        return
    if mon[MON_REF] < 0:
        mon[MON_REF] = ref_tick
    peak = 0.0
    for i in range(outputs.shape[0]):
        v = abs(outputs[i])
        if not v <= peak:  # NaN counts as driven
            peak = v if np.isfinite(v) else np.inf
    mon[MON_TICKS] += 1
    if peak > mon[MON_MAX_AFTER_REF]:
        mon[MON_MAX_AFTER_REF] = peak
    if mon[MON_SAFE_TICK] < 0:
        if peak <= threshold:
            mon[MON_SAFE_TICK] = k
    elif peak > mon[MON_MAX_AFTER_SAFE]:
        mon[MON_MAX_AFTER_SAFE] = peak


def outputs_safe(mon: np.ndarray, within_ticks: int, threshold: float) -> dict[str, Any]:
    """Verdict for the JSON: safe within ``within_ticks`` of ref and stayed safe after."""
    ref, safe_t = int(mon[MON_REF]), int(mon[MON_SAFE_TICK])
    ok = (ref >= 0 and safe_t >= 0 and safe_t - ref <= within_ticks
          and mon[MON_MAX_AFTER_SAFE] <= threshold)
    return {"outputs_safe": bool(ok),
            "safe_after_ticks": safe_t - ref if ref >= 0 and safe_t >= 0 else None,
            "max_after_safe": float(mon[MON_MAX_AFTER_SAFE]),
            "observed_ticks": int(mon[MON_TICKS])}


# ---- detection table and detect_ticks ------------------------------------------------------
@dataclass(frozen=True)
class Detection:
    """One row of the fault matrix: how a fault is meant to be caught."""

    fault: str
    condition: str
    cause: str | None  # expected runtime cut-off cause (None: no cut-off expected)
    alt_causes: tuple[str, ...] = ()


DETECTION: tuple[Detection, ...] = (
    Detection("stale-pose", "no accepted frame for stale_pose_s: k - last_pose > stale_ticks",
              "stale-pose"),
    Detection("flood", "rejected by source (REJ_SOURCE counted); good frames keep the pose "
              "fresh", None),
    Detection("malformed", "each class rejected by the parser (REJ_* counted); good frames "
              "keep the pose fresh", None),
    Detection("teleport", "estimate leaves the tracking volume (volume_min_m..max_m)",
              "geofence", ("rate", "tilt")),
    Detection("nan", "non-finite frames rejected (REJ_NON_FINITE), so the pose goes stale",
              "stale-pose", ("non-finite",)),
    Detection("flyaway", "estimate leaves the tracking volume (or the robot tips over, or "
              "falls behind its reference, fighting the push first)", "geofence",
              ("tilt", "rate", "tracking-error")),
    Detection("tilt", "any body rate > rate_max_rad_s, or z-axis tilt > tilt_max_deg", "rate",
              ("tilt", "tracking-error")),
    Detection("stall", "executive overload policy CUTOFF when the loop resumes "
              "(world: amplifier watchdog trips if the stall >= watchdog_timeout_s)",
              "overload"),
    Detection("sigterm", "handler sets the kill word; next tick's supervise_inputs", "kill"),
    Detection("sigint", "handler sets the kill word; next tick's supervise_inputs", "kill"),
    Detection("sigkill", "no runtime: the amplifier watchdog (no DAC update for "
              "watchdog_timeout_s) zeroes the outputs", None),
    Detection("driver-error", "ring[H_DRIVER_ERROR] != 0 at the tick's supervise_inputs",
              "driver-error"),
)
DETECTION_BY_FAULT = {d.fault: d for d in DETECTION}


def expected_ticks(fault: str, cfg: dict, sched: np.ndarray | None = None
                   ) -> tuple[int, int] | None:
    """Expected (lo, hi) ticks from onset to cut-off under ``cfg``; None if not fixed.

    Closed forms for the faults whose detection is pure timing; flyaway/tilt/teleport
    depend on the flight's dynamics and the estimator's filter (measured, not predicted).
    """
    dt = cfg["sim"]["dt_s"]
    stale = round(cfg["safety"]["stale_pose_s"] / dt)
    v = cfg["vicon"]
    lat = math.ceil(v["latency_s"] / dt - 1e-9)
    jit = math.ceil(v.get("jitter_s", 0.0) / dt - 1e-9)
    per = math.ceil(1.0 / (v["rate_hz"] * dt) - 1e-9)
    if fault in ("stale-pose", "nan"):
        # last good frame captured in (onset - per, onset - 1], accepted lat (+jitter) later
        return (stale + 1 + max(0, lat - per), stale + lat + jit + 1)
    if fault in ("sigterm", "sigint", "driver-error"):
        return (0, 1)
    if fault == "stall":
        s = int(sched[FS_DUR + F_STALL]) if sched is not None else max(
            1, round(DEFAULTS["stall_s"] / dt))
        return (s, s + 1)
    if fault == "sigkill":
        wd = math.ceil(cfg["amplifier"]["watchdog_timeout_s"] / dt - 1e-9)
        return (wd, wd + 1)
    return None


def detect_ticks(onset_tick: int | None, cut_tick: int | None) -> int | None:
    """Ticks from fault onset to cut-off (None if either is missing or the cut-off came first)."""
    if onset_tick is None or cut_tick is None or onset_tick < 0 or cut_tick < onset_tick:
        return None
    return int(cut_tick - onset_tick)


def attribute(sched: np.ndarray, cause: str | None, cut_tick: int | None
              ) -> dict[str, Any] | None:
    """Which injected fault a cut-off belongs to, and its ``detect_ticks``.

    Prefers the latest fault (onset <= cut) whose expected causes include ``cause``;
    otherwise the latest fault that began before the cut-off. None if nothing applies.
    """
    if cut_tick is None:
        return None
    cands = [(name, on) for name, on in injected(sched) if on <= cut_tick]
    if not cands:
        return None
    match = [c for c in cands if cause is not None and (
        DETECTION_BY_FAULT[c[0]].cause == cause or cause in DETECTION_BY_FAULT[c[0]].alt_causes)]
    name, on = (match or cands)[-1]
    return {"fault": name, "onset_tick": on, "detect_ticks": detect_ticks(on, cut_tick),
            "expected_cause": DETECTION_BY_FAULT[name].cause,
            "as_expected": DETECTION_BY_FAULT[name].cause == cause
            or cause in DETECTION_BY_FAULT[name].alt_causes}


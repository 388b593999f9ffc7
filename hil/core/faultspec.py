"""Fault-injection specs: ``--inject FAULT@T_S`` -> the schedule both sides read.

The schedule is one float64 array (``FS_N``): the onset tick and duration of each fault
kind, then the fault parameters. It is parsed here, below everything that reads it:
the world's injectors (``firmware_sim.faults``: cameras, network, plant, the DAC
backend), the runtime's hooks (``hil.runtime.fault_hooks``: a stall, a signal, the
process dying) and the fault matrix's expectations (``hil.rig.fault_expectations``).
``fault_active`` is the one compiled reader they all share.

Spec syntax (repeatable, one onset per kind)::

    FAULT@T_S[:key=value[:key=value ...]]     e.g.  teleport@1.5:offset=0,0.3,0
                                                     stall@2:ticks=200  flood@1:rate=2e4
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from hil.core.config import ConfigError, RigConfig, check_key, section
from hil.core.fields import Layout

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
SCHEDULE = Layout("FS_", (
    ("onset", N_FAULTS, "onset tick per fault kind (-1 = not injected)"),
    ("dur", N_FAULTS, "duration in ticks per fault kind (-1 = until the end of the flight)"),
    ("teleport", 3, "position offset, m"),
    ("push", 3, "world-frame force, N"),
    ("torque", 3, "body torque, N m"),
    ("flood_rate", 1, "datagrams per tick"),
    ("malformed_rate", 1, "datagrams per tick"),
    ("driver_code", 1, "error code the backend stores"),
), size=40)
FS_ONSET = SCHEDULE.ONSET
FS_DUR = SCHEDULE.DUR
FS_TELEPORT = SCHEDULE.TELEPORT
FS_PUSH = SCHEDULE.PUSH
FS_TORQUE = SCHEDULE.TORQUE
FS_FLOOD_RATE = SCHEDULE.FLOOD_RATE
FS_MALFORMED_RATE = SCHEDULE.MALFORMED_RATE
FS_DRIVER_CODE = SCHEDULE.DRIVER_CODE
FS_N = SCHEDULE.size


@dataclass(frozen=True)
class FaultDefaults:
    """The ``[faults]`` table: each fault's parameters when its spec does not give them."""

    teleport_offset_m: tuple[float, float, float]
    flyaway_force_N: tuple[float, float, float]
    flyaway_s: float  # 0 = until the end
    tilt_torque_N_m: tuple[float, float, float]
    tilt_s: float
    stall_s: float
    flood_rate_hz: float
    flood_s: float
    malformed_rate_hz: float
    malformed_s: float
    driver_error_code: int

    @classmethod
    def from_config(cls, cfg: RigConfig) -> FaultDefaults:
        """From a full loaded config; a missing key is a ``ConfigError`` naming it."""
        f = section(cfg, "faults")

        def vec(key: str) -> tuple[float, float, float]:
            x, y, z = (float(v) for v in f[key])
            return (x, y, z)

        return cls(
            teleport_offset_m=vec("teleport_offset_m"),
            flyaway_force_N=vec("flyaway_force_N"),
            flyaway_s=float(f["flyaway_s"]),
            tilt_torque_N_m=vec("tilt_torque_N_m"),
            tilt_s=float(f["tilt_s"]),
            stall_s=float(f["stall_s"]),
            flood_rate_hz=float(f["flood_rate_hz"]),
            flood_s=float(f["flood_s"]),
            malformed_rate_hz=float(f["malformed_rate_hz"]),
            malformed_s=float(f["malformed_s"]),
            driver_error_code=int(f["driver_error_code"]),
        )


class FaultSpecError(ValueError):
    """A bad ``--inject`` spec; the message is one line naming the spec."""


@dataclass(frozen=True)
class _Param:
    key: str
    slot: int
    n: int
    scale: str  # "": as is; "tick": seconds -> ticks of duration; "rate": Hz -> per tick
    bound_by: str = ""  # the [faults] key whose schema range bounds it (hil.core.config)


# spec keys per fault (dur: duration in seconds; ticks: duration in ticks)
_PARAMS: dict[int, tuple[_Param, ...]] = {
    F_TELEPORT: (_Param("offset", FS_TELEPORT, 3, "", "faults.teleport_offset_m"),),
    F_FLYAWAY: (_Param("force", FS_PUSH, 3, "", "faults.flyaway_force_N"),
                _Param("dur", FS_DUR + F_FLYAWAY, 1, "tick", "faults.flyaway_s")),
    F_TILT: (_Param("torque", FS_TORQUE, 3, "", "faults.tilt_torque_N_m"),
             _Param("dur", FS_DUR + F_TILT, 1, "tick", "faults.tilt_s")),
    F_STALL: (_Param("dur", FS_DUR + F_STALL, 1, "tick", "faults.stall_s"),
              _Param("ticks", FS_DUR + F_STALL, 1, "", "faults.stall_s")),
    F_FLOOD: (_Param("rate", FS_FLOOD_RATE, 1, "rate", "faults.flood_rate_hz"),
              _Param("dur", FS_DUR + F_FLOOD, 1, "tick", "faults.flood_s")),
    F_MALFORMED: (_Param("rate", FS_MALFORMED_RATE, 1, "rate", "faults.malformed_rate_hz"),
                  _Param("dur", FS_DUR + F_MALFORMED, 1, "tick", "faults.malformed_s")),
    F_DRIVER_ERROR: (_Param("code", FS_DRIVER_CODE, 1, "", "faults.driver_error_code"),),
}


def _within_rule(spec: str, p: _Param, vals: list[float], dt: float) -> None:
    """Every parameter within its [faults] key's schema rule, with that rule's message:
    one set of rules for a value from the config, a sweep or ``--inject`` (a negative
    duration, a zero rate and ``flood@0.2:rate=1e300`` were accepted and flew as no
    fault). A duration of 0 keeps its meaning, "until the end"; ``ticks`` are judged as
    the seconds they last."""
    if not p.bound_by:
        return
    for i, v in enumerate(vals):
        try:
            check_key(p.bound_by, v * dt if p.key == "ticks" else v, p.key)
        except ConfigError as exc:
            what = p.key if p.n == 1 else f"{p.key}[{i}]"
            if p.key == "ticks":
                raise FaultSpecError(f"--inject {spec!r}: ticks {v:g} last {v * dt:g} s, "
                                     f"which {exc.detail} ({p.bound_by}'s rule)") from None
            raise FaultSpecError(f"--inject {spec!r}: {what} {exc.detail} "
                                 f"({p.bound_by}'s rule)") from None


def _dur_ticks(s: float, dt: float) -> int:
    """Seconds -> duration ticks; 0 (or less) means until the end (-1)."""
    return -1 if s <= 0 else max(1, round(s / dt))


def new_schedule(dt: float, faults: FaultDefaults) -> np.ndarray:
    """An empty schedule (nothing injected) carrying the ``[faults]`` default parameters."""
    d = faults
    s = np.zeros(FS_N)
    s[FS_ONSET:FS_ONSET + N_FAULTS] = -1.0
    s[FS_DUR:FS_DUR + N_FAULTS] = -1.0
    s[FS_TELEPORT:FS_TELEPORT + 3] = d.teleport_offset_m
    s[FS_PUSH:FS_PUSH + 3] = d.flyaway_force_N
    s[FS_TORQUE:FS_TORQUE + 3] = d.tilt_torque_N_m
    s[FS_DUR + F_FLYAWAY] = _dur_ticks(d.flyaway_s, dt)
    s[FS_DUR + F_TILT] = _dur_ticks(d.tilt_s, dt)
    s[FS_DUR + F_STALL] = max(1, round(d.stall_s / dt))
    s[FS_FLOOD_RATE] = d.flood_rate_hz * dt
    s[FS_DUR + F_FLOOD] = _dur_ticks(d.flood_s, dt)
    s[FS_MALFORMED_RATE] = d.malformed_rate_hz * dt
    s[FS_DUR + F_MALFORMED] = _dur_ticks(d.malformed_s, dt)
    s[FS_DRIVER_CODE] = d.driver_error_code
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
    seen: set[int] = set()
    for item in (rest.split(":") if rest else []):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise FaultSpecError(f"--inject {spec!r}: parameter {item!r} is not key=value")
        if key in params and params[key].slot in seen:
            raise FaultSpecError(f"--inject {spec!r}: {key} given twice (or with its "
                                 "other name: dur and ticks are one duration)")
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
        _within_rule(spec, p, vals, dt)
        seen.add(p.slot)
        if p.scale == "tick":
            sched[p.slot] = _dur_ticks(vals[0], dt)
        elif p.scale == "rate":
            if vals[0] < 0:
                raise FaultSpecError(f"--inject {spec!r}: rate must be >= 0 Hz")
            sched[p.slot] = vals[0] * dt
        elif p.n == 1:
            if key == "ticks" and (vals[0] < 1 or vals[0] != int(vals[0])):
                raise FaultSpecError(f"--inject {spec!r}: ticks must be a whole number >= 1")
            if key == "code" and vals[0] != int(vals[0]):  # its range: the rule above
                raise FaultSpecError(f"--inject {spec!r}: code must be a whole number")
            sched[p.slot] = vals[0]
        else:
            sched[p.slot:p.slot + p.n] = vals
    sched[FS_ONSET + kind] = round(t / dt)
    return kind


def parse_injections(specs: list[str] | tuple[str, ...], dt: float,
                     faults: FaultDefaults) -> np.ndarray:
    """The schedule for a list of ``--inject`` specs (empty list: nothing injected)."""
    sched = new_schedule(dt, faults)
    for spec in specs:
        add_fault(sched, spec, dt)
    return sched


def check_within(sched: np.ndarray, n_ticks: int, dt: float) -> None:
    """Refuse (FaultSpecError) a fault whose onset, or a stall's end, lies past the last of
    ``n_ticks``: it would never fire, or the flight would end inside the stall with
    nothing judged (the executive sees a stall at the first tick after it)."""
    end = n_ticks * dt
    for i in range(N_FAULTS):
        on = sched[FS_ONSET + i]
        if on < 0:
            continue
        name = FAULT_NAMES[i]
        if on >= n_ticks:
            raise FaultSpecError(f"--inject {name}: onset {on * dt:g} s is at or after the "
                                 f"flight's end ({end:g} s): it would never fire")
        if i == F_STALL and on + sched[FS_DUR + i] >= n_ticks:
            raise FaultSpecError(f"--inject {name}: the stall ends at "
                                 f"{(on + sched[FS_DUR + i]) * dt:g} s, after the flight's "
                                 f"end ({end:g} s): nothing would see it")


def injected(sched: np.ndarray) -> list[tuple[str, int]]:
    """(fault name, onset tick) of every injected fault, by onset."""
    out = [(FAULT_NAMES[i], int(sched[FS_ONSET + i])) for i in range(N_FAULTS)
           if sched[FS_ONSET + i] >= 0]
    return sorted(out, key=lambda x: x[1])


# ---- compiled per-tick helpers ---------------------------------------------------------
@njit(cache=True, nogil=True)
def any_injected(sched: np.ndarray) -> bool:
    """Whether anything is injected (the compiled loop skips its fault stages if not:
    in lockstep they cost ~20 % of the real-time factor)."""
    for i in range(N_FAULTS):
        if sched[FS_ONSET + i] >= 0:
            return True
    return False


@njit(cache=True)
def fault_active(sched: np.ndarray, kind: int, k: int) -> bool:
    """True while fault ``kind`` is in effect at tick ``k`` (onset <= k < onset + dur)."""
    on = sched[FS_ONSET + kind]
    if on < 0 or k < on:
        return False
    d = sched[FS_DUR + kind]
    return d < 0 or k < on + d

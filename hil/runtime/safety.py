"""Safety supervisor: latched cut-offs checked every tick before the actuator write.

A cut-off drives the outputs safe in the same tick, latches its cause, tick and a
cause-specific detail word, and stays latched until an explicit re-arm (``rearm``),
which is refused while any cut-off condition still holds. No stream of good inputs
clears a latch: only ``rearm`` writes ``SS_CAUSE`` back to zero.

Three compiled entry points per tick, so every stage of the chain is checked before
its output can reach the DAC:

1. ``supervise_inputs`` (start of the tick): operator kill word and the DAC backend's
   driver-error word (``ring[H_DRIVER_ERROR]``) - conditions that do not depend on
   the estimate, checked first so a kill wins over everything else;
2. ``supervise`` (after the controller, before drive synthesis): non-finite estimate
   or wrench, stale pose, geofence, tilt, angular rate, maximum flight time; zeroes
   the wrench once latched;
3. ``check_outputs`` (after drive synthesis, before ``dac_write``): non-finite volts,
   codes outside the DAC range, the drive's own non-finite flag, and persistent
   actuator saturation (rail / slew / ratio clamps for ``SP_SAT_TICKS`` consecutive
   ticks). A cut-off latched here means this tick's codes must not be written.

Causes detected outside the tick (the executive's overload CUTOFF) latch through
``latch_external`` / ``latch_overload``.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from drivers.dac.ring import H_DRIVER_ERROR
from hil.core.config import RigConfig, require, section
from hil.core.fields import Layout
from hil.core.overload import OV_CAUSE
from hil.runtime.drive import (
    SAT_DAC,
    SAT_GAMMA_FLOOR,
    SAT_NONFINITE,
    SAT_RAIL,
    SAT_SLEW,
    SAT_TAU_X,
    SAT_TAU_Y,
    SAT_TAU_Z,
    SAT_THRUST_HI,
    SAT_THRUST_LO,
    SAT_U_PITCH,
    SAT_U_ROLL,
    SAT_U_YAW,
)
from hil.runtime.estimator import ES_N, ES_OMEGA, ES_POS, ES_R, ES_VEL

CAUSE_NONE = 0
CAUSE_STALE_POSE = 1
CAUSE_GEOFENCE = 2
CAUSE_TILT = 3
CAUSE_RATE = 4
CAUSE_NONFINITE = 5
CAUSE_ACTUATOR = 6
CAUSE_OVERLOAD = 7
CAUSE_MAX_TIME = 8
CAUSE_KILL = 9
CAUSE_DRIVER_ERROR = 10
CAUSE_TRACKING = 11  # the robot cannot hold its reference (lost lift, starved loop, ...)
CAUSE_TOUCHDOWN = 12  # not a fault: a flight file's landing ended on the floor (drive cut)
CAUSE_WORLD_LATE = 13  # the simulated world ran too far behind the wall clock (hil.rig.world_watch)

CAUSE_NAMES = ("none", "stale-pose", "geofence", "tilt", "rate", "non-finite",
               "actuator-limit", "overload", "max-flight-time", "kill", "driver-error",
               "tracking-error", "touchdown", "world-late")

# ``ring[H_DRIVER_ERROR]`` (drivers.dac.ring) is the DAC ring's driver-health word, any
# backend's: a backend that fails sets non-zero error bits there (their meaning is the
# backend's) and clears them only once it has recovered; the tick latches
# CAUSE_DRIVER_ERROR while it is non-zero. Backends that never fail leave it 0.

# Kill word values (``si[SI_KILL]``): who asked. Any non-zero value cuts off; the value
# is kept as the cut-off's detail so the report says which exit path fired.
KILL_NONE = 0
KILL_OPERATOR = 1
KILL_SIGINT = 2
KILL_SIGTERM = 3
KILL_EXCEPTION = 4
KILL_NAMES = ("none", "operator", "sigint", "sigterm", "exception")

# Non-finite detail: which stage of the chain carried the bad value.
NF_ESTIMATE = 1
NF_WRENCH = 2
NF_VOLTS = 3
NF_CODES = 4  # a DAC code outside [0, code_max] (cannot come from a healthy drive)
NF_DRIVE = 5  # the drive replaced a non-finite command (SAT_NONFINITE)
NF_NAMES = ("none", "estimate", "wrench", "volts", "codes", "drive")

# Drive SAT flags that may count as actuator saturation (config names -> bits). Not
# offered: "bias" (the normal ramp on arm/disarm) and "nonfinite" (always a cut-off).
SAT_FLAG_BITS: dict[str, int] = {
    "rail": SAT_RAIL,
    "slew": SAT_SLEW,
    "u_roll": SAT_U_ROLL,
    "u_pitch": SAT_U_PITCH,
    "u_yaw": SAT_U_YAW,
    "thrust_hi": SAT_THRUST_HI,
    "thrust_lo": SAT_THRUST_LO,
    "gamma_floor": SAT_GAMMA_FLOOR,
    "tau_x": SAT_TAU_X,
    "tau_y": SAT_TAU_Y,
    "tau_z": SAT_TAU_Z,
    "dac": SAT_DAC,
}
# parameters (float64[SP_N])
SAFETY_PARAMS = Layout("SP_", (
    ("stale_ticks", 1),
    ("box_lo", 3),
    ("box_hi", 3),
    ("tilt_cos", 1, "cos(max tilt)"),
    ("rate_max", 1),
    ("max_ticks", 1),
    ("sat_ticks", 1, "consecutive saturated ticks that cut off (0 = check off)"),
    ("sat_mask", 1, "SAT_* bits that count as saturation (integer valued)"),
    ("code_max", 1, "highest valid DAC code"),
    ("track_err", 1, "|r_est - r_d| beyond this (m) ..."),
    ("track_ticks", 1, "... for this many consecutive ticks cuts off (0 = check off)"),
    ("land_tick", 1, "from this tick a touchdown ends the flight (-1: the flight does not land)"),
), size=16)
SP_STALE_TICKS = SAFETY_PARAMS.STALE_TICKS
SP_BOX_LO = SAFETY_PARAMS.BOX_LO
SP_BOX_HI = SAFETY_PARAMS.BOX_HI
SP_TILT_COS = SAFETY_PARAMS.TILT_COS
SP_RATE_MAX = SAFETY_PARAMS.RATE_MAX
SP_MAX_TICKS = SAFETY_PARAMS.MAX_TICKS
SP_SAT_TICKS = SAFETY_PARAMS.SAT_TICKS
SP_SAT_MASK = SAFETY_PARAMS.SAT_MASK
SP_CODE_MAX = SAFETY_PARAMS.CODE_MAX
SP_TRACK_ERR = SAFETY_PARAMS.TRACK_ERR
SP_LAND_TICK = SAFETY_PARAMS.LAND_TICK
SP_TRACK_TICKS = SAFETY_PARAMS.TRACK_TICKS
SP_N = SAFETY_PARAMS.size

# state (int64[SS_N])
SAFETY_STATE = Layout("SS_", (
    ("cause", 1),
    ("tick", 1),
    ("last_pose_tick", 1),
    ("detail", 1, "cause-specific: NF_*, KILL_*, overload cause, driver error, SAT bits"),
    ("sat_run", 1, "current run of consecutive saturated ticks (kept counting when latched)"),
    ("out_bad", 1, "NF_* of the latest check_outputs (0 = last outputs were finite/in range)"),
    ("sat_flags", 1, "masked SAT bits of the latest check_outputs"),
    ("rearms", 1, "successful re-arms (diagnostics)"),
    ("track_run", 1, "current run of ticks with the tracking error beyond the limit"),
), size=10)
SS_CAUSE = SAFETY_STATE.CAUSE
SS_TICK = SAFETY_STATE.TICK
SS_LAST_POSE_TICK = SAFETY_STATE.LAST_POSE_TICK
SS_DETAIL = SAFETY_STATE.DETAIL
SS_SAT_RUN = SAFETY_STATE.SAT_RUN
SS_OUT_BAD = SAFETY_STATE.OUT_BAD
SS_SAT_FLAGS = SAFETY_STATE.SAT_FLAGS
SS_REARMS = SAFETY_STATE.REARMS
SS_TRACK_RUN = SAFETY_STATE.TRACK_RUN
SS_N = SAFETY_STATE.size

# external inputs (int64[SI_N]), each word with one writer outside the tick
SAFETY_INPUTS = Layout("SI_", (
    ("kill", 1, "command side / signal handler: KILL_* (non-zero = kill)"),
), size=4)
SI_KILL = SAFETY_INPUTS.KILL
SI_N = SAFETY_INPUTS.size


def sat_mask(names: Iterable[str]) -> int:
    """SAT bit mask for the config's ``actuator_sat_flags`` names (unknown name: error)."""
    mask = 0
    for n in names:
        if n not in SAT_FLAG_BITS:
            raise ValueError(f"safety.actuator_sat_flags: unknown flag {n!r}; "
                             f"one of {sorted(SAT_FLAG_BITS)}")
        mask |= SAT_FLAG_BITS[n]
    return mask


@dataclass(frozen=True)
class SafetyConfig:
    """The ``[safety]`` limits the supervisor enforces (and the DAC's code range)."""

    stale_pose_s: float
    volume_min_m: tuple[float, float, float]
    volume_max_m: tuple[float, float, float]
    tilt_max_deg: float
    rate_max_rad_s: float
    max_flight_s: float
    actuator_sat_s: float  # 0 = check off
    actuator_sat_flags: tuple[str, ...]
    max_tracking_error_m: float
    tracking_error_s: float  # 0 = check off
    dac_resolution_bits: int
    # a simulated world process behind the wall clock (hil.rig.world_watch judges it)
    world_late_max_s: float = 0.0  # 0 = off
    world_late_sustained_s: float = 0.0
    world_late_sustained_for_s: float = 0.0  # 0 = off

    @classmethod
    def from_config(cls, cfg: RigConfig) -> SafetyConfig:
        """From a full loaded config; a missing key is a ``ConfigError`` naming it."""
        s = section(cfg, "safety")

        def vec(key: str) -> tuple[float, float, float]:
            x, y, z = (float(v) for v in s[key])
            return (x, y, z)

        c = cls(
            stale_pose_s=float(s["stale_pose_s"]),
            volume_min_m=vec("volume_min_m"),
            volume_max_m=vec("volume_max_m"),
            tilt_max_deg=float(s["tilt_max_deg"]),
            rate_max_rad_s=float(s["rate_max_rad_s"]),
            max_flight_s=float(s["max_flight_s"]),
            actuator_sat_s=float(s["actuator_sat_s"]),
            actuator_sat_flags=tuple(str(n) for n in s["actuator_sat_flags"]),
            max_tracking_error_m=float(s["max_tracking_error_m"]),
            tracking_error_s=float(s["tracking_error_s"]),
            dac_resolution_bits=int(require(cfg, "dac.resolution_bits")),
            world_late_max_s=float(s["world_late_max_s"]),
            world_late_sustained_s=float(s["world_late_sustained_s"]),
            world_late_sustained_for_s=float(s["world_late_sustained_for_s"]),
        )
        if c.actuator_sat_s < 0:
            raise ValueError("safety.actuator_sat_s must be >= 0 (0 = off)")
        sat_mask(c.actuator_sat_flags)  # unknown flag names fail here
        return c

    def to_array(self, dt: float, max_flight_s: float, land_from_s: float | None = None
                 ) -> np.ndarray:
        """Packed for compiled code; the flight's own ``max_flight_s`` caps the config's;
        ``land_from_s``: when the flight's final descent reaches the floor (None: no
        landing)."""
        p = np.zeros(SP_N)
        p[SP_LAND_TICK] = -1 if land_from_s is None else round(land_from_s / dt)
        p[SP_STALE_TICKS] = round(self.stale_pose_s / dt)
        p[SP_BOX_LO:SP_BOX_LO + 3] = self.volume_min_m
        p[SP_BOX_HI:SP_BOX_HI + 3] = self.volume_max_m
        p[SP_TILT_COS] = np.cos(np.radians(self.tilt_max_deg))
        p[SP_RATE_MAX] = self.rate_max_rad_s
        p[SP_MAX_TICKS] = round(min(max_flight_s, self.max_flight_s) / dt)
        p[SP_SAT_TICKS] = round(self.actuator_sat_s / dt)
        p[SP_SAT_MASK] = sat_mask(self.actuator_sat_flags)
        p[SP_CODE_MAX] = (1 << self.dac_resolution_bits) - 1
        p[SP_TRACK_ERR] = self.max_tracking_error_m
        p[SP_TRACK_TICKS] = (round(self.tracking_error_s / dt)
                             if self.tracking_error_s > 0 else 0)
        return p


def safety_params(cfg: RigConfig, dt: float, max_flight_s: float,
                  land_from_s: float | None = None) -> np.ndarray:
    """Pack ``[safety]`` (plus the flight's own maximum time and landing) for compiled code."""
    return SafetyConfig.from_config(cfg).to_array(dt, max_flight_s, land_from_s)


def safety_state() -> np.ndarray:
    """Fresh supervisor state: nothing latched, last pose at tick 0."""
    s = np.zeros(SS_N, np.int64)
    s[SS_TICK] = -1
    return s


def safety_inputs() -> np.ndarray:
    """The external input words (kill); shared with the command side / signal handler."""
    return np.zeros(SI_N, np.int64)


@njit(cache=True)
def _latch(ss: np.ndarray, cause: int, detail: int, k: int) -> bool:
    """Latch ``cause`` at tick ``k`` unless a cause is already latched (first one wins)."""
    if ss[SS_CAUSE] != CAUSE_NONE:
        return False
    ss[SS_CAUSE] = cause
    ss[SS_TICK] = k
    ss[SS_DETAIL] = detail
    return True


@njit(cache=True)
def nonfinite_stage(est: np.ndarray, wrench: np.ndarray) -> int:
    """NF_ESTIMATE / NF_WRENCH for the first non-finite value, 0 if all finite."""
    for i in range(ES_N):
        if not np.isfinite(est[i]):
            return NF_ESTIMATE
    for i in range(4):
        if not np.isfinite(wrench[i]):
            return NF_WRENCH
    return 0


@njit(cache=True)
def check_conditions(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
                     wrench: np.ndarray) -> int:
    """The first estimate/wrench cut-off condition true at tick ``k`` (CAUSE_NONE if clear)."""
    if nonfinite_stage(est, wrench) != 0:
        return CAUSE_NONFINITE
    if k - ss[SS_LAST_POSE_TICK] > sp[SP_STALE_TICKS]:
        return CAUSE_STALE_POSE
    for i in range(3):
        v = est[ES_POS + i]
        if v < sp[SP_BOX_LO + i] or v > sp[SP_BOX_HI + i]:
            return CAUSE_GEOFENCE
    if est[ES_R + 8] < sp[SP_TILT_COS]:
        return CAUSE_TILT
    for i in range(3):
        if abs(est[ES_OMEGA + i]) > sp[SP_RATE_MAX]:
            return CAUSE_RATE
    if k - k_start >= sp[SP_MAX_TICKS]:
        return CAUSE_MAX_TIME
    return CAUSE_NONE


@njit(cache=True)
def supervise(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
              wrench: np.ndarray) -> int:
    """Latch the first cause; once latched (by any entry point) the wrench is zeroed."""
    if ss[SS_CAUSE] == CAUSE_NONE:
        cause = check_conditions(sp, ss, k, k_start, est, wrench)
        if cause != CAUSE_NONE:
            detail = nonfinite_stage(est, wrench) if cause == CAUSE_NONFINITE else 0
            _latch(ss, cause, detail, k)
    if ss[SS_CAUSE] != CAUSE_NONE:
        for i in range(4):
            wrench[i] = 0.0
    return ss[SS_CAUSE]


@njit(cache=True)
def supervise_inputs(ss: np.ndarray, k: int, si: np.ndarray, ring: np.ndarray) -> int:
    """Kill word and driver-error word, at the start of the tick; returns the latched cause.

    Checked before anything else runs so a kill or a failed backend cuts off in the tick
    it is first seen, even if the estimate or the controller would fail later in it.
    """
    if ss[SS_CAUSE] == CAUSE_NONE:
        kill = si[SI_KILL]
        if kill != KILL_NONE:
            _latch(ss, CAUSE_KILL, kill, k)
        else:
            err = ring[H_DRIVER_ERROR]
            if err != 0:
                _latch(ss, CAUSE_DRIVER_ERROR, err, k)
    return ss[SS_CAUSE]


@njit(cache=True)
def output_fault(sp: np.ndarray, flags: int, volts: np.ndarray, codes: np.ndarray) -> int:
    """NF_* for the drive's outputs (0 when every volt is finite and every code in range)."""
    for i in range(volts.shape[0]):
        if not np.isfinite(volts[i]):
            return NF_VOLTS
    cmax = np.int64(sp[SP_CODE_MAX])
    for i in range(codes.shape[0]):
        if codes[i] < 0 or codes[i] > cmax:
            return NF_CODES
    if flags & SAT_NONFINITE:
        return NF_DRIVE
    return 0


@njit(cache=True)
def check_outputs(sp: np.ndarray, ss: np.ndarray, k: int, flags: int, volts: np.ndarray,
                  codes: np.ndarray) -> int:
    """Check drive synthesis' outputs before they are written; returns the latched cause.

    Tracks the run of consecutive ticks whose ``flags`` hit ``SP_SAT_MASK`` (also while
    latched, so ``rearm`` can tell whether the saturation persists) and latches
    CAUSE_ACTUATOR when the run reaches ``SP_SAT_TICKS``. If this call returns non-zero
    the kernel must write the safe codes instead of ``codes``.
    """
    bad = output_fault(sp, flags, volts, codes)
    ss[SS_OUT_BAD] = bad
    hit = flags & np.int64(sp[SP_SAT_MASK])
    ss[SS_SAT_FLAGS] = hit
    if hit != 0:
        ss[SS_SAT_RUN] += 1
    else:
        ss[SS_SAT_RUN] = 0
    if ss[SS_CAUSE] == CAUSE_NONE:
        if bad != 0:
            _latch(ss, CAUSE_NONFINITE, bad, k)
        elif sp[SP_SAT_TICKS] > 0 and ss[SS_SAT_RUN] >= sp[SP_SAT_TICKS]:
            _latch(ss, CAUSE_ACTUATOR, hit, k)
    return ss[SS_CAUSE]


@njit(cache=True)
def check_tracking(sp: np.ndarray, ss: np.ndarray, k: int, est: np.ndarray,
                   ref: np.ndarray) -> int:
    """Latch CAUSE_TRACKING when the estimate stays too far from the reference.

    The geofence cannot see a robot that sinks onto the floor inside the volume (lost
    lift, a starved loop): what it can see is that the robot no longer follows its
    reference. The error must persist ``SP_TRACK_TICKS`` so a single bad estimate or a
    fast manoeuvre's lag does not trip it. Returns the latched cause.
    """
    if sp[SP_TRACK_TICKS] <= 0:
        return ss[SS_CAUSE]
    d2 = 0.0
    for i in range(3):
        e = est[ES_POS + i] - ref[0, i]
        d2 += e * e
    if d2 > sp[SP_TRACK_ERR] * sp[SP_TRACK_ERR]:
        ss[SS_TRACK_RUN] += 1
    else:
        ss[SS_TRACK_RUN] = 0
    if ss[SS_CAUSE] == CAUSE_NONE and ss[SS_TRACK_RUN] >= sp[SP_TRACK_TICKS]:
        _latch(ss, CAUSE_TRACKING, 0, k)
    return ss[SS_CAUSE]


TOUCHDOWN_Z_M = 0.004  # on the floor: within 4 mm of it ...
TOUCHDOWN_VZ_M_S = 0.05  # ... and settled (the daemon's touchdown, hil.daemon.rig)


@njit(cache=True)
def check_touchdown(sp: np.ndarray, ss: np.ndarray, k: int, est: np.ndarray) -> int:
    """Latch CAUSE_TOUCHDOWN once a landing flight's robot is on the floor (from
    ``SP_LAND_TICK``, when its reference has reached the floor): the drive is cut as
    at any cut-off, but the flight ended as planned. Returns the latched cause."""
    if (sp[SP_LAND_TICK] >= 0 and k >= sp[SP_LAND_TICK] and ss[SS_CAUSE] == CAUSE_NONE
            and est[ES_POS + 2] < TOUCHDOWN_Z_M and abs(est[ES_VEL + 2]) < TOUCHDOWN_VZ_M_S):
        _latch(ss, CAUSE_TOUCHDOWN, 0, k)
    return ss[SS_CAUSE]


@njit(cache=True)
def latch_external(ss: np.ndarray, cause: int, k: int, detail: int = 0) -> None:
    """Latch a cause detected outside the checks (operator kill, overload, driver error)."""
    _latch(ss, cause, detail, k)


@njit(cache=True)
def latch_overload(ss: np.ndarray, ov: np.ndarray, k: int) -> int:
    """After ``overload_update`` returned CUTOFF for tick ``k``: latch CAUSE_OVERLOAD.

    The detail is the executive's own cause (consecutive overruns or overrun rate).
    Returns the latched cause (which may be an earlier one: first cause wins).
    """
    _latch(ss, CAUSE_OVERLOAD, ov[OV_CAUSE], k)
    return ss[SS_CAUSE]


def persisting(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
               wrench: np.ndarray, si: np.ndarray | None = None,
               ring: np.ndarray | None = None, ov: np.ndarray | None = None) -> list[str]:
    """Every cut-off reason that holds now (empty list = re-arm allowed).

    "Persists" for the latched-only causes:
    - kill: the kill word is still non-zero (the operator must clear it first);
    - driver-error: ``ring[H_DRIVER_ERROR]`` is still non-zero (the backend clears it
      once it has recovered);
    - overload: the executive's overload state still holds its CUTOFF (``OV_CAUSE``;
      cleared only by ``overload_reset``, i.e. a deliberate executive re-arm);
    - actuator-limit: the last ``check_outputs`` still saw a masked SAT bit;
    - non-finite: the estimate/wrench now, or the last drive outputs, are non-finite.
    A word needed to judge the latched cause but not passed (None) counts as persisting:
    re-arm never guesses.
    """
    why: list[str] = []
    c = check_conditions(sp, ss, k, k_start, est, wrench)
    if c != CAUSE_NONE:
        why.append(CAUSE_NAMES[c])
    latched = int(ss[SS_CAUSE])
    if si is not None:
        if si[SI_KILL] != KILL_NONE:
            why.append("kill")
    elif latched == CAUSE_KILL:
        why.append("kill (kill word not given)")
    if ring is not None:
        if ring[H_DRIVER_ERROR] != 0:
            why.append("driver-error")
    elif latched == CAUSE_DRIVER_ERROR:
        why.append("driver-error (ring not given)")
    if ov is not None:
        if ov[OV_CAUSE] != 0:
            why.append("overload")
    elif latched == CAUSE_OVERLOAD:
        why.append("overload (overload state not given)")
    if ss[SS_OUT_BAD] != 0:
        why.append(f"non-finite {NF_NAMES[int(ss[SS_OUT_BAD])]}")
    if ss[SS_SAT_RUN] > 0:
        why.append("actuator-limit")
    if latched == CAUSE_TRACKING and ss[SS_TRACK_RUN] > 0:
        why.append("tracking-error")
    return why


def rearm(sp: np.ndarray, ss: np.ndarray, k: int, k_start: int, est: np.ndarray,
          wrench: np.ndarray, si: np.ndarray | None = None, ring: np.ndarray | None = None,
          ov: np.ndarray | None = None) -> tuple[bool, str]:
    """Clear the latch if no cut-off condition holds now; else refuse with the reasons.

    Not compiled: re-arm is an operator command, never taken inside the tick. Call it
    between ticks (the tick is the only other writer of ``ss``). After a successful
    re-arm the DAC driver must be armed again (``write_safe`` disarmed the ring).
    """
    why = persisting(sp, ss, k, k_start, est, wrench, si, ring, ov)
    if why:
        return False, "refused: " + ", ".join(why) + " still true"
    ss[SS_CAUSE] = CAUSE_NONE
    ss[SS_TICK] = -1
    ss[SS_DETAIL] = 0
    ss[SS_SAT_RUN] = 0
    ss[SS_REARMS] += 1
    return True, "re-armed"


def detail_name(cause: int, detail: int) -> str | None:
    """Human-readable detail of a latched cause for the JSON ``cutoff`` object."""
    if cause == CAUSE_KILL:
        return KILL_NAMES[detail] if 0 <= detail < len(KILL_NAMES) else f"kill-{detail}"
    if cause == CAUSE_NONFINITE:
        return NF_NAMES[detail] if 0 <= detail < len(NF_NAMES) else None
    if cause == CAUSE_ACTUATOR:
        return ",".join(n for n, b in SAT_FLAG_BITS.items() if detail & b) or None
    if cause == CAUSE_OVERLOAD:
        from hil.core.overload import LIMIT_NAMES as OV_NAMES

        return OV_NAMES.get(detail)
    if cause == CAUSE_DRIVER_ERROR:
        from drivers.dac.ring import ERR_AMP_TRIPPED

        if detail & ERR_AMP_TRIPPED:  # the amplifier's fault line: its watchdog tripped
            rest = detail & ~ERR_AMP_TRIPPED
            return "amp-tripped" + (f", code {rest}" if rest else "")
        return f"code {detail}"
    if cause == CAUSE_WORLD_LATE:  # the detail is the lag in microseconds
        return f"{detail / 1000:.1f} ms behind the wall clock"
    return None


def split_touchdown(cutoff: dict[str, Any] | None
                    ) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(cut-off, landing) of a flight's latched cause: a touchdown is the flight's
    planned end, reported as ``landed``, never as a cut-off."""
    if cutoff is not None and cutoff["cause"] == CAUSE_NAMES[CAUSE_TOUCHDOWN]:
        return None, cutoff
    return cutoff, None


def cutoff_dict(ss: np.ndarray, dt: float) -> dict[str, Any] | None:
    """The JSON ``cutoff`` object's runtime half (cause, tick, t_s, detail), or None."""
    cause = int(ss[SS_CAUSE])
    if cause == CAUSE_NONE:
        return None
    tick = int(ss[SS_TICK])
    return {"cause": CAUSE_NAMES[cause], "tick": tick, "t_s": tick * dt,
            "detail": detail_name(cause, int(ss[SS_DETAIL]))}


def install_kill_signals(si: np.ndarray, signals: Iterable[int] = (signal.SIGINT,
                                                                    signal.SIGTERM)
                         ) -> Callable[[], None]:
    """Make SIGINT/SIGTERM set the kill word (main thread only); returns a restorer.

    The handler only stores one int64: it runs between bytecodes of the main thread, so
    the compiled tick (in a nogil thread, or the next lockstep chunk) sees the word at
    its next ``supervise_inputs`` and cuts off with the signal's KILL_* as detail. The
    handler does not raise, so the loop keeps running the latched (safe) ticks and the
    caller ends the flight and writes the log normally.
    """
    codes = {signal.SIGINT: KILL_SIGINT, signal.SIGTERM: KILL_SIGTERM}
    old: dict[int, Any] = {}

    def handler(signum: int, _frame: object) -> None:
        if si[SI_KILL] == KILL_NONE:
            si[SI_KILL] = codes.get(signum, KILL_OPERATOR)

    for s in signals:
        old[s] = signal.signal(s, handler)

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore

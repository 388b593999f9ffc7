"""Flight files (``configs/flights/*.toml``): waypoints and times -> a planned reference.

A flight is hover at the first waypoint, a minimum-snap manoeuvre through the
waypoints (segment times given), then hover at the last one. Loading plans the
trajectory once (numpy); the kernel evaluates ``coef``/``knots`` per tick with
:func:`hil.runtime.trajectory.eval_reference`. Flight files are validated strictly so a typo
fails with one line naming the key, rather than flying a different trajectory.

:func:`check_feasible` refuses a flight whose feed-forward thrust, tilt, angular
rate or torque exceeds the robot's limits, saying which limit and when.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import configs
from hil.core.config import (
    ConfigError,
    FileKeyError,
    RigConfig,
    load_toml,
    require,
    section,
    shipped,
)
from hil.runtime.min_snap import plan_min_snap
from hil.runtime.trajectory import constant_reference, sample_reference

FLIGHT_DIR = configs.path("flights")

# The rig's 0.3 x 0.3 x 0.3 m tracking volume, centred laterally, floor at z = 0.
TRACKING_VOLUME_M: tuple[tuple[float, float], ...] = ((-0.15, 0.15), (-0.15, 0.15), (0.0, 0.30))

# Window margin around the manoeuvre for the RMS errors (paper, Table I).
EVAL_MARGIN_S = 0.5

# What a flight file may ask for. Waypoints: planning solves a dense KKT system of
# ~20 rows per segment (256 waypoints: ~200 MB, 2 s), the mission protocol's own cap.
MAX_WAYPOINTS = 256
SEGMENT_S = (1e-3, 3600.0)  # a segment shorter than 10 ticks is not a manoeuvre
HOVER_MAX_S = 86400.0  # safety.max_flight_s's own bound; flight_ticks holds the rig's
MAX_TEXT = 1000

# Take-off and landing, flight files' and the daemon's alike (hil.daemon.rig): the robot stands on
# the floor while the drive's bias ramps up, climbs in 10 s per metre (1 s at least),
# and lands at LAND_SPEED_M_S, the drive cut at touchdown.
BIAS_SETTLE_S = 0.6
CLIMB_S_PER_M = 10.0
CLIMB_MIN_S = 1.0
LAND_SPEED_M_S = 0.05
LANDED_HOLD_S = 2.0  # the reference rests on the floor this long: touchdown comes in it

_TOP_KEYS = {
    "description",
    "waypoints_m",
    "segment_times_s",
    "hover_before_s",
    "hover_after_s",
    "eval_window_s",
    "take_off",
    "land",
    "paper",
}
_REQUIRED = ("waypoints_m", "segment_times_s", "hover_before_s", "hover_after_s")
_PAPER_KEYS = {"row", "rms_cm"}


@dataclass(frozen=True, eq=False)
class Flight:
    """A loaded, planned flight. Times are seconds from the flight's start (t = 0).

    ``coef``/``knots`` are the reference in the :mod:`hil.runtime.trajectory` layout, knots
    offset by ``hover_before_s``; outside them the reference holds the end waypoints.
    Treat the arrays as read-only.
    """

    name: str
    source: Path
    description: str
    waypoints: np.ndarray  # (n, 3) m
    segment_times_s: np.ndarray  # (n - 1,) s
    hover_before_s: float
    hover_after_s: float
    duration_s: float
    eval_window_s: tuple[float, float]
    coef: np.ndarray  # (nseg, 3, 10)
    knots: np.ndarray  # (nseg + 1,)
    paper_rms_cm: tuple[float, float, float] | None = None
    paper_row: str | None = None
    take_off: bool = False  # starts on the floor (waypoints[0] is the floor point)
    land: bool = False  # ends with a landing (the last waypoint is on the floor)

    @property
    def start(self) -> np.ndarray:
        """First waypoint: where the robot is at t = 0 (on the floor for a take-off)."""
        return self.waypoints[0]

    @property
    def land_from_s(self) -> float | None:
        """When the landing's reference reaches the floor (None: the flight does not
        land): from then on a touchdown ends the flight."""
        if not self.land:
            return None
        return self.hover_before_s + float(np.sum(self.segment_times_s))

    @property
    def maneuver_s(self) -> tuple[float, float]:
        """(start, end) of the manoeuvre; equal for a pure hover."""
        t0 = self.hover_before_s
        return t0, t0 + float(np.sum(self.segment_times_s))

    def sample(self, t: np.ndarray) -> np.ndarray:
        """r_d .. r_d^(4) at times ``t``, shape (N, 5, 3) (for logs and plots)."""
        return sample_reference(self.coef, self.knots, t)


def shipped_flights() -> list[str]:
    """Names of the flights in ``configs/flights/``."""
    return sorted(p.stem for p in FLIGHT_DIR.glob("*.toml"))


def resolve_flight(name_or_path: str) -> Path:
    """A bare name -> the shipped file; anything path-like (``/`` or ``.toml``) -> that path."""
    s = str(name_or_path)
    looks_like_path = s.endswith(".toml") or "/" in s or "\\" in s
    if looks_like_path:
        p = Path(s)
        if not p.exists():
            raise ConfigError("flight", f"file not found: {s}")
        return p  # load_toml refuses a directory, FIFO or device by name
    p = configs.path("flights", s + ".toml")
    if not p.is_file():
        names = ", ".join(shipped_flights()) or "(none)"
        raise ConfigError("flight", f"unknown flight '{s}'; shipped flights: {names}")
    return p


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(key, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ConfigError(key, f"must be finite, got {v}")
    return float(v)


def _vector(key: str, v: Any, n: int) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise ConfigError(key, f"expected a list of {n} numbers, got {v!r}")
    return [_number(f"{key}[{i}]", x) for i, x in enumerate(v)]


def _parse(raw: dict[str, Any]) -> dict[str, Any]:
    """Strict schema check of a flight table; returns plain floats/arrays."""
    for k in raw:
        if k not in _TOP_KEYS:
            raise ConfigError(k, f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    for k in _REQUIRED:
        if k not in raw:
            raise ConfigError(k, "missing")

    wps = raw["waypoints_m"]
    if not isinstance(wps, list) or not 1 <= len(wps) <= MAX_WAYPOINTS:
        raise ConfigError("waypoints_m", f"expected a list of 1..{MAX_WAYPOINTS} [x, y, z] "
                          f"points, got {wps!r:.80}")
    waypoints = np.array([_vector(f"waypoints_m[{i}]", w, 3) for i, w in enumerate(wps)])
    for i, w in enumerate(waypoints):
        for a, (lo, hi) in enumerate(TRACKING_VOLUME_M):
            if not lo <= w[a] <= hi:
                raise ConfigError(
                    f"waypoints_m[{i}]",
                    f"{'xyz'[a]} = {w[a]} m is outside the 0.3 m tracking volume [{lo}, {hi}] m",
                )

    seg = raw["segment_times_s"]
    n_seg = len(waypoints) - 1
    if not isinstance(seg, list) or len(seg) != n_seg:
        raise ConfigError(
            "segment_times_s",
            f"expected {n_seg} segment time(s) for {len(waypoints)} waypoint(s), got {seg!r}",
        )
    times = np.array([_number(f"segment_times_s[{i}]", x) for i, x in enumerate(seg)])
    for i, x in enumerate(times):
        if not SEGMENT_S[0] <= x <= SEGMENT_S[1]:
            raise ConfigError(f"segment_times_s[{i}]", f"must be in [{SEGMENT_S[0]:g}, "
                              f"{SEGMENT_S[1]:g}] s, got {x}")

    for key in ("take_off", "land"):
        if not isinstance(raw.get(key, False), bool):
            raise ConfigError(key, f"expected true or false, got {raw[key]!r:.40}")
    take_off, land = bool(raw.get("take_off", False)), bool(raw.get("land", False))
    if take_off:  # from the floor below the first waypoint, after the bias ramp
        first = waypoints[0]
        if first[2] <= 0.0:
            raise ConfigError("take_off", "the first waypoint is on the floor: nothing to climb")
        waypoints = np.vstack([[first[0], first[1], 0.0], waypoints])
        times = np.concatenate([[max(CLIMB_MIN_S, CLIMB_S_PER_M * first[2])], times])
    hover_after = raw.get("hover_after_s")
    landing_hold = False
    if land:  # after the last waypoint's hover, down to the floor below it
        last = waypoints[-1]
        if last[2] <= 0.0:
            raise ConfigError("land", "the last waypoint is on the floor already")
        descent = max(CLIMB_MIN_S, last[2] / LAND_SPEED_M_S)
        hold = _number("hover_after_s", hover_after) if hover_after is not None else 0.0
        landing_hold = hold >= SEGMENT_S[0]
        if landing_hold:  # the hover becomes a segment that stays put
            waypoints = np.vstack([waypoints, last])
            times = np.concatenate([times, [min(hold, SEGMENT_S[1])]])
        waypoints = np.vstack([waypoints, [last[0], last[1], 0.0]])
        times = np.concatenate([times, [descent]])
    out: dict[str, Any] = {"waypoints": waypoints, "segment_times_s": times,
                           "take_off": take_off, "land": land,
                           "landing_hold": land and landing_hold}
    for k in ("hover_before_s", "hover_after_s"):
        v = _number(k, raw[k])
        if not 0 <= v <= HOVER_MAX_S:
            raise ConfigError(k, f"must be in [0, {HOVER_MAX_S:g}] s, got {v}")
        out[k] = v
    if take_off:  # on the floor while the bias ramps up
        out["hover_before_s"] = max(out["hover_before_s"], BIAS_SETTLE_S)
    if land:  # the file's hover was flown before the descent; the floor is held after
        out["hover_after_s"] = LANDED_HOLD_S
    duration = out["hover_before_s"] + float(times.sum()) + out["hover_after_s"]
    if not duration > 0:
        raise ConfigError("hover_after_s", "flight has zero duration")
    out["duration_s"] = duration

    desc = raw.get("description", "")
    if not isinstance(desc, str) or len(desc) > MAX_TEXT:
        raise ConfigError("description", f"expected a string of at most {MAX_TEXT} "
                          f"characters, got {desc!r:.80}")
    out["description"] = desc

    t_man0 = out["hover_before_s"]
    t_man1 = t_man0 + float(times.sum())
    if "eval_window_s" in raw:
        w0, w1 = _vector("eval_window_s", raw["eval_window_s"], 2)
        if not 0.0 <= w0 < w1 <= duration + 1e-9:
            raise ConfigError(
                "eval_window_s", f"must satisfy 0 <= t0 < t1 <= {duration:g} s, got {[w0, w1]}"
            )
        out["eval_window_s"] = (w0, w1)
    elif len(times) == 0:
        out["eval_window_s"] = (0.0, duration)
    else:
        out["eval_window_s"] = (
            max(0.0, t_man0 - EVAL_MARGIN_S),
            min(duration, t_man1 + EVAL_MARGIN_S),
        )

    out["paper_rms_cm"] = None
    out["paper_row"] = None
    if "paper" in raw:
        paper = raw["paper"]
        if not isinstance(paper, dict):
            raise ConfigError("paper", "expected a table")
        for k in paper:
            if k not in _PAPER_KEYS:
                raise ConfigError(f"paper.{k}", "unknown key (known: row, rms_cm)")
        if "rms_cm" in paper:
            rms = _vector("paper.rms_cm", paper["rms_cm"], 3)
            for i, x in enumerate(rms):
                if not 0 <= x <= 1000:
                    raise ConfigError(f"paper.rms_cm[{i}]", f"must be in [0, 1000] cm, got {x}")
            out["paper_rms_cm"] = (rms[0], rms[1], rms[2])
        if "row" in paper:
            if not isinstance(paper["row"], str) or len(paper["row"]) > MAX_TEXT:
                raise ConfigError("paper.row", f"expected a string of at most {MAX_TEXT} "
                                  f"characters, got {paper['row']!r:.80}")
            out["paper_row"] = paper["row"]
    return out


def _plan_in_pieces(f: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A take-off, the file's own path and a landing (its hover held, then the descent),
    each planned from rest to rest: one minimum-snap plan through them would overshoot
    the hover point."""
    wps, times = f["waypoints"], f["segment_times_s"]
    first = 1 if f["take_off"] else 0  # the climb's segment
    last = len(times) - (1 if f["land"] else 0) - (1 if f["landing_hold"] else 0)
    pieces = []
    t = f["hover_before_s"]

    def rest_to_rest(a: int, b: int) -> None:  # segments a..b-1
        nonlocal t
        if b > a:
            pieces.append(plan_min_snap(wps[a:b + 1], times[a:b], t0=t))
            t += float(times[a:b].sum())

    rest_to_rest(0, first)
    rest_to_rest(first, last)
    if f["landing_hold"]:
        pieces.append(constant_reference(wps[last], t, t + times[last]))
        t += float(times[last])
    if f["land"]:
        rest_to_rest(len(times) - 1, len(times))
    coef = np.concatenate([c for c, _ in pieces])
    knots = np.concatenate([pieces[0][1][:1], *[k[1:] for _, k in pieces]])
    return np.ascontiguousarray(coef), np.ascontiguousarray(knots)


def flight_from_dict(raw: dict[str, Any], name: str, source: Path | None = None) -> Flight:
    """Validate a flight table (as read from TOML) and plan its trajectory."""
    where = str(source) if source is not None else name
    try:
        f = _parse(raw)
    except ConfigError as exc:  # one line naming the file and the key
        raise FileKeyError("flight file", where, exc.key, exc.detail) from None
    if len(f["segment_times_s"]) == 0:
        coef, knots = constant_reference(f["waypoints"][0], 0.0, f["duration_s"])
    elif f["take_off"] or f["land"]:
        coef, knots = _plan_in_pieces(f)
    else:
        coef, knots = plan_min_snap(f["waypoints"], f["segment_times_s"], t0=f["hover_before_s"])
    return Flight(
        name=name,
        source=source if source is not None else Path(name),
        description=f["description"],
        waypoints=f["waypoints"],
        segment_times_s=f["segment_times_s"],
        hover_before_s=f["hover_before_s"],
        hover_after_s=f["hover_after_s"],
        duration_s=f["duration_s"],
        eval_window_s=f["eval_window_s"],
        coef=coef,
        knots=knots,
        paper_rms_cm=f["paper_rms_cm"],
        paper_row=f["paper_row"],
        take_off=f["take_off"],
        land=f["land"],
    )


def load_flight(name_or_path: str) -> Flight:
    """Load a shipped flight by name (``traj_1s``) or a flight file by path."""
    p = resolve_flight(name_or_path)
    return flight_from_dict(load_toml(p, "flight"), name=p.stem, source=p)


# --------------------------------------------------------------------------- feasibility

class InfeasibleFlight(ConfigError):
    """The planned reference asks for more than the robot can give (``key`` = the limit)."""

    def __init__(
        self,
        flight: str,
        limit: str,
        quantity: str,
        value: float,
        bound: float,
        unit: str,
        t_peak: float,
        t_first: float,
        below: bool = False,
    ) -> None:
        side = "below" if below else "above"
        ValueError.__init__(
            self,
            f"flight '{flight}' is infeasible: {quantity} reaches {value:.4g} {unit} at "
            f"t = {t_peak:.3f} s, {side} the limit {limit} = {bound:.4g} {unit} "
            f"(first at t = {t_first:.3f} s)",
        )
        self.key = limit
        self.limit = limit
        self.quantity = quantity
        self.value = value
        self.bound = bound
        self.t_peak = t_peak
        self.t_first = t_first


@dataclass(frozen=True)
class FlightLimits:
    """What the robot can do; built from the rig config by :meth:`from_config`."""

    thrust_max_m_s2: float
    tilt_max_rad: float
    rate_max_rad_s: float
    torque_max_N_m: tuple[float, float, float]
    inertia_kg_m2: tuple[float, float, float]
    thrust_min_m_s2: float
    gravity_m_s2: float
    volume_m: tuple[tuple[float, float], ...]

    @classmethod
    def from_config(cls, cfg: RigConfig) -> FlightLimits:
        """From a full loaded rig config; a missing key is a ``ConfigError`` naming it.

        The planning limits ``[limits]`` (tilt, rate) are about half the safety cut-offs
        (the shipped flights peak at 0.31 rad, 2.6 rad/s), so a planned flight leaves
        margin for feedback before the trip. The thrust floor is the controller's Γ
        floor: below it the lateral law saturates. The volume is the safety geofence.
        """
        robot, lim, safety = section(cfg, "robot"), section(cfg, "limits"), section(cfg, "safety")
        volume = tuple(
            (float(lo), float(hi))
            for lo, hi in zip(safety["volume_min_m"], safety["volume_max_m"], strict=True)
        )
        return cls(
            thrust_max_m_s2=float(robot["thrust_max_m_s2"]),
            tilt_max_rad=float(lim["tilt_max_rad"]),
            rate_max_rad_s=float(lim["rate_max_rad_s"]),
            torque_max_N_m=tuple(float(x) for x in robot["torque_max_N_m"]),  # type: ignore[arg-type]
            inertia_kg_m2=tuple(float(x) for x in robot["inertia_kg_m2"]),  # type: ignore[arg-type]
            thrust_min_m_s2=float(require(cfg, "controller.gamma_floor_m_s2")),
            gravity_m_s2=float(robot["gravity_m_s2"]),
            volume_m=volume,
        )

    @classmethod
    def shipped(cls) -> FlightLimits:
        """The limits of the shipped config (configs/default.toml), for callers without one."""
        return cls.from_config(shipped())


@dataclass(frozen=True)
class FeedForward:
    """Feed-forward demands of a reference on a time grid (zero yaw assumed)."""

    t: np.ndarray  # (N,)
    pos: np.ndarray  # (N, 3)
    speed: np.ndarray  # (N,) m/s
    accel: np.ndarray  # (N,) |r_d''| m/s^2
    thrust: np.ndarray  # (N,) |r_d'' - g| m/s^2
    tilt: np.ndarray  # (N,) rad
    rate: np.ndarray  # (N,) |omega_xy| rad/s
    torque_xy: np.ndarray  # (N,) N m, max(Jx, Jy) |d omega/dt|
    torque_z: np.ndarray  # (N,) N m, gyroscopic |Jy - Jx| |omega|^2 / 2


SAMPLES_PER_SEGMENT = 65


def feed_forward(flight: Flight, limits: FlightLimits, dt: float = 1e-3) -> FeedForward:
    """Differential flatness of the reference: thrust, tilt, body rate and torque over time.

    With a = r̈_d - g = Γ ẑ: ż = (r⁽³⁾ - (ẑ·r⁽³⁾) ẑ)/Γ, Ω = ẑ × ż, and
    Ω̇ = ẑ × (r⁽⁴⁾ - 2 (ẑ·r⁽³⁾) ż)/Γ. The body-x/y split of Ω̇ depends on yaw, so the
    larger of Jx, Jy is used (conservative).
    """
    t0, t1 = float(flight.knots[0]), float(flight.knots[-1])
    n = max(2, int(math.ceil((t1 - t0) / dt)) + 1)
    # a segment the grid samples fewer than SAMPLES_PER_SEGMENT times gets that many of
    # its own (a 5 cm move in a 1 ns segment fell between the millisecond samples)
    per_seg = [np.linspace(a, b, SAMPLES_PER_SEGMENT)
               for a, b in zip(flight.knots[:-1], flight.knots[1:], strict=True)
               if (b - a) / dt < SAMPLES_PER_SEGMENT - 1]
    t = np.union1d(np.linspace(t0, t1, n), np.concatenate([flight.knots, *per_seg]))
    ref = flight.sample(t)
    g = np.array([0.0, 0.0, -limits.gravity_m_s2])
    acc = ref[:, 2]
    a = acc - g
    gam = np.linalg.norm(a, axis=1)
    gsafe = np.maximum(gam, 1e-12)
    z = a / gsafe[:, None]
    jerk = ref[:, 3]
    snap = ref[:, 4]
    jpar = np.sum(z * jerk, axis=1)
    zdot = (jerk - jpar[:, None] * z) / gsafe[:, None]
    rate = np.linalg.norm(zdot, axis=1)
    omega_dot = np.cross(z, snap - 2.0 * jpar[:, None] * zdot) / gsafe[:, None]
    jx, jy, _ = limits.inertia_kg_m2
    return FeedForward(
        t=t,
        pos=ref[:, 0],
        speed=np.linalg.norm(ref[:, 1], axis=1),
        accel=np.linalg.norm(acc, axis=1),
        thrust=gam,
        tilt=np.arccos(np.clip(z[:, 2], -1.0, 1.0)),
        rate=rate,
        torque_xy=max(jx, jy) * np.linalg.norm(omega_dot, axis=1),
        torque_z=0.5 * abs(jy - jx) * rate**2,
    )


def _refuse(
    flight: Flight,
    t: np.ndarray,
    value: np.ndarray,
    bound: float,
    limit: str,
    quantity: str,
    unit: str,
    below: bool = False,
) -> None:
    bad = value < bound if below else value > bound
    if np.any(bad):
        k = int(np.argmin(value)) if below else int(np.argmax(value))
        first = int(np.argmax(bad))
        raise InfeasibleFlight(
            flight.name, limit, quantity, float(value[k]), bound, unit, float(t[k]),
            float(t[first]), below,
        )  # fmt: skip


def check_feasible(flight: Flight, limits: FlightLimits) -> None:
    """Raise :class:`InfeasibleFlight` naming the first limit (in the order below) exceeded.

    Order: tracking volume, thrust max, thrust min, tilt, angular rate, torque. Sampled
    every millisecond over the manoeuvre and at every knot, and at least
    :data:`SAMPLES_PER_SEGMENT` times in each segment, however short.
    """
    ff = feed_forward(flight, limits)
    t = ff.t
    for a, (lo, hi) in enumerate(limits.volume_m):
        name = f"tracking volume ({'xyz'[a]})"
        _refuse(flight, t, ff.pos[:, a], hi, name, f"{'xyz'[a]} position", "m")
        _refuse(flight, t, ff.pos[:, a], lo, name, f"{'xyz'[a]} position", "m", below=True)
    _refuse(flight, t, ff.thrust, limits.thrust_max_m_s2, "thrust_max_m_s2", "thrust", "m/s^2")
    _refuse(
        flight, t, ff.thrust, limits.thrust_min_m_s2, "thrust_min_m_s2", "thrust", "m/s^2",
        below=True,
    )  # fmt: skip
    _refuse(flight, t, ff.tilt, limits.tilt_max_rad, "tilt_max_rad", "tilt", "rad")
    _refuse(flight, t, ff.rate, limits.rate_max_rad_s, "rate_max_rad_s", "angular rate", "rad/s")
    tx, ty, tz = limits.torque_max_N_m
    _refuse(flight, t, ff.torque_xy, min(tx, ty), "torque_max_N_m (x/y)", "roll/pitch torque",
            "N m")  # fmt: skip
    _refuse(flight, t, ff.torque_z, tz, "torque_max_N_m (z)", "yaw torque", "N m")


def peaks(flight: Flight, limits: FlightLimits | None = None) -> dict[str, float]:
    """Peak feed-forward demands of a flight (for reports and the README)."""
    ff = feed_forward(flight, limits or FlightLimits.shipped())
    return {
        "speed_m_s": float(ff.speed.max()),
        "accel_m_s2": float(ff.accel.max()),
        "thrust_max_m_s2": float(ff.thrust.max()),
        "thrust_min_m_s2": float(ff.thrust.min()),
        "tilt_rad": float(ff.tilt.max()),
        "rate_rad_s": float(ff.rate.max()),
        "torque_xy_N_m": float(ff.torque_xy.max()),
    }

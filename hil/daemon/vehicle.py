"""What the daemon's host side needs from the rig: the :class:`Vehicle` protocol.

Why an interface: the MAVLink endpoint, the lifecycle and the mission planner must
never touch the 10 kHz loop's arrays directly (a Python thread that reads or writes
them mid-tick breaks the loop's timing and its determinism). Everything they need
goes through these few calls, each of which an implementation answers from a
snapshot or a request slot without waiting on the loop. The real executive implements
this; :class:`SimulatedVehicle` is the pure-Python stand-in the tests fly.

Conventions (all SI):
  * world frame z UP (x forward, y left), the rig's mocap frame; the endpoint converts
    to MAVLink NED.
  * attitude quaternion ``quat`` = (w, x, y, z), body (x forward, y left, z up) → world.
  * ``euler`` = (roll, pitch, yaw) rad, ZYX, of the same rotation (z-up convention).
  * body rates in the body frame, rad/s.

``telemetry()`` returns a dict with at least::

    t         float  vehicle time, s (tick count * dt for the executive)
    pos       (3,)   position, m, z up
    vel       (3,)   velocity, m/s
    quat      (4,)   attitude (w, x, y, z)
    euler     (3,)   roll, pitch, yaw, rad
    rates     (3,)   body rates, rad/s
    ref       (3,)   reference position r_d, m
    armed     bool   outputs live
    landed    bool   on the floor with outputs safe after a landing (or never flown)
    pose_fresh bool
    pose_fresh_s float  how long the pose has been fresh without a break, s (0 when stale)
    flight    str | None  name of the flight being flown
    flight_t  float  time into the flight, s (0 when none)
    flight_done bool the flight's reference has ended (holding its last point)
    load      float  loop load 0..1 (TET / period), for SYS_STATUS
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hil.daemon import params as P
from hil.runtime.flight import Flight


@runtime_checkable
class Vehicle(Protocol):
    """The rig as the daemon's host side sees it. No method may block on the tick.

    Commands (``arm`` ... ``start_flight``, ``set_param``) validate and return at once;
    the implementation applies them at the next tick boundary (the loop reads a request
    slot between ticks). Queries answer from the latest published snapshot.
    """

    def pose_fresh(self) -> bool:
        """Whether an accepted mocap frame is younger than the stale-pose limit."""
        ...

    def telemetry(self) -> dict[str, Any]:
        """A snapshot of the state (keys in the module docstring); never waits on the loop."""
        ...

    def arm(self) -> tuple[bool, str]:
        """Outputs live on the ground (drive biased, zero thrust) — refused on a stale pose."""
        ...

    def disarm(self) -> tuple[bool, str]:
        """Outputs safe (on the ground)."""
        ...

    def kill(self) -> tuple[bool, str]:
        """Latch the ``kill`` cut-off now: outputs safe in the next tick, whatever the state."""
        ...

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        """Climb to ``altitude_m`` (z up) above the current x, y and hover."""
        ...

    def land(self) -> tuple[bool, str]:
        """Descend; on touchdown make the outputs safe and report ``landed``."""
        ...

    def hold(self) -> tuple[bool, str]:
        """Stop the flight (or the descent) and hover where the reference is now."""
        ...

    def start_flight(self, flight: Flight) -> tuple[bool, str]:
        """Fly ``flight`` from its t = 0 (the vehicle must be near ``flight.start``)."""
        ...

    def cutoff(self) -> tuple[str, float] | None:
        """The latched cut-off (cause name from hil.runtime.safety.CAUSE_NAMES, time) or None."""
        ...

    def reset_cutoff(self) -> tuple[bool, str]:
        """Clear the latch; refused while the cause still holds (stale pose, outside fence)."""
        ...

    def cutoff_figures(self) -> str:
        """The latched cut-off's detail and the figures that explain it, in one line
        ("" when none is latched or the vehicle has none): the STATUSTEXT carries it."""
        ...

    def notices(self) -> list[tuple[str, str]]:
        """What the vehicle found out by itself since the last call, as (level, text)
        with level "info", "warning" or "error" (a take-off that does not climb, ...)."""
        ...

    def param_table(self) -> Sequence[P.ParamSpec]:
        """The parameters this vehicle exposes (normally :data:`hil.daemon.params.PARAMS`)."""
        ...

    def get_param(self, name: str) -> float | None:
        """Current value (the one in effect from the next tick boundary), None if unknown."""
        ...

    def set_param(self, name: str, value: float) -> tuple[bool, str]:
        """Range-check and queue ``name = value``; applied at the next tick boundary."""
        ...


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


class SimulatedVehicle:
    """A kinematic stand-in: the pose moves toward the reference at ``speed_m_s`` (no physics).

    It advances lazily: every call first runs the ticks of ``tick_s`` that elapsed on
    ``clock`` since the last call (at most ``max_catchup`` ticks, so an idle test does
    not spin), so no thread is needed and an injected clock makes it deterministic.
    Queued parameter sets and commands take effect at those tick boundaries, as in the
    executive. It models the safety cut-offs the daemon must report: stale pose while
    armed, geofence (SAF_VMIN/VMAX), kill. A cut-off in the air drops it to the floor.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any] | None = None,
        *,
        speed_m_s: float = 1.0,
        tick_s: float = 0.002,
        start_pos: Sequence[float] = (0.0, 0.0, 0.0),
        start_distance_m: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
        max_catchup: int = 5000,
    ) -> None:
        self._lock = threading.RLock()
        self._clock = clock
        self._t0 = clock()
        self._last = self._t0
        self.tick_s = tick_s
        self.speed_m_s = speed_m_s
        self.start_distance_m = start_distance_m
        self.max_catchup = max_catchup
        self.k = 0  # ticks run
        self.pos = np.array(start_pos, float)
        self.vel = np.zeros(3)
        self.ref = self.pos.copy()
        self.quat = np.array([1.0, 0.0, 0.0, 0.0])
        self.rates = np.zeros(3)
        self.armed = False
        self.landed = True
        self.landing = False
        self._pose_ok = True
        # vehicle time the pose became fresh: tracked since before the start (an ideal
        # estimator), until a simulated mocap loss
        self._fresh_since = -math.inf
        self._cut: tuple[str, float] | None = None
        self._flight: Flight | None = None
        self._flight_t0 = 0.0
        self._flight_ref: np.ndarray | None = None
        self._requested = P.initial_values(cfg)  # what get_param answers
        self.active_params = dict(self._requested)  # what the "tick" uses
        self._pending: list[tuple[str, float]] = []

    # ------------------------------------------------------------------ the "tick"
    @property
    def t(self) -> float:
        return self.k * self.tick_s

    def _advance(self) -> None:
        now = self._clock()
        n = int((now - self._last) / self.tick_s)
        if n <= 0:
            return
        self._last += n * self.tick_s
        for _ in range(min(n, self.max_catchup)):
            self._tick()
        if n > self.max_catchup:  # idle for long: jump the clock, not the pose
            self.k += n - self.max_catchup

    def _tick(self) -> None:
        self.k += 1
        for name, value in self._pending:  # tick boundary: apply queued parameters
            self.active_params[name] = value
        self._pending.clear()
        ap = self.active_params
        if self._cut is not None or not self.armed:
            self.vel[:] = 0.0
            return
        if not self._pose_ok:
            self._trip("stale-pose")
            return
        if self._flight_ref is not None:
            i = int(round((self.t - self._flight_t0) / self.tick_s))
            if i >= len(self._flight_ref):
                self._flight_ref = None  # done: hold the last waypoint
            else:
                self.ref = self._flight_ref[i].copy()
        if self.landing:
            self.ref[2] = max(0.0, self.ref[2] - ap["LND_SPEED"] * self.tick_s)
        e = self.ref - self.pos
        d = float(np.linalg.norm(e))
        step = self.speed_m_s * self.tick_s
        new = self.ref.copy() if d <= step else self.pos + e * (step / d)
        new[2] = max(new[2], 0.0)
        self.vel = (new - self.pos) / self.tick_s
        self.pos = new
        lo = np.array([ap["SAF_VMIN_X"], ap["SAF_VMIN_Y"], ap["SAF_VMIN_Z"]])
        hi = np.array([ap["SAF_VMAX_X"], ap["SAF_VMAX_Y"], ap["SAF_VMAX_Z"]])
        if np.any(self.pos < lo) or np.any(self.pos > hi):
            self._trip("geofence")
            return
        if self.landing and self.ref[2] <= 0.0 and self.pos[2] <= 1e-4:
            self.landing = False
            self.landed = True
            self.armed = False  # outputs safe on touchdown

    def _trip(self, cause: str) -> None:
        if self._cut is None:
            self._cut = (cause, self.t)
        self.armed = False
        self.landing = False
        self._flight = None
        self._flight_ref = None
        self.pos[2] = 0.0  # it drops
        self.vel[:] = 0.0
        self.ref = self.pos.copy()
        self.landed = True

    # ------------------------------------------------------------------ test hooks
    def set_pose_fresh(self, fresh: bool) -> None:
        """Simulate mocap loss (False) or recovery (True)."""
        with self._lock:
            self._advance()
            if fresh and not self._pose_ok:
                self._fresh_since = self.t
            self._pose_ok = bool(fresh)

    def set_attitude(self, roll: float, pitch: float, yaw: float, rates: Sequence[float] = (0, 0, 0)
                     ) -> None:
        """Pose the body (z-up Euler ZYX) so attitude telemetry has something to convert."""
        with self._lock:
            self.quat = _quat_from_euler(roll, pitch, yaw)
            self.rates = np.array(rates, float)

    # ------------------------------------------------------------------ Vehicle
    def pose_fresh(self) -> bool:
        with self._lock:
            self._advance()
            return self._pose_ok

    def telemetry(self) -> dict[str, Any]:
        with self._lock:
            self._advance()
            w, x, y, z = self.quat
            roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
            pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            return {
                "t": self.t,
                "pos": self.pos.copy(),
                "vel": self.vel.copy(),
                "quat": self.quat.copy(),
                "euler": np.array([roll, pitch, yaw]),
                "rates": self.rates.copy(),
                "ref": self.ref.copy(),
                "armed": self.armed,
                "landed": self.landed,
                "pose_fresh": self._pose_ok,
                "pose_fresh_s": (self.t - self._fresh_since) if self._pose_ok else 0.0,
                "flight": self._flight.name if self._flight is not None else None,
                "flight_t": (self.t - self._flight_t0) if self._flight is not None else 0.0,
                # the reference reached its end (a take-off's target, a flight's last point)
                "flight_done": (self.armed and not self.landing and self._flight_ref is None
                                and float(np.linalg.norm(self.ref - self.pos)) < 1e-4),
                "load": 0.05 if self.armed else 0.01,
            }

    def arm(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if self._cut is not None:
                return False, f"cut off ({self._cut[0]})"
            if not self._pose_ok:
                return False, "pose stale"
            if self.armed:
                return False, "already armed"
            self.armed = True
            self.ref = self.pos.copy()
            return True, "armed"

    def disarm(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if self.pos[2] > 0.005:
                return False, f"airborne (z = {self.pos[2]:.3f} m)"
            self.armed = False
            self.landing = False
            return True, "disarmed"

    def kill(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            self._trip("kill")
            return True, "killed"

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if not self.armed:
                return False, "not armed"
            top = self.active_params["SAF_VMAX_Z"]
            if not 0.0 < altitude_m < top:
                return False, f"altitude {altitude_m:.3f} m outside (0, {top:g}) m"
            self.ref = np.array([self.pos[0], self.pos[1], altitude_m])
            self.landed = False
            self.landing = False
            return True, "taking off"

    def land(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if not self.armed:
                return False, "not armed"
            self._flight = None
            self._flight_ref = None
            self.ref = self.pos.copy()
            self.landing = True
            return True, "landing"

    def hold(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if not self.armed or self.landed:
                return False, "not flying"
            self._flight_ref = None
            self.landing = False
            return True, "holding"  # self.ref: where the reference is now

    def start_flight(self, flight: Flight) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if not self.armed:
                return False, "not armed"
            d = float(np.linalg.norm(self.pos - flight.start))
            if d > self.start_distance_m:
                return False, (f"{d * 100:.1f} cm from the flight's start "
                               f"{np.round(flight.start, 3).tolist()}: fly there first")
            n = int(math.ceil(flight.duration_s / self.tick_s)) + 1
            tt = np.arange(n) * self.tick_s
            self._flight_ref = flight.sample(tt)[:, 0, :]
            self._flight = flight
            self._flight_t0 = self.t
            self.landed = False
            self.landing = False
            return True, f"flying {flight.name}"

    def cutoff(self) -> tuple[str, float] | None:
        with self._lock:
            self._advance()
            return self._cut

    def cutoff_figures(self) -> str:
        return ""  # a kinematic stand-in has no timing to report

    def notices(self) -> list[tuple[str, str]]:
        return []

    def reset_cutoff(self) -> tuple[bool, str]:
        with self._lock:
            self._advance()
            if self._cut is None:
                return True, "no cut-off latched"
            if self._cut[0] == "stale-pose" and not self._pose_ok:
                return False, "stale-pose still true"
            self._cut = None
            self.armed = False
            return True, "cut-off cleared"

    def param_table(self) -> Sequence[P.ParamSpec]:
        return P.PARAMS

    def get_param(self, name: str) -> float | None:
        with self._lock:
            return self._requested.get(name)

    def set_param(self, name: str, value: float) -> tuple[bool, str]:
        with self._lock:
            ok, why = P.check_value(name, float(value), self._requested)
            if not ok:
                return False, why
            self._requested[name] = float(value)
            self._pending.append((name, float(value)))
            return True, "queued for the next tick"

"""The daemon's lifecycle state machine: the one owner of every arm/fly/land/cut-off transition.

States::

    INIT ──boot──► STANDBY ──arm──► ARMED ──takeoff / start_flight──► FLYING
                     ▲  ▲             │                                  │  ▲ start_flight
                     │  └──disarm─────┘                                  │  └─(new flight)
                     │                                     land          ▼
                     └─────────────── landed ◄──────────────────────── LANDING

    FLYING / LANDING ──hold──► FLYING (hovering where the reference is)
    kill: STANDBY / ARMED / FLYING / LANDING ──► CUTOFF (latched, cause "kill")
    cut-off reported by the vehicle: ARMED / FLYING / LANDING ──► CUTOFF (latched, its cause)
    CUTOFF ──reset──► STANDBY, refused while the vehicle says the cause persists

Why a separate machine rather than flags in the endpoint: a ground station, a CLI and
the executive's own supervisor can all ask for transitions; one place decides which are
legal, so an ARM that arrives during LANDING or after a latched cut-off is refused with
a reason instead of half-happening. Every event method returns ``(ok, reason)``; a
refused event changes nothing. Vehicle actions are requested *before* the state
changes, so a vehicle that refuses (e.g. stale pose on arm) leaves the state as it was.

Flight modes. Besides its state the machine keeps a :class:`Mode` (what the robot is
doing in the air) and reports both in PX4's custom-mode convention: HEARTBEAT
``custom_mode`` = PX4 main mode << 16 | sub mode << 24 (``px4_custom_mode.h``), every
active state an AUTO sub mode (READY on the ground, TAKEOFF, MISSION, LOITER for a hover
or a hold, LAND). Why PX4's and not ArduPilot's: MAVSDK decodes PX4's custom modes for
any autopilot that is not ArduPilot (``flight_mode`` HOLD, MISSION, LAND...) and sends
PX4's DO_SET_MODE for ``hold()`` and ``mission_raw.start_mission()``; ArduPilot's modes
are numbered per vehicle type and pymavlink has no table for a flapping-wing one. The
low 16 bits, which PX4 leaves reserved, keep the rig's own state (bits 0-7) and cut-off
cause (bits 8-15), so a tool can still tell CUTOFF and why without parsing STATUSTEXT.

Pre-arm checks (:func:`prearm_failures`): pose fresh, estimator settled (the pose fresh
for a while and the robot at rest), attitude level within ``mavlink.prearm_tilt_deg``,
inside the geofence, no cut-off latched. ``arm`` refuses with the first failure; the
endpoint reports the whole result as SYS_STATUS's pre-arm bit.

The machine is not thread-safe by itself; the MAVLink endpoint calls it from its one
thread. :meth:`Lifecycle.poll` folds in what the vehicle reports on its own (a cut-off
tripped in the tick, touchdown after a landing).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from enum import IntEnum
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mav

from hil.core.config import shipped_if_none

if TYPE_CHECKING:
    from hil.daemon.vehicle import Vehicle
    from hil.runtime.flight import Flight


class State(IntEnum):
    """Lifecycle states; the value is also the low byte of HEARTBEAT ``custom_mode``."""

    INIT = 0
    STANDBY = 1
    ARMED = 2
    FLYING = 3
    LANDING = 4
    CUTOFF = 5


class Mode(IntEnum):
    """What the robot does in the air (the PX4 AUTO sub mode it is reported as)."""

    NONE = 0  # INIT, CUTOFF: no flight mode
    READY = 1  # on the ground (STANDBY, ARMED)
    TAKEOFF = 2
    LOITER = 3  # hovering: after a take-off or a mission, or on hold
    MISSION = 4
    LAND = 6


# PX4's px4_custom_mode.h: main mode AUTO, whose sub modes Mode mirrors
PX4_MAIN_AUTO = 4
PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO",
                  6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}

#: How long the pose must have been fresh before the estimate counts as settled (the
#: position filter's 30 Hz third-order derivative settles within ~50 ms).
SETTLE_S = 0.1
#: At rest on the pad: an estimate moving faster than this is not settled (or the robot
#: is being carried); generous against the mocap noise the filters pass.
REST_SPEED_M_S = 0.05
REST_RATE_RAD_S = 2.0
#: How long a kill waits for the vehicle to report its latched tick before the cut-off
#: is told without it.
KILL_TICK_WAIT_S = 0.5


def px4_custom_mode(mode: Mode) -> int:
    """The PX4 part of ``custom_mode`` (bits 16-31) for ``mode``; 0 for NONE."""
    if mode == Mode.NONE:
        return 0
    return (PX4_MAIN_AUTO << 16) | (int(mode) << 24)


def tilt_deg(euler: Any) -> float:
    """Angle between the body z axis and the vertical, degrees (ZYX roll, pitch)."""
    c = math.cos(float(euler[0])) * math.cos(float(euler[1]))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def prearm_failures(vehicle: Vehicle, tm: Mapping[str, Any], tilt_max_deg: float
                    ) -> list[str]:
    """Why the robot may not arm now (empty: it may), in the order they are told.

    A telemetry key the vehicle does not report skips its check (the Vehicle protocol
    says every real vehicle reports them).
    """
    out: list[str] = []
    cut = vehicle.cutoff()
    if cut is not None:
        out.append(f"cut off ({cut[0]}); reset first (disarm)")
    if not vehicle.pose_fresh():
        out.append("pose stale (no fresh mocap frame)")
        return out
    fresh_s = float(tm.get("pose_fresh_s", math.inf))
    if fresh_s < SETTLE_S:
        out.append(f"estimator settling (pose fresh for {fresh_s:.2f} s < {SETTLE_S:g} s)")
    if "vel" in tm and (v := float(sum(x * x for x in tm["vel"]) ** 0.5)) > REST_SPEED_M_S:
        out.append(f"estimator not at rest (speed {v:.3f} m/s > {REST_SPEED_M_S:g})")
    if "rates" in tm and (w := float(sum(x * x for x in tm["rates"]) ** 0.5)) > REST_RATE_RAD_S:
        out.append(f"estimator not at rest (rate {w:.2f} rad/s > {REST_RATE_RAD_S:g})")
    if "euler" in tm and (tilt := tilt_deg(tm["euler"])) > tilt_max_deg:
        out.append(f"tilted {tilt:.1f} deg > {tilt_max_deg:g} deg (level the robot on its pad)")
    if "pos" in tm and not inside_fence(vehicle, tm["pos"]):
        out.append("outside the geofence (SAF_VMIN_*/SAF_VMAX_*)")
    return out


def inside_fence(vehicle: Vehicle, pos: Any) -> bool:
    """Whether ``pos`` (z up) is inside the geofence the vehicle's parameters set."""
    for i, ax in enumerate("XYZ"):
        lo, hi = vehicle.get_param(f"SAF_VMIN_{ax}"), vehicle.get_param(f"SAF_VMAX_{ax}")
        if lo is None or hi is None:
            continue
        if not lo <= float(pos[i]) <= hi:
            return False
    return True


#: States in which the outputs may be live; a cut-off can only trip from these.
ACTIVE_STATES = frozenset({State.ARMED, State.FLYING, State.LANDING})

# HEARTBEAT mapping: state -> (MAV_STATE, extra base_mode flags). CUSTOM_MODE_ENABLED is
# always set so a ground station decodes custom_mode = state | (cut-off cause << 8).
_MAV_STATE = {
    State.INIT: (mav.MAV_STATE_BOOT, 0),
    State.STANDBY: (mav.MAV_STATE_STANDBY, 0),
    State.ARMED: (mav.MAV_STATE_ACTIVE, mav.MAV_MODE_FLAG_SAFETY_ARMED),
    State.FLYING: (
        mav.MAV_STATE_ACTIVE,
        mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        | mav.MAV_MODE_FLAG_AUTO_ENABLED,
    ),
    State.LANDING: (
        mav.MAV_STATE_ACTIVE,
        mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_AUTO_ENABLED,
    ),
    # Outputs are forced safe (a flying robot drops): EMERGENCY, not armed.
    State.CUTOFF: (mav.MAV_STATE_EMERGENCY, 0),
}


def default_mode(state: State) -> Mode:
    """The mode a state implies when nothing more specific is known."""
    return {State.STANDBY: Mode.READY, State.ARMED: Mode.READY, State.FLYING: Mode.LOITER,
            State.LANDING: Mode.LAND}.get(state, Mode.NONE)


def mavlink_mode(state: State, cause_code: int = 0, mode: Mode | None = None
                 ) -> tuple[int, int, int]:
    """``(base_mode, custom_mode, system_status)`` for a HEARTBEAT in ``state``.

    ``custom_mode`` = state value | cut-off cause code << 8 | PX4 main mode << 16 | PX4 sub
    mode << 24: the cause code is the index into :data:`hil.runtime.safety.CAUSE_NAMES`
    (0 outside CUTOFF); ``mode`` defaults to :func:`default_mode`.
    """
    status, flags = _MAV_STATE[state]
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | flags
    custom = int(state) | ((cause_code & 0xFF) << 8 if state == State.CUTOFF else 0)
    custom |= px4_custom_mode(default_mode(state) if mode is None else mode)
    return base, custom, status


class Lifecycle:
    """State machine driving a :class:`~hil.daemon.vehicle.Vehicle`; see the module doc."""

    def __init__(self, vehicle: Vehicle, prearm_tilt_deg: float | None = None) -> None:
        self.vehicle = vehicle
        self.prearm_tilt_deg = float(shipped_if_none(prearm_tilt_deg, "mavlink.prearm_tilt_deg"))
        self.state = State.INIT
        self.mode = Mode.NONE
        self.cause: str | None = None  # cut-off cause name while in CUTOFF
        self.cause_t: float | None = None
        # a kill's latched tick: known once the vehicle reports it (the rig's snapshot
        # trails the tick by up to 50 ms); poll() reports the cut-off then
        self.cutoff_pending = False
        self._kill_at = 0.0
        self.history: list[tuple[State, State, str]] = []  # (from, to, why), for logs/tests

    # ------------------------------------------------------------------ helpers
    def _go(self, new: State, why: str) -> tuple[bool, str]:
        self.history.append((self.state, new, why))
        if len(self.history) > 1000:
            del self.history[:500]
        self.state = new
        if new != State.FLYING:  # FLYING's mode is set by the event that flies
            self.mode = default_mode(new)
        return True, why

    def _illegal(self, event: str, allowed: str) -> tuple[bool, str]:
        return False, f"{event} refused in {self.state.name}: only from {allowed}"

    # ------------------------------------------------------------------ events
    def boot(self) -> tuple[bool, str]:
        """INIT → STANDBY once the executive is warm and idle with safe outputs."""
        if self.state != State.INIT:
            return self._illegal("boot", "INIT")
        return self._go(State.STANDBY, "booted")

    def arm(self) -> tuple[bool, str]:
        """STANDBY → ARMED; refused on a stale pose or when the vehicle refuses."""
        if self.state == State.CUTOFF:
            return False, f"arm refused: cut off ({self.cause}); reset first (disarm)"
        if self.state != State.STANDBY:
            return self._illegal("arm", "STANDBY")
        failures = prearm_failures(self.vehicle, self.vehicle.telemetry(), self.prearm_tilt_deg)
        if failures:
            return False, f"arm refused: {failures[0]}"
        ok, why = self.vehicle.arm()
        if not ok:
            return False, f"arm refused: {why}"
        # the vehicle's word, when it has more to say (a fault it reset on the way)
        return self._go(State.ARMED, why if why.startswith("armed") else "armed")

    def disarm(self) -> tuple[bool, str]:
        """ARMED → STANDBY (on the ground only: airborne states must land or kill).

        Already disarmed (STANDBY, e.g. after the touchdown disarmed it): accepted, as
        PX4 does, so a ground station's land-then-disarm succeeds.
        """
        if self.state == State.STANDBY:
            return True, "disarmed"
        if self.state == State.LANDING and self._touched_down():
            # the touchdown the next poll would fold in: a ground station's disarm sent
            # the moment it sees the robot down must not race the endpoint's poll
            self.landed()
            return True, "landed; disarmed"
        if self.state in (State.FLYING, State.LANDING):
            return False, f"disarm refused in {self.state.name}: land first, or kill"
        if self.state != State.ARMED:
            return self._illegal("disarm", "ARMED")
        ok, why = self.vehicle.disarm()
        if not ok:
            return False, f"disarm refused: {why}"
        return self._go(State.STANDBY, why if why.startswith("disarmed") else "disarmed")

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        """ARMED → FLYING, hovering ``altitude_m`` above the floor (z up)."""
        if self.state != State.ARMED:
            return self._illegal("takeoff", "ARMED")
        ok, why = self.vehicle.takeoff(altitude_m)
        if not ok:
            return False, f"takeoff refused: {why}"
        self.mode = Mode.TAKEOFF
        return self._go(State.FLYING, f"takeoff to {altitude_m:.3f} m")

    def start_flight(self, flight: Flight) -> tuple[bool, str]:
        """ARMED or FLYING (hovering, or replacing the current flight) → FLYING."""
        if self.state not in (State.ARMED, State.FLYING):
            return self._illegal("start_flight", "ARMED, FLYING")
        ok, why = self.vehicle.start_flight(flight)
        if not ok:
            return False, f"flight refused: {why}"
        self.mode = Mode.MISSION
        return self._go(State.FLYING, f"flight {flight.name} started")

    def hold(self) -> tuple[bool, str]:
        """FLYING or LANDING → FLYING, hovering where the reference is (PX4's AUTO.LOITER).

        From LANDING it aborts the descent. Already holding: accepted, nothing changes.
        """
        if self.state not in (State.FLYING, State.LANDING):
            return self._illegal("hold", "FLYING, LANDING")
        if self.state == State.FLYING and self.mode == Mode.LOITER:
            return True, "holding"
        ok, why = self.vehicle.hold()
        if not ok:
            return False, f"hold refused: {why}"
        self.mode = Mode.LOITER
        return self._go(State.FLYING, "holding")

    def land(self) -> tuple[bool, str]:
        """FLYING → LANDING; the vehicle descends and disarms itself on touchdown.

        Already landing: accepted, nothing changes (a ground station may ask twice).
        """
        if self.state == State.LANDING:
            return True, "landing"
        if self.state != State.FLYING:
            return self._illegal("land", "FLYING")
        ok, why = self.vehicle.land()
        if not ok:
            return False, f"land refused: {why}"
        return self._go(State.LANDING, "landing")

    def landed(self) -> tuple[bool, str]:
        """LANDING → STANDBY when the vehicle reports touchdown with outputs safe."""
        if self.state != State.LANDING:
            return self._illegal("landed", "LANDING")
        return self._go(State.STANDBY, "landed")

    def kill(self) -> tuple[bool, str]:
        """Operator kill: any started state → CUTOFF (cause "kill"); always calls vehicle.kill().

        Killing an already cut-off rig is accepted (idempotent) and keeps the first cause.
        """
        if self.state == State.INIT:
            return self._illegal("kill", "STANDBY, ARMED, FLYING, LANDING, CUTOFF")
        self.vehicle.kill()
        if self.state == State.CUTOFF:
            return True, f"already cut off ({self.cause})"
        co = self.vehicle.cutoff()
        self.cause = "kill"
        self.cause_t = co[1] if co is not None else None
        self.cutoff_pending = co is None
        self._kill_at = time.monotonic()
        return self._go(State.CUTOFF, "cut-off: kill")

    def cutoff(self, cause: str, t: float) -> tuple[bool, str]:
        """A cut-off the vehicle tripped by itself: ARMED/FLYING/LANDING → CUTOFF."""
        if self.state not in ACTIVE_STATES:
            return self._illegal("cutoff", "ARMED, FLYING, LANDING")
        self.cause, self.cause_t = cause, t
        self.cutoff_pending = False
        return self._go(State.CUTOFF, f"cut-off: {cause}")

    def reset(self) -> tuple[bool, str]:
        """CUTOFF → STANDBY; refused (state unchanged) while the vehicle says the cause holds."""
        if self.state != State.CUTOFF:
            return self._illegal("reset", "CUTOFF")
        ok, why = self.vehicle.reset_cutoff()
        if not ok:
            return False, f"reset refused: {why}"
        self.cause = self.cause_t = None
        self.cutoff_pending = False
        amp = "amplifier" in why  # a latched amplifier fault was reset with it: say so
        return self._go(State.STANDBY, f"cut-off reset ({why})" if amp else "cut-off reset")

    def poll(self) -> list[tuple[bool, str]]:
        """Fold in what the vehicle did on its own; returns the transitions made.

        Called by the endpoint at its loop rate (tens of Hz): a latched vehicle cut-off
        moves an active state to CUTOFF; touchdown ends LANDING.
        """
        done: list[tuple[bool, str]] = []
        if self.state == State.CUTOFF and self.cutoff_pending:
            co = self.vehicle.cutoff()
            if co is not None or time.monotonic() - self._kill_at > KILL_TICK_WAIT_S:
                self.cause_t = co[1] if co is not None else None
                self.cutoff_pending = False
                done.append((True, f"cut-off: {self.cause}"))  # now with the latched tick
            return done
        if self.state in ACTIVE_STATES:
            co = self.vehicle.cutoff()
            if co is not None:
                done.append(self.cutoff(co[0], co[1]))
                return done
        if self.state == State.LANDING:
            if self._touched_down():
                done.append(self.landed())
        elif self.state == State.FLYING and self.mode in (Mode.TAKEOFF, Mode.MISSION):
            if self.vehicle.telemetry().get("flight_done"):
                what = "take-off" if self.mode == Mode.TAKEOFF else "mission"
                self.mode = Mode.LOITER  # the reference holds its last point: a hover
                done.append((True, f"{what} complete: holding"))
        return done

    def _touched_down(self) -> bool:
        """The vehicle reports touchdown with its outputs made safe."""
        tm = self.vehicle.telemetry()
        return bool(tm.get("landed")) and not tm.get("armed", False)

    def mavlink(self, cause_codes: dict[str, int] | None = None) -> tuple[int, int, int]:
        """HEARTBEAT ``(base_mode, custom_mode, system_status)`` for the current state."""
        code = 0
        if self.state == State.CUTOFF and self.cause is not None:
            code = _cause_code(self.cause) if cause_codes is None else cause_codes.get(
                self.cause, 0)
        return mavlink_mode(self.state, code, self.mode)

    def landed_state(self, tm: Mapping[str, Any]) -> int:
        """EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE) now."""
        if self.state == State.FLYING:
            return (mav.MAV_LANDED_STATE_TAKEOFF if self.mode == Mode.TAKEOFF
                    else mav.MAV_LANDED_STATE_IN_AIR)
        if self.state == State.LANDING:
            return mav.MAV_LANDED_STATE_LANDING
        if self.state == State.CUTOFF and "pos" in tm and float(tm["pos"][2]) > 0.01:
            return mav.MAV_LANDED_STATE_IN_AIR  # cut off in the air: still falling
        if self.state == State.INIT:
            return mav.MAV_LANDED_STATE_UNDEFINED
        return mav.MAV_LANDED_STATE_ON_GROUND


def _cause_code(name: str) -> int:
    from hil.runtime.safety import CAUSE_NAMES

    try:
        return CAUSE_NAMES.index(name)
    except ValueError:
        return 0xFF  # a cause the safety table does not know

"""The daemon's lifecycle state machine: the one owner of every arm/fly/land/cut-off transition.

States::

    INIT ──boot──► STANDBY ──arm──► ARMED ──takeoff / start_flight──► FLYING
                     ▲  ▲             │                                  │  ▲ start_flight
                     │  └──disarm─────┘                                  │  └─(new flight)
                     │                                     land          ▼
                     └─────────────── landed ◄──────────────────────── LANDING

    kill: STANDBY / ARMED / FLYING / LANDING ──► CUTOFF (latched, cause "kill")
    cut-off reported by the vehicle: ARMED / FLYING / LANDING ──► CUTOFF (latched, its cause)
    CUTOFF ──reset──► STANDBY, refused while the vehicle says the cause persists

Why a separate machine rather than flags in the endpoint: a ground station, a CLI and
the executive's own supervisor can all ask for transitions; one place decides which are
legal, so an ARM that arrives during LANDING or after a latched cut-off is refused with
a reason instead of half-happening. Every event method returns ``(ok, reason)``; a
refused event changes nothing. Vehicle actions are requested *before* the state
changes, so a vehicle that refuses (e.g. stale pose on arm) leaves the state as it was.

The machine is not thread-safe by itself; the MAVLink endpoint calls it from its one
thread. :meth:`Lifecycle.poll` folds in what the vehicle reports on its own (a cut-off
tripped in the tick, touchdown after a landing).
"""

from __future__ import annotations

from enum import IntEnum
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mav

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


def mavlink_mode(state: State, cause_code: int = 0) -> tuple[int, int, int]:
    """``(base_mode, custom_mode, system_status)`` for a HEARTBEAT in ``state``.

    ``custom_mode`` = state value | (cut-off cause code << 8), the cause code being the
    index into :data:`hil.runtime.safety.CAUSE_NAMES` (0 outside CUTOFF), so a ground station
    can show why the rig is cut off without parsing STATUSTEXT.
    """
    status, flags = _MAV_STATE[state]
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | flags
    custom = int(state) | ((cause_code & 0xFF) << 8 if state == State.CUTOFF else 0)
    return base, custom, status


class Lifecycle:
    """State machine driving a :class:`~hil.daemon.vehicle.Vehicle`; see the module doc."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.state = State.INIT
        self.cause: str | None = None  # cut-off cause name while in CUTOFF
        self.cause_t: float | None = None
        self.history: list[tuple[State, State, str]] = []  # (from, to, why), for logs/tests

    # ------------------------------------------------------------------ helpers
    def _go(self, new: State, why: str) -> tuple[bool, str]:
        self.history.append((self.state, new, why))
        if len(self.history) > 1000:
            del self.history[:500]
        self.state = new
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
        if not self.vehicle.pose_fresh():
            return False, "arm refused: pose stale (no fresh mocap frame)"
        ok, why = self.vehicle.arm()
        if not ok:
            return False, f"arm refused: {why}"
        # the vehicle's word, when it has more to say (a fault it reset on the way)
        return self._go(State.ARMED, why if why.startswith("armed") else "armed")

    def disarm(self) -> tuple[bool, str]:
        """ARMED → STANDBY (on the ground only: airborne states must land or kill)."""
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
        return self._go(State.FLYING, f"takeoff to {altitude_m:.3f} m")

    def start_flight(self, flight: Flight) -> tuple[bool, str]:
        """ARMED or FLYING (hovering, or replacing the current flight) → FLYING."""
        if self.state not in (State.ARMED, State.FLYING):
            return self._illegal("start_flight", "ARMED, FLYING")
        ok, why = self.vehicle.start_flight(flight)
        if not ok:
            return False, f"flight refused: {why}"
        return self._go(State.FLYING, f"flight {flight.name} started")

    def land(self) -> tuple[bool, str]:
        """FLYING → LANDING; the vehicle descends and disarms itself on touchdown."""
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
        self.cause_t = co[1] if co is not None else float(self.vehicle.telemetry().get("t", 0.0))
        return self._go(State.CUTOFF, "cut-off: kill")

    def cutoff(self, cause: str, t: float) -> tuple[bool, str]:
        """A cut-off the vehicle tripped by itself: ARMED/FLYING/LANDING → CUTOFF."""
        if self.state not in ACTIVE_STATES:
            return self._illegal("cutoff", "ARMED, FLYING, LANDING")
        self.cause, self.cause_t = cause, t
        return self._go(State.CUTOFF, f"cut-off: {cause}")

    def reset(self) -> tuple[bool, str]:
        """CUTOFF → STANDBY; refused (state unchanged) while the vehicle says the cause holds."""
        if self.state != State.CUTOFF:
            return self._illegal("reset", "CUTOFF")
        ok, why = self.vehicle.reset_cutoff()
        if not ok:
            return False, f"reset refused: {why}"
        self.cause = self.cause_t = None
        amp = "amplifier" in why  # a latched amplifier fault was reset with it: say so
        return self._go(State.STANDBY, f"cut-off reset ({why})" if amp else "cut-off reset")

    def poll(self) -> list[tuple[bool, str]]:
        """Fold in what the vehicle did on its own; returns the transitions made.

        Called by the endpoint at its loop rate (tens of Hz): a latched vehicle cut-off
        moves an active state to CUTOFF; touchdown ends LANDING.
        """
        done: list[tuple[bool, str]] = []
        if self.state in ACTIVE_STATES:
            co = self.vehicle.cutoff()
            if co is not None:
                done.append(self.cutoff(co[0], co[1]))
                return done
        if self.state == State.LANDING:
            tm = self.vehicle.telemetry()
            if tm.get("landed") and not tm.get("armed", False):
                done.append(self.landed())
        return done

    def mavlink(self, cause_codes: dict[str, int] | None = None) -> tuple[int, int, int]:
        """HEARTBEAT ``(base_mode, custom_mode, system_status)`` for the current state."""
        code = 0
        if self.state == State.CUTOFF and self.cause is not None:
            code = _cause_code(self.cause) if cause_codes is None else cause_codes.get(
                self.cause, 0)
        return mavlink_mode(self.state, code)


def _cause_code(name: str) -> int:
    from hil.runtime.safety import CAUSE_NAMES

    try:
        return CAUSE_NAMES.index(name)
    except ValueError:
        return 0xFF  # a cause the safety table does not know

"""Lifecycle state machine: every (state, event) pair, legal and illegal, and the MAVLink map."""

from __future__ import annotations

import itertools
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from hil.daemon import params as P
from hil.daemon.state import ACTIVE_STATES, Lifecycle, State, mavlink_mode
from hil.daemon.vehicle import SimulatedVehicle, Vehicle
from hil.runtime.safety import CAUSE_NAMES


class FakeVehicle:
    """Accepts everything unless told otherwise; records calls."""

    def __init__(self) -> None:
        self.fresh = True
        self.refuse: set[str] = set()
        self.cut: tuple[str, float] | None = None
        self.cause_persists = False
        self.calls: list[str] = []
        self.tm: dict[str, Any] = {"t": 1.5, "landed": False, "armed": True}

    def pose_fresh(self) -> bool:
        return self.fresh

    def telemetry(self) -> dict[str, Any]:
        return dict(self.tm)

    def _do(self, what: str) -> tuple[bool, str]:
        self.calls.append(what)
        return (False, f"{what} says no") if what in self.refuse else (True, what)

    def arm(self) -> tuple[bool, str]:
        return self._do("arm")

    def disarm(self) -> tuple[bool, str]:
        return self._do("disarm")

    def kill(self) -> tuple[bool, str]:
        self.cut = self.cut or ("kill", 2.0)
        return self._do("kill")

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        return self._do("takeoff")

    def land(self) -> tuple[bool, str]:
        return self._do("land")

    def start_flight(self, flight: Any) -> tuple[bool, str]:
        return self._do("start_flight")

    def hold(self) -> tuple[bool, str]:
        return self._do("hold")

    def cutoff(self) -> tuple[str, float] | None:
        return self.cut

    def reset_cutoff(self) -> tuple[bool, str]:
        self.calls.append("reset_cutoff")
        if self.cause_persists:
            return False, "stale-pose still true"
        self.cut = None
        return True, "cleared"

    def param_table(self) -> tuple[P.ParamSpec, ...]:
        return P.PARAMS

    def get_param(self, name: str) -> float | None:
        return None

    def set_param(self, name: str, value: float) -> tuple[bool, str]:
        return False, "no"


FLIGHT = SimpleNamespace(name="f")
EVENTS: dict[str, Any] = {
    "boot": lambda lc: lc.boot(),
    "arm": lambda lc: lc.arm(),
    "disarm": lambda lc: lc.disarm(),
    "takeoff": lambda lc: lc.takeoff(0.1),
    "start_flight": lambda lc: lc.start_flight(FLIGHT),
    "land": lambda lc: lc.land(),
    "hold": lambda lc: lc.hold(),
    "landed": lambda lc: lc.landed(),
    "kill": lambda lc: lc.kill(),
    "cutoff": lambda lc: lc.cutoff("geofence", 3.0),
    "reset": lambda lc: lc.reset(),
}
# (state, event) -> state after; pairs not listed are illegal (refused, unchanged).
LEGAL: dict[tuple[State, str], State] = {
    (State.INIT, "boot"): State.STANDBY,
    (State.STANDBY, "arm"): State.ARMED,
    (State.ARMED, "disarm"): State.STANDBY,
    (State.STANDBY, "disarm"): State.STANDBY,  # already disarmed: accepted, as PX4
    (State.ARMED, "takeoff"): State.FLYING,
    (State.ARMED, "start_flight"): State.FLYING,
    (State.FLYING, "start_flight"): State.FLYING,
    (State.FLYING, "land"): State.LANDING,
    (State.LANDING, "land"): State.LANDING,  # asked twice: still landing
    (State.FLYING, "hold"): State.FLYING,
    (State.LANDING, "hold"): State.FLYING,  # the descent aborted: hovering
    (State.LANDING, "landed"): State.STANDBY,
    (State.STANDBY, "kill"): State.CUTOFF,
    (State.ARMED, "kill"): State.CUTOFF,
    (State.FLYING, "kill"): State.CUTOFF,
    (State.LANDING, "kill"): State.CUTOFF,
    (State.CUTOFF, "kill"): State.CUTOFF,  # idempotent, keeps the first cause
    (State.ARMED, "cutoff"): State.CUTOFF,
    (State.FLYING, "cutoff"): State.CUTOFF,
    (State.LANDING, "cutoff"): State.CUTOFF,
    (State.CUTOFF, "reset"): State.STANDBY,
}


def _in_state(state: State) -> tuple[Lifecycle, FakeVehicle]:
    v = FakeVehicle()
    lc = Lifecycle(v)
    lc.state = state
    if state == State.CUTOFF:
        lc.cause, lc.cause_t = "tilt", 1.0
        v.cut = ("tilt", 1.0)
    return lc, v


@pytest.mark.parametrize(("state", "event"), list(itertools.product(State, EVENTS)))
def test_every_transition(state: State, event: str) -> None:
    lc, v = _in_state(state)
    ok, reason = EVENTS[event](lc)
    assert isinstance(reason, str) and reason
    if (state, event) in LEGAL:
        assert ok, reason
        assert lc.state == LEGAL[(state, event)]
    else:
        assert not ok
        assert lc.state == state, "a refused event must not change the state"
        assert "refused" in reason
        assert not {"arm", "disarm", "takeoff", "land", "start_flight", "hold"} & set(v.calls)


def test_legal_table_covers_a_full_cycle() -> None:
    v = FakeVehicle()
    lc = Lifecycle(v)
    seq = [("boot", State.STANDBY), ("arm", State.ARMED), ("takeoff", State.FLYING),
           ("start_flight", State.FLYING), ("land", State.LANDING), ("landed", State.STANDBY),
           ("arm", State.ARMED), ("kill", State.CUTOFF), ("reset", State.STANDBY)]
    for ev, want in seq:
        ok, why = EVENTS[ev](lc)
        assert ok, (ev, why)
        assert lc.state == want
    assert [h[1] for h in lc.history] == [w for _, w in seq]


@pytest.mark.parametrize("event", ["arm", "disarm", "takeoff", "start_flight", "land"])
def test_vehicle_refusal_leaves_state(event: str) -> None:
    start = {"arm": State.STANDBY, "disarm": State.ARMED, "takeoff": State.ARMED,
             "start_flight": State.ARMED, "land": State.FLYING}[event]
    lc, v = _in_state(start)
    v.refuse.add(event)
    ok, why = EVENTS[event](lc)
    assert not ok and f"{event} says no" in why
    assert lc.state == start


def test_arm_refused_on_stale_pose_without_asking_vehicle_to_arm() -> None:
    lc, v = _in_state(State.STANDBY)
    v.fresh = False
    ok, why = lc.arm()
    assert not ok and "pose stale" in why
    assert lc.state == State.STANDBY and "arm" not in v.calls


def test_arm_in_cutoff_says_reset_first() -> None:
    lc, _ = _in_state(State.CUTOFF)
    ok, why = lc.arm()
    assert not ok and "reset first" in why and "tilt" in why


def test_reset_refused_while_cause_persists() -> None:
    lc, v = _in_state(State.CUTOFF)
    v.cause_persists = True
    ok, why = lc.reset()
    assert not ok and "still true" in why
    assert lc.state == State.CUTOFF and lc.cause == "tilt"
    v.cause_persists = False
    assert lc.reset()[0] and lc.state == State.STANDBY and lc.cause is None


def test_disarm_just_after_touchdown_folds_the_touchdown_in() -> None:
    """A ground station disarms the moment it sees the robot down, which can be before
    the endpoint's poll saw the touchdown: still LANDING, the disarm is accepted."""
    lc, v = _in_state(State.LANDING)
    v.tm.update(landed=True, armed=True)  # down, but the outputs not yet made safe
    assert not lc.disarm()[0] and lc.state == State.LANDING
    v.tm.update(landed=True, armed=False)
    assert lc.disarm() == (True, "landed; disarmed")
    assert lc.state == State.STANDBY and "disarm" not in v.calls
    assert lc.poll() == []  # nothing left for the poll to fold in


def test_kill_records_cause_and_keeps_first() -> None:
    lc, v = _in_state(State.FLYING)
    assert lc.kill() == (True, "cut-off: kill")
    assert lc.cause == "kill" and lc.cause_t == 2.0
    assert "kill" in v.calls
    ok, why = lc.kill()
    assert ok and "already" in why and lc.cause == "kill"


def test_poll_folds_in_vehicle_cutoff_and_touchdown() -> None:
    for s in ACTIVE_STATES:
        lc, v = _in_state(s)
        v.cut = ("stale-pose", 4.0)
        assert lc.poll() == [(True, "cut-off: stale-pose")]
        assert lc.state == State.CUTOFF and lc.cause == "stale-pose" and lc.cause_t == 4.0
    lc, v = _in_state(State.STANDBY)
    v.cut = ("stale-pose", 4.0)
    assert lc.poll() == [] and lc.state == State.STANDBY  # outputs already safe
    lc, v = _in_state(State.LANDING)
    assert lc.poll() == []
    v.tm.update(landed=True, armed=False)
    assert lc.poll() == [(True, "landed")] and lc.state == State.STANDBY


def test_mavlink_mapping() -> None:
    armed = mav.MAV_MODE_FLAG_SAFETY_ARMED
    want = {
        State.INIT: (mav.MAV_STATE_BOOT, False),
        State.STANDBY: (mav.MAV_STATE_STANDBY, False),
        State.ARMED: (mav.MAV_STATE_ACTIVE, True),
        State.FLYING: (mav.MAV_STATE_ACTIVE, True),
        State.LANDING: (mav.MAV_STATE_ACTIVE, True),
        State.CUTOFF: (mav.MAV_STATE_EMERGENCY, False),
    }
    for s, (status, is_armed) in want.items():
        base, custom, st = mavlink_mode(s, 9)
        assert st == status
        assert bool(base & armed) == is_armed
        assert base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert custom & 0xFF == int(s)
        assert (custom >> 8) & 0xFF == (9 if s == State.CUTOFF else 0)
    lc, _ = _in_state(State.CUTOFF)
    assert lc.mavlink()[1] == int(State.CUTOFF) | (CAUSE_NAMES.index("tilt") << 8)


def _px4(custom: int) -> tuple[int, int]:
    """PX4's (main, sub) from custom_mode, decoded as MAVSDK and pymavlink do."""
    return (custom >> 16) & 0xFF, (custom >> 24) & 0xFF


def test_flight_modes_follow_the_events_in_px4_convention() -> None:
    """AUTO.READY on the ground, AUTO.TAKEOFF climbing, AUTO.LOITER once the take-off's
    reference has ended or on hold, AUTO.MISSION, AUTO.LAND; no mode in CUTOFF."""
    from pymavlink import mavutil

    lc, v = _in_state(State.INIT)
    want = [("boot", (4, 1)), ("arm", (4, 1)), ("takeoff", (4, 2))]
    for ev, mode in want:
        assert EVENTS[ev](lc)[0]
        assert _px4(lc.mavlink()[1]) == mode, ev
    assert lc.poll() == [] and _px4(lc.mavlink()[1]) == (4, 2)  # still climbing
    v.tm["flight_done"] = True
    assert lc.poll() == [(True, "take-off complete: holding")]
    assert _px4(lc.mavlink()[1]) == (4, 3)
    v.tm["flight_done"] = False
    assert lc.start_flight(FLIGHT)[0] and _px4(lc.mavlink()[1]) == (4, 4)
    assert lc.hold() == (True, "holding") and _px4(lc.mavlink()[1]) == (4, 3)
    assert lc.land()[0] and _px4(lc.mavlink()[1]) == (4, 6)
    hb = SimpleNamespace(autopilot=mav.MAV_AUTOPILOT_PX4, base_mode=lc.mavlink()[0],
                         custom_mode=lc.mavlink()[1], get_type=lambda: "HEARTBEAT")
    assert mavutil.mode_string_v10(hb) == "LAND"  # what MAVProxy would print for PX4
    assert lc.kill()[0] and _px4(lc.mavlink()[1]) == (0, 0)


def test_arm_refused_when_tilted_or_unsettled_with_the_reason() -> None:
    lc, v = _in_state(State.STANDBY)
    v.tm.update(euler=[0.3, 0.0, 0.0], pose_fresh_s=5.0)  # 17.2 deg of roll
    ok, why = lc.arm()
    assert not ok and "tilted 17.2 deg > 10 deg" in why and "arm" not in v.calls
    v.tm.update(euler=[0.1, 0.1, 2.0])  # 8.1 deg: inside the limit whatever the yaw
    v.tm.update(pose_fresh_s=0.05)
    ok, why = lc.arm()
    assert not ok and "estimator settling" in why
    v.tm.update(pose_fresh_s=1.0, rates=[3.0, 0.0, 0.0])
    ok, why = lc.arm()
    assert not ok and "not at rest" in why
    v.tm.update(rates=[0.0, 0.0, 0.0])
    assert lc.arm() == (True, "armed")
    lc2 = Lifecycle(v, prearm_tilt_deg=5.0)
    lc2.state = State.STANDBY
    assert "tilted 8.1 deg > 5 deg" in lc2.arm()[1]


# ---------------------------------------------------------------- SimulatedVehicle


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_simulated_vehicle_is_a_vehicle_and_tracks() -> None:
    clk = Clock()
    v = SimulatedVehicle(clock=clk, speed_m_s=0.5, tick_s=0.001)
    assert isinstance(v, Vehicle)
    assert v.arm()[0]
    assert v.takeoff(0.1)[0]
    clk.t += 0.1
    tm = v.telemetry()
    assert tm["pos"][2] == pytest.approx(0.05, abs=2e-3)  # rate-limited: 0.5 m/s
    clk.t += 0.2
    assert np.allclose(v.telemetry()["pos"], [0, 0, 0.1])


def test_simulated_vehicle_param_applied_at_tick_boundary() -> None:
    clk = Clock()
    v = SimulatedVehicle(clock=clk, tick_s=0.001)
    assert v.set_param("SL_LAMBDA1", 30.0)[0]
    assert v.get_param("SL_LAMBDA1") == 30.0
    assert v.active_params["SL_LAMBDA1"] == 27.0  # not yet: no tick has run
    clk.t += 0.0015
    v.telemetry()
    assert v.active_params["SL_LAMBDA1"] == 30.0
    ok, why = v.set_param("SL_LAMBDA1", 5000.0)
    assert not ok and "outside" in why and v.get_param("SL_LAMBDA1") == 30.0
    ok, why = v.set_param("SL_LAMBDA3", 1e6)  # 30 * 243 < 1e6: not Hurwitz
    assert not ok and "Hurwitz" in why


def test_simulated_vehicle_stale_pose_cutoff_and_reset() -> None:
    clk = Clock()
    v = SimulatedVehicle(clock=clk, tick_s=0.001)
    lc = Lifecycle(v)
    lc.boot()
    assert lc.arm()[0] and lc.takeoff(0.1)[0]
    clk.t += 0.2
    v.set_pose_fresh(False)
    clk.t += 0.01
    lc.poll()
    assert lc.state == State.CUTOFF and lc.cause == "stale-pose"
    assert v.telemetry()["pos"][2] == 0.0 and not v.telemetry()["armed"]
    ok, why = lc.reset()
    assert not ok and lc.state == State.CUTOFF
    v.set_pose_fresh(True)
    assert lc.reset()[0] and lc.state == State.STANDBY

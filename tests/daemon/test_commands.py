"""RigCommands' own checks (issue #26, deliver 2): what every front end gets, before the
lifecycle or the vehicle sees anything."""

from __future__ import annotations

import math

from hil.daemon import params as P
from hil.daemon.commands import RigCommands
from hil.daemon.params import initial_values


class _Vehicle:
    """The parameter side of a Vehicle: the table's own rules (params.check_value)."""

    def __init__(self) -> None:
        self.values = initial_values(None)
        self.sets: list[tuple[str, float]] = []

    def param_table(self):
        return P.PARAMS

    def get_param(self, name):
        return self.values.get(name)

    def set_param(self, name, value):
        ok, why = P.check_value(name, value, self.values)
        if ok:
            self.values[name] = value
            self.sets.append((name, value))
        return ok, why


class _Lifecycle:
    def __init__(self) -> None:
        self.vehicle = _Vehicle()
        self.calls: list[tuple[str, tuple]] = []

    def __getattr__(self, name):
        def act(*args):
            self.calls.append((name, args))
            return True, name
        return act


def test_values_that_are_not_finite_numbers_never_reach_the_vehicle():
    lc = _Lifecycle()
    cmds = RigCommands(lc)
    told: list[str] = []
    cmds.param_listeners.append(told.append)
    for bad in (math.nan, math.inf, "1.0", None, True, [1.0]):
        ok, why = cmds.set_param("SL_LAMBDA1", bad)
        assert not ok and "SL_LAMBDA1" in why and "\n" not in why, (bad, why)
    assert cmds.set_param("NOPE", 1.0) == (False, "unknown parameter NOPE")
    assert lc.vehicle.sets == [] and told == []
    v = lc.vehicle.values["SL_LAMBDA1"] * 1.05
    assert cmds.set_param(b"SL_LAMBDA1\x00\x00", v)[0]  # MAVLink's NUL-padded id
    assert lc.vehicle.sets == [("SL_LAMBDA1", v)] and told == ["SL_LAMBDA1"]


def test_commands_check_their_arguments_and_name_what_is_wrong():
    lc = _Lifecycle()
    cmds = RigCommands(lc)
    for alt in (0.0, -0.1, math.nan, math.inf):
        ok, why = cmds.takeoff(alt)
        assert not ok and "altitude" in why
    assert lc.calls == []
    assert cmds.run("takeoff", altitude_m=0.05) == (True, "takeoff")
    assert lc.calls == [("takeoff", (0.05,))]
    assert cmds.run("takeoff")[0] is False and cmds.run("arm", force=1)[0] is False
    assert cmds.run("selfdestruct")[0] is False
    for name in ("arm", "disarm", "land", "kill", "reset"):
        assert cmds.run(name) == (True, name)

"""The daemon's commands and parameters, whichever protocol asked: one place that checks
a command's arguments and a parameter's value and hands them to the lifecycle and the
vehicle, so the MAVLink endpoint and the scope are thin adapters and neither re-does
the other's checks (a third front end would be one more adapter).

Every method runs on the MAVLink endpoint's thread, which owns the lifecycle: the
endpoint calls them from its dispatch, another front end through ``endpoint.call``.
Each returns ``(ok, why)``; ``why`` is one line, what the operator is told.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable

from hil.daemon import params as P
from hil.daemon.state import Lifecycle


class RigCommands:
    """Arm, take off, land, kill, disarm/reset, and the parameter table."""

    COMMANDS = ("arm", "disarm", "takeoff", "land", "kill", "reset")

    def __init__(self, lifecycle: Lifecycle) -> None:
        self.lifecycle = lifecycle
        self.vehicle = lifecycle.vehicle
        # told the name of every parameter a set changed (the endpoint's PARAM_VALUE
        # broadcast, the scope's parameter update), whoever set it
        self.param_listeners: list[Callable[[str], None]] = []

    # ------------------------------------------------------------------ commands
    def arm(self) -> tuple[bool, str]:
        return self.lifecycle.arm()

    def disarm(self) -> tuple[bool, str]:
        return self.lifecycle.disarm()

    def reset(self) -> tuple[bool, str]:
        """Clear a latched cut-off (refused while its cause is still true)."""
        return self.lifecycle.reset()

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        a = float(altitude_m)
        if not (math.isfinite(a) and a > 0):
            return False, f"takeoff: altitude must be a finite number of metres > 0, got {a:g}"
        return self.lifecycle.takeoff(a)

    def land(self) -> tuple[bool, str]:
        return self.lifecycle.land()

    def kill(self) -> tuple[bool, str]:
        return self.lifecycle.kill()

    def run(self, name: str, **args: float) -> tuple[bool, str]:
        """A command by name (``takeoff`` takes ``altitude_m``): the scope's services."""
        if name not in self.COMMANDS:
            return False, f"unknown command {name!r:.40}; use {', '.join(self.COMMANDS)}"
        fn = getattr(self, name)
        try:
            inspect.signature(fn).bind(**args)
        except TypeError:
            want = "altitude_m" if name == "takeoff" else "no arguments"
            return False, f"{name}: takes {want}, got {', '.join(args) or 'none'}"
        return fn(**args)

    # ------------------------------------------------------------------ parameters
    def param_names(self) -> list[str]:
        return [s.name for s in self.vehicle.param_table()]

    def get_param(self, name: str) -> float | None:
        return self.vehicle.get_param(name)

    def set_param(self, name: str | bytes, value: float) -> tuple[bool, str]:
        """Through the parameter table's rules and the config's (the vehicle's path, at a
        tick boundary); on success every listener is told."""
        n = P.normalize_name(name)
        if n not in P.BY_NAME:
            return False, f"unknown parameter {n:.40}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False, f"{n}: value must be a number, got {value!r:.40}"
        v = float(value)
        ok, why = self.vehicle.set_param(n, v)
        if ok:
            for tell in self.param_listeners:
                tell(n)
        return ok, why

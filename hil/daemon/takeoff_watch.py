"""Does a take-off climb? The daemon's judge of one take-off, from the estimate alone.

Why: a take-off that never leaves the pad, or stalls below its height, used to be
silent: the ground station had "taking off" and then nothing. A take-off has a plan
(the bias settles for ``before_s``, then the reference climbs for ``climb_s``), so
the daemon knows when the robot should be off the pad and when it should be at its
height; past either time plus a margin it says so, once, with the figures it has
(the rig adds them: world lag, the loop's holds, drive saturation, estimates).

States: ``climbing`` -> ``reached`` (within ``tol_m`` of the height) or ``failed``
(``not off the pad`` by ``before_s + margin_s``; ``not at the height`` by
``before_s + climb_s + margin_s``); ``ended`` when the take-off stops being the
flight (a landing, a hold, a mission, a cut-off) before either. Each take-off is
judged once; the verdict stays.
"""

from __future__ import annotations

from dataclasses import dataclass

LIFTOFF_M = 0.005  # off the pad: the estimate this far above where it started
REACHED_M = 0.01  # at the height: within this of it (the acceptance's 1 cm)
MARGIN_S = 1.0  # on top of the plan before a take-off is called failed


@dataclass
class TakeoffWatch:
    """One take-off's judge; ``update`` it with the loop's tick and the estimated height."""

    altitude_m: float
    z0_m: float  # the estimate when the take-off was commanded
    k0: int  # the loop's tick then
    dt: float
    before_s: float  # the bias settling before the climb
    climb_s: float  # the climb itself
    margin_s: float = MARGIN_S
    state: str = "climbing"
    lifted_s: float | None = None  # when the estimate left the pad, from the command
    reached_s: float | None = None
    why: str | None = None  # the failure, once failed

    @property
    def liftoff_by_s(self) -> float:
        return self.before_s + self.margin_s

    @property
    def reach_by_s(self) -> float:
        return self.before_s + self.climb_s + self.margin_s

    def update(self, k: int, z_m: float) -> str | None:
        """Judge the estimate ``z_m`` at tick ``k``; returns the new state when it
        changed to ``reached`` or ``failed`` (else None)."""
        if self.state != "climbing":
            return None
        t = (k - self.k0) * self.dt
        if self.lifted_s is None and z_m > self.z0_m + LIFTOFF_M:
            self.lifted_s = t
        if abs(z_m - self.altitude_m) < REACHED_M:
            self.state, self.reached_s = "reached", t
            return self.state
        if self.lifted_s is None and t > self.liftoff_by_s:
            self.why = (f"not off the pad {t:.2f} s after the command (planned lift-off "
                        f"by {self.before_s:.1f} s; z {z_m * 1e3:.1f} mm)")
        elif t > self.reach_by_s:
            self.why = (f"not within {REACHED_M * 100:.0f} cm of {self.altitude_m:.3f} m "
                        f"{t:.2f} s after the command (planned by "
                        f"{self.before_s + self.climb_s:.1f} s; z {z_m:.3f} m)")
        if self.why is not None:
            self.state = "failed"
            return self.state
        return None

    def end(self) -> None:
        """The take-off stopped being the flight before a verdict (no verdict given)."""
        if self.state == "climbing":
            self.state = "ended"

    def as_dict(self) -> dict[str, object]:
        return {"altitude_m": self.altitude_m, "state": self.state, "lifted_s": self.lifted_s,
                "reached_s": self.reached_s, "why": self.why,
                "liftoff_by_s": self.liftoff_by_s, "reach_by_s": self.reach_by_s}

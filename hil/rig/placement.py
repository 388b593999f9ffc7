"""Where the paced loops run: the runtime's loop thread on a CPU of its own, the world
(and every other thread of ours) on the rest.

Why: the runtime and the simulated world each pace a 10 kHz loop. Left to the
scheduler on a 2-CPU machine they migrate onto the same CPU and delay each other by
whole ticks. With ``executive.placement = "auto"`` and at least two CPUs allowed, the
runtime gets the highest-numbered CPU and the world process, the CAN board's threads
and the host side get the others; ``executive.cpus`` names the runtime's CPUs
explicitly. On one CPU nothing is pinned (the pre-flight check then decides whether
the period can be held at all).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from hil.core.config import Section


@dataclass(frozen=True)
class Placement:
    runtime: list[int] | None  # CPUs of the runtime's loop thread (None = unpinned)
    world: list[int] | None  # CPUs of the world process and the board threads

    def as_dict(self) -> dict[str, list[int] | None]:
        return {"runtime": self.runtime, "world": self.world}


def allowed_cpus() -> list[int]:
    """The CPUs this process may run on."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return list(range(os.cpu_count() or 1))


def plan(executive: Section, cpus_allowed: list[int] | None = None) -> Placement:
    """The placement for ``[executive]`` on a machine allowing ``cpus_allowed``."""
    allowed = sorted(cpus_allowed if cpus_allowed is not None else allowed_cpus())
    e = executive
    explicit = [int(c) for c in e["cpus"]]
    if explicit:
        bad = [c for c in explicit if c not in allowed]
        if bad:
            raise ValueError(f"executive.cpus {bad} not among the CPUs allowed here {allowed}")
        rest = [c for c in allowed if c not in explicit]
        return Placement(explicit, rest or None)
    if e["placement"] == "auto" and len(allowed) >= 2:
        return Placement([allowed[-1]], allowed[:-1])
    return Placement(None, None)

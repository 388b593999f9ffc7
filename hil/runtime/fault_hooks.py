"""What an injected fault does to the runtime's own process: a stall holds its loop,
SIGTERM/SIGINT reach its kill word, SIGKILL ends it (then only the amplifier's
watchdog acts). The rig applies these (``hil.rig.lockstep_stages``, ``hil.rig.rig_loop``,
``hil.rig.lockstep``); the schedule is ``hil.core.faultspec``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.core.faultspec import F_SIGINT, F_SIGKILL, F_SIGTERM, F_STALL, FS_DUR, FS_ONSET
from hil.core.overload import overload_update
from hil.runtime.safety import KILL_SIGINT, KILL_SIGTERM


def signal_onsets(sched: np.ndarray) -> list[tuple[int, int]]:
    """(onset tick, KILL_* code) of the sigint/sigterm faults, by onset.

    Lockstep runs one compiled call per chunk; the driver splits the run at each
    onset, sends the real signal to its own process (``os.kill``) so the installed
    handler runs, and continues: the next tick's ``supervise_inputs`` sees the word.
    """
    out = []
    for kind, code in ((F_SIGINT, KILL_SIGINT), (F_SIGTERM, KILL_SIGTERM)):
        if sched[FS_ONSET + kind] >= 0:
            out.append((int(sched[FS_ONSET + kind]), code))
    return sorted(out)


@njit(cache=True)
def runtime_alive(sched: np.ndarray, k: int) -> bool:
    """False from the ``sigkill`` onset: the runtime process is gone, no tick runs."""
    on = sched[FS_ONSET + F_SIGKILL]
    return on < 0 or k < on


@njit(cache=True)
def stall_at(sched: np.ndarray, k: int) -> int:
    """Ticks the runtime is held for when a stall starts at tick ``k`` (else 0)."""
    if sched[FS_ONSET + F_STALL] == k:
        return int(sched[FS_DUR + F_STALL])
    return 0


@njit(cache=True)
def stall_overload(ov: np.ndarray, k: int, stall: int, period_ns: int) -> int:
    """Account a tick ``k`` that ended ``stall`` periods late; overload_update's action.

    Lockstep has no clock, so the executive's policy is fed the timestamps a real
    stall would produce: scheduled = start = k * period, end = (k + stall) * period + 1.
    """
    sched_ns = k * period_ns
    return overload_update(ov, sched_ns, sched_ns, sched_ns + stall * period_ns + 1, period_ns)


@njit(cache=True)
def overload_on_time(ov: np.ndarray, k: int, period_ns: int) -> int:
    """Account a lockstep tick that was on time (keeps the executive's window honest)."""
    sched_ns = k * period_ns
    return overload_update(ov, sched_ns, sched_ns, sched_ns, period_ns)

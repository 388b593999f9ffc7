"""Process/thread set-up for the real-time loop: affinity, SCHED_FIFO, mlockall, GC.

Why: each of these removes a source of wake-up jitter (migration between CPUs,
preemption by ordinary tasks, page faults, GC pauses), but each can also fail
(no privilege, no such CPU, RLIMIT_MEMLOCK) and none may crash the daemon. So
``RealtimeSetup.apply()`` tries every requested item, reports per item what was
applied or why not, and ``restore()`` undoes exactly what was applied.

Scope: ``sched_setaffinity(0, ...)`` and ``sched_setscheduler(0, ...)`` act on the
*calling thread* on Linux. Call ``apply()`` from the thread that will run the loop
(threads it creates afterwards inherit the settings). ``mlockall`` and the GC are
process-wide.

Timer slack: a SCHED_OTHER thread's timer wake-ups may be deferred by its timer
slack (50 µs by default) so the kernel can batch them; that alone makes every sleep
wake ~50 µs late, half a tick. ``timer_slack_ns=1`` (``prctl(PR_SET_TIMERSLACK)``,
per thread) removes it; SCHED_FIFO threads have no slack anyway.

The ``SCHED_FIFO`` trap: with ``sched_rt_runtime_us < sched_rt_period_us`` (default
950000 / 1000000) real-time tasks may use at most that share of a CPU per period; a
thread that spins 100 % of the time is then stopped for ~50 ms each second. The
report carries a warning when spin (or a hybrid margin that spins most of the
tick) is combined with FIFO under throttling.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from pathlib import Path
from typing import Any

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
RT_RUNTIME_PATH = Path("/proc/sys/kernel/sched_rt_runtime_us")
RT_PERIOD_PATH = Path("/proc/sys/kernel/sched_rt_period_us")


def read_rt_throttling(
    runtime_path: Path = RT_RUNTIME_PATH, period_path: Path = RT_PERIOD_PATH
) -> dict[str, Any]:
    """RT throttling settings: runtime/period in µs and whether throttling is active."""
    out: dict[str, Any] = {"runtime_us": None, "period_us": None, "throttled": None}
    try:
        runtime = int(runtime_path.read_text().strip())
        period = int(period_path.read_text().strip())
    except (OSError, ValueError) as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
        return out
    out["runtime_us"] = runtime
    out["period_us"] = period
    # -1 disables throttling; runtime >= period means no CPU time is withheld
    out["throttled"] = runtime >= 0 and runtime < period
    if out["throttled"]:
        out["rt_share"] = runtime / period
    return out


def throttle_warning(
    throttling: dict[str, Any],
    fifo: bool,
    strategy: str,
    margin_ns: int = 0,
    period_ns: int = 100_000,
) -> str | None:
    """Warning text when the pacing would spin into the RT throttle, else None."""
    if not fifo or not throttling.get("throttled"):
        return None
    share = float(throttling.get("rt_share", 1.0))
    if strategy == "spin":
        spin_share = 1.0
    elif strategy == "hybrid" and period_ns > 0:
        spin_share = min(1.0, margin_ns / period_ns)
    else:
        return None
    if spin_share < share * 0.5:
        return None
    stall_ms = (throttling["period_us"] - throttling["runtime_us"]) / 1000.0
    return (
        f"{strategy} pacing under SCHED_FIFO with RT throttling "
        f"(sched_rt_runtime_us={throttling['runtime_us']} of {throttling['period_us']}): "
        f"the loop spins ~{spin_share:.0%} of the time and can be stopped for up to "
        f"~{stall_ms:.0f} ms per period; use hybrid with a small margin, or set "
        f"sched_rt_runtime_us=-1 only on an isolated CPU"
    )


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def get_timer_slack_ns() -> int:
    """The calling thread's timer slack in ns."""
    rc = _libc().prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if rc < 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return int(rc)


def _set_timer_slack(ns: int) -> None:
    if ns < 1:
        raise ValueError("timer slack must be >= 1 ns (0 means 'reset to the default')")
    libc = _libc()
    ulong = ctypes.c_ulong
    if libc.prctl(PR_SET_TIMERSLACK, ulong(ns), ulong(0), ulong(0), ulong(0)) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


class RealtimeSetup:
    """Apply the loop's OS-level real-time settings, report them, and undo them.

    Every argument left at None/False means "leave as is". Use as a context
    manager, or call ``apply()`` and later ``restore()`` (idempotent).
    """

    def __init__(
        self,
        cpus: list[int] | None = None,
        fifo_priority: int | None = None,
        lock_memory: bool = False,
        freeze_gc: bool = False,
        timer_slack_ns: int | None = None,
        strategy: str = "hybrid",
        margin_ns: int = 0,
        period_ns: int = 100_000,
    ) -> None:
        self.cpus = cpus
        self.fifo_priority = fifo_priority
        self.lock_memory = lock_memory
        self.freeze_gc = freeze_gc
        self.timer_slack_ns = timer_slack_ns
        self.strategy = strategy
        self.margin_ns = margin_ns
        self.period_ns = period_ns
        self._undo: list[tuple[str, Any]] = []
        self.report: dict[str, Any] = {}

    def apply(self) -> dict[str, Any]:
        """Try each requested setting; return ``{item: {applied, error, ...}}`` + warnings."""
        rep: dict[str, Any] = {"warnings": []}
        if self.cpus is not None:
            rep["affinity"] = self._apply_affinity(list(self.cpus))
        if self.fifo_priority is not None:
            rep["fifo"] = self._apply_fifo(int(self.fifo_priority))
        if self.lock_memory:
            rep["mlockall"] = self._apply_mlockall()
        if self.freeze_gc:
            rep["gc"] = self._apply_gc()
        if self.timer_slack_ns is not None:
            rep["timer_slack"] = self._apply_timer_slack(int(self.timer_slack_ns))
        rep["rt_throttling"] = read_rt_throttling()
        fifo_on = bool(rep.get("fifo", {}).get("applied"))
        warn = throttle_warning(
            rep["rt_throttling"], fifo_on, self.strategy, self.margin_ns, self.period_ns
        )
        if warn:
            rep["warnings"].append(warn)
        for key in ("affinity", "fifo", "mlockall", "gc", "timer_slack"):
            item = rep.get(key)
            if item and not item["applied"]:
                rep["warnings"].append(f"{key} not applied: {item['error']}")
        self.report = rep
        return rep

    def restore(self) -> dict[str, Any]:
        """Undo what ``apply`` applied, newest first; returns ``{item: ok or error}``."""
        out: dict[str, Any] = {}
        while self._undo:
            key, prev = self._undo.pop()
            try:
                if key == "affinity":
                    os.sched_setaffinity(0, prev)
                elif key == "fifo":
                    policy, prio = prev
                    os.sched_setscheduler(0, policy, os.sched_param(prio))
                elif key == "mlockall":
                    if _libc().munlockall() != 0:
                        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
                elif key == "timer_slack":
                    _set_timer_slack(prev)
                elif key == "gc":
                    gc.unfreeze()
                    if prev:
                        gc.enable()
                out[key] = "restored"
            except (OSError, ValueError) as exc:
                out[key] = f"restore failed: {exc}"
        return out

    def __enter__(self) -> dict[str, Any]:
        return self.apply()

    def __exit__(self, *exc: object) -> None:
        self.restore()

    # -- one item each ---------------------------------------------------------------

    def _apply_affinity(self, cpus: list[int]) -> dict[str, Any]:
        item: dict[str, Any] = {"requested": cpus, "applied": False, "error": None}
        try:
            prev = os.sched_getaffinity(0)
            item["previous"] = sorted(prev)
            os.sched_setaffinity(0, cpus)
            self._undo.append(("affinity", prev))
            item["applied"] = True
            item["now"] = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError, OverflowError, TypeError) as exc:
            item["error"] = f"{type(exc).__name__}: {exc}"
        return item

    def _apply_fifo(self, priority: int) -> dict[str, Any]:
        item: dict[str, Any] = {"requested": priority, "applied": False, "error": None}
        try:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= priority <= hi:
                raise ValueError(f"SCHED_FIFO priority must be in [{lo}, {hi}]")
            prev = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            self._undo.append(("fifo", prev))
            item["applied"] = True
        except (OSError, ValueError, OverflowError) as exc:
            item["error"] = f"{type(exc).__name__}: {exc}"
        return item

    def _apply_mlockall(self) -> dict[str, Any]:
        item: dict[str, Any] = {"applied": False, "error": None}
        try:
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            self._undo.append(("mlockall", None))
            item["applied"] = True
        except (OSError, AttributeError) as exc:
            item["error"] = f"{type(exc).__name__}: {exc}"
        return item

    def _apply_timer_slack(self, ns: int) -> dict[str, Any]:
        item: dict[str, Any] = {"requested": ns, "applied": False, "error": None}
        try:
            prev = get_timer_slack_ns()
            item["previous"] = prev
            _set_timer_slack(ns)
            self._undo.append(("timer_slack", prev))
            item["applied"] = True
            item["now"] = get_timer_slack_ns()
        except (OSError, ValueError, AttributeError) as exc:
            item["error"] = f"{type(exc).__name__}: {exc}"
        return item

    def _apply_gc(self) -> dict[str, Any]:
        was_enabled = gc.isenabled()
        gc.collect()
        gc.disable()
        gc.freeze()
        self._undo.append(("gc", was_enabled))
        return {"applied": True, "error": None, "was_enabled": was_enabled,
                "frozen_objects": gc.get_freeze_count()}

"""The pre-flight latency check: measure this machine's wakes, pick the pacing, or refuse.

Why: a stock kernel on a VM or a laptop wakes a sleeping thread anywhere from 10 µs
to milliseconds late, and which pacing holds a 100 µs period depends on the machine
of the day. Like LinuxCNC's latency-test, but automatic and before every arm:

1. **sleep**: pace ~40 % of the check with plain absolute sleeps under the flight's
   own scheduling (FIFO, affinity, timer slack). That gives the sleep wake latency
   ``L``, the only thing hybrid pacing depends on.
2. **hybrid**: the margin is taken from that tail, ``p99(L)`` plus a guard, capped at
   half the period (sleep only as far as the tail allows; spin the rest). It is then
   run for real, with the flight's overload rule accounting every tick.
3. **spin**: only if hybrid failed, and never under SCHED_FIFO with RT throttling on
   (``sched_rt_runtime_us``: a FIFO thread that spins is stopped for ~50 ms a second).
   Without FIFO it spins as an ordinary thread on its own CPU.

A candidate *holds* when the overload rule did not cut off, its peak waveform error
stayed under half the limit and its longest DAC hold under the limit (a factor two
because the check is short). The first that holds is chosen; if none holds the check
refuses with one line saying why and what to change. Everything measured goes into
the flight's JSON and log.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from drivers.dac.device_io import DIO_KIND, IO_NONE, DeviceIO, measure_write_cost
from hil.core import histogram as H
from hil.core import overload as O
from hil.core.config import RigConfig
from hil.core.pacing import STRATEGIES
from hil.core.pacing_bench import run_paced
from hil.core.sched import RealtimeSetup, read_rt_throttling
from hil.rig.placement import Placement
from hil.rig.placement import plan as placement_plan

WORK_NS = 5_000  # a tick's work during the check (the kernel's p50 TET is ~3 µs)
GUARD_NS = 5_000  # hybrid margin above the measured sleep tail
MIN_MARGIN_NS = 10_000
SLEEP_SHARE = 0.4  # of the check's time spent measuring plain sleeps
MIN_CHECK_S = 0.2
MAX_CHECK_S = 10.0


@dataclass
class Pacing:
    """What the loop thread runs with."""

    strategy: str
    margin_us: float
    fifo_priority: int  # 0 = SCHED_OTHER


@dataclass
class CheckResult:
    ok: bool
    pacing: Pacing | None
    verdict: str  # one line for the operator
    refusal: str | None = None  # why not, and what to change (when not ok)
    sleep_wake_us: dict[str, Any] = field(default_factory=dict)
    candidates: list[dict[str, Any]] = field(default_factory=list)
    rt_throttling: dict[str, Any] = field(default_factory=dict)
    cpus: list[int] | None = None
    duration_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["pacing"] = asdict(self.pacing) if self.pacing else None
        return d


def hybrid_margin_ns(sleep_p99_ns: float, period_ns: int) -> int:
    """Hybrid margin for a sleep-wake tail: cover p99 plus a guard, within [10 µs, P/2]."""
    want = int(math.ceil(sleep_p99_ns)) + GUARD_NS
    return int(min(max(want, MIN_MARGIN_NS), period_ns // 2))


def holds(cand: dict[str, Any], limits: dict[str, Any]) -> tuple[bool, str]:
    """Does a measured candidate hold the overload rule with a factor-two margin?"""
    if cand["cutoff"] != "none":
        return False, f"the overload rule cut it off ({cand['cutoff']})"
    err_lim = limits.get("waveform_error")
    if err_lim and cand["max_waveform_error"] > 0.5 * err_lim:
        return False, (f"late ticks shifted the drive by {cand['max_waveform_error']:.2%}, "
                       f"over half the {err_lim:.2%} limit")
    hold_lim = limits.get("max_hold_ms")
    if hold_lim and cand["max_hold_ms"] > hold_lim:
        return False, f"the DAC held a sample {cand['max_hold_ms']:.1f} ms (limit {hold_lim} ms)"
    return True, "holds"


def _measure(strategy: str, margin_ns: int, fifo_priority: int, cpus: list[int] | None,
             n_ticks: int, period_ns: int, ov_template: np.ndarray) -> dict[str, Any]:
    """One bounded paced run under the flight's scheduling, in the calling thread."""
    wake, tet = H.hist_new(), H.hist_new()
    ov = ov_template.copy()
    O.overload_reset(ov)
    setup = RealtimeSetup(cpus=cpus, fifo_priority=fifo_priority or None, lock_memory=False,
                          freeze_gc=True, timer_slack_ns=1, strategy=strategy,
                          margin_ns=margin_ns, period_ns=period_ns)
    try:
        applied = setup.apply()
        run_paced(n_ticks, period_ns, STRATEGIES[strategy], margin_ns, WORK_NS, wake, tet, ov)
    finally:
        setup.restore()
    ovs = O.overload_summary(ov, period_ns)
    w = H.summary(wake)
    return {
        "strategy": strategy, "margin_us": margin_ns / 1e3, "fifo_priority": fifo_priority,
        "fifo_applied": bool(applied.get("fifo", {}).get("applied", False)),
        "wake_us": {k: w[k] for k in ("p50", "p99", "p999", "max", "count")},
        "wake_p99_ns": float(H.hist_percentile(wake, 99.0)),
        "overrun_fraction": ovs["overrun_fraction"], "cutoff": ovs["cutoff"],
        "max_hold_ms": ovs["max_hold_ms"], "max_waveform_error": ovs["max_waveform_error"],
        "ticks": ovs["ticks"], "warnings": applied["warnings"],
    }


def _fmt_wake(w: dict[str, Any]) -> str:
    def f(key: str) -> str:
        v = w.get(key)
        return "-" if v is None else f"{v:.0f}"
    return f"p50 {f('p50')} / p99 {f('p99')} / p99.9 {f('p999')} / max {f('max')} us"


def run_check(cfg: RigConfig, cpus: list[int] | None = None, duration_s: float | None = None,
              progress=None, pause_tolerance_s: float = 0.0) -> CheckResult:
    """Measure, choose, or refuse (see the module docstring). Runs on its own thread so
    the caller's scheduling is untouched; takes about ``executive.preflight_s``."""
    e = cfg["executive"]
    period = int(round(float(cfg["sim"]["dt_s"]) * 1e9))
    dur = float(e["preflight_s"] if duration_s is None else duration_s)
    dur = min(max(dur, MIN_CHECK_S), MAX_CHECK_S)
    ov = O.overload_from_config(cfg, pause_tolerance_s)
    limits = O.overload_summary(ov, period)["limits"]
    fifo = int(e["fifo_priority"])
    throttling = read_rt_throttling()
    n_sleep = int(dur * SLEEP_SHARE * 1e9 / period)
    n_try = int(dur * (1 - SLEEP_SHARE) * 1e9 / period)
    say = progress or (lambda m: None)
    out: dict[str, Any] = {}

    def work() -> None:
        sleep = _measure("sleep", 0, fifo, cpus, n_sleep, period, ov)
        out["sleep"] = sleep
        wanted = e["strategy"]
        if wanted == "auto":
            spin_fifo = fifo if fifo and not throttling.get("throttled") else 0
            plan = [("hybrid", hybrid_margin_ns(sleep["wake_p99_ns"], period), fifo),
                    ("spin", 0, spin_fifo)]
        else:
            margin = int(float(e["margin_us"]) * 1000) if wanted == "hybrid" else 0
            plan = [(wanted, margin, fifo)]
        tried = []
        for strategy, margin, prio in plan:
            if strategy == "spin" and prio and throttling.get("throttled"):
                tried.append({"strategy": "spin", "margin_us": 0.0, "fifo_priority": prio,
                              "holds": False, "overrun_fraction": float("nan"),
                              "why": "a spinning SCHED_FIFO thread is stopped by RT "
                                     "throttling (sched_rt_runtime_us)"})
                continue
            if strategy == "sleep":
                cand = dict(sleep)
            else:
                say(f"pre-flight check: {strategy} pacing, margin {margin / 1e3:.0f} us ...")
                cand = _measure(strategy, margin, prio, cpus, n_try, period, ov)
            cand["holds"], cand["why"] = holds(cand, limits)
            tried.append(cand)
            if cand["holds"]:
                break
        out["tried"] = tried

    say(f"pre-flight check: measuring wake latency for {dur:.1f} s ...")
    t0 = time.perf_counter()
    th = threading.Thread(target=work, name="hil-preflight", daemon=True)
    th.start()
    th.join()
    elapsed = time.perf_counter() - t0
    sleep, tried = out["sleep"], out.get("tried", [])
    chosen = next((c for c in tried if c["holds"]), None)
    base = (f"sleep wake {_fmt_wake(sleep['wake_us'])}, {period / 1e3:.0f} us period")
    if chosen is not None:
        pacing = Pacing(chosen["strategy"], chosen["margin_us"], chosen["fifo_priority"])
        sched = f"FIFO {pacing.fifo_priority}" if pacing.fifo_priority else "SCHED_OTHER"
        verdict = (f"pre-flight check: {base}; {pacing.strategy}"
                   + (f" (margin {pacing.margin_us:.0f} us)" if pacing.strategy == "hybrid"
                      else "")
                   + f", {sched} holds 10 kHz: missed {chosen['overrun_fraction']:.1e} of "
                   f"deadlines, longest hold {chosen['max_hold_ms']:.1f} ms, drive error "
                   f"{chosen['max_waveform_error']:.2%} "
                   f"(limit {limits['waveform_error'] or 0:.0%})")
        return CheckResult(True, pacing, verdict, None, sleep["wake_us"], tried, throttling,
                           cpus, elapsed)
    last = tried[-1] if tried else sleep
    why = "; ".join(f"{c['strategy']}: {c['why']}" for c in tried)
    hint = ("set executive.strategy=\"auto\", give the loop an isolated CPU "
            "(isolcpus= and executive.cpus), stop what else loads this machine, or run a "
            "PREEMPT_RT kernel")
    if e["strategy"] == "auto" and throttling.get("throttled") and fifo:
        hint += "; spin under FIFO needs sched_rt_runtime_us=-1 (only on an isolated CPU)"
    refusal = (f"refusing to arm: this machine cannot hold the {period / 1e3:.0f} us period "
               f"within the overload rule ({why}; {base}, missed "
               f"{last['overrun_fraction']:.1e}). To fly: {hint}.")
    return CheckResult(False, None, f"pre-flight check: {base}; no pacing holds", refusal,
                       sleep["wake_us"], tried, throttling, cpus, elapsed)


class PreflightRefused(RuntimeError):
    """The pre-flight check found no pacing that holds the period; ``str()`` says why."""

    def __init__(self, result: CheckResult) -> None:
        super().__init__(result.refusal or result.verdict)
        self.result = result


@dataclass
class PacingPlan:
    """Everything the real-time set-up needs: where each loop runs and how it paces."""

    placement: Placement
    pacing: Pacing
    check: CheckResult | None  # None when executive.preflight_s = 0

    @property
    def strategy_code(self) -> int:
        return STRATEGIES[self.pacing.strategy]

    @property
    def margin_ns(self) -> int:
        return int(round(self.pacing.margin_us * 1000))

    def as_dict(self) -> dict[str, Any]:
        return {"placement": self.placement.as_dict(), "pacing": asdict(self.pacing),
                "preflight": self.check.as_dict() if self.check else None}


def check_machine(cfg: RigConfig, duration_s: float | None = None,
                  progress=None) -> tuple[CheckResult, Placement]:
    """The check as a flight would run it, on the CPU the placement gives the loop."""
    where = placement_plan(cfg["executive"])
    return run_check(cfg, where.runtime, duration_s, progress), where


def plan_pacing(cfg: RigConfig, where: Placement | None = None, progress=None,
                pause_tolerance_s: float = 0.0) -> PacingPlan:
    """Run the pre-flight check (unless ``preflight_s`` is 0) for the loops placed at
    ``where`` (default: ``executive``'s placement) and return the pacing to fly with;
    raises PreflightRefused when nothing holds."""
    e = cfg["executive"]
    where = where or placement_plan(e)
    if float(e["preflight_s"]) <= 0:
        strategy = "hybrid" if e["strategy"] == "auto" else e["strategy"]
        pacing = Pacing(strategy, float(e["margin_us"]), int(e["fifo_priority"]))
        return PacingPlan(where, pacing, None)
    result = run_check(cfg, where.runtime, progress=progress,
                       pause_tolerance_s=pause_tolerance_s)
    if not result.ok:
        raise PreflightRefused(result)
    assert result.pacing is not None
    return PacingPlan(where, result.pacing, result)


def lockstep_pacing(cfg: RigConfig, where: Placement | None = None) -> PacingPlan:
    """The pacing of a loop that steps its own world (the lockstep daemon): plain sleep
    to each deadline, no ``SCHED_FIFO`` and no check. Its robot runs on the loop's
    virtual time, so how late a tick wakes does not matter to the flight; the loop
    only has to keep up on average (it runs 70 times faster than real time)."""
    where = where or placement_plan(cfg["executive"])
    return PacingPlan(where, Pacing("sleep", float(cfg["executive"]["margin_us"]), 0), None)


def rt_setup(cfg: RigConfig, plan: PacingPlan) -> RealtimeSetup:
    """The loop thread's own OS settings: the plan's CPU, priority and pacing, the timer slack.

    The process-wide ones are :func:`process_setup`'s: applied before the outputs are
    armed, since they stop every thread of the process for a while.
    """
    e = cfg["executive"]
    prio = int(plan.pacing.fifo_priority)
    return RealtimeSetup(cpus=plan.placement.runtime, fifo_priority=prio if prio > 0 else None,
                         timer_slack_ns=int(e["timer_slack_ns"]) or None,
                         strategy=plan.pacing.strategy, margin_ns=plan.margin_ns,
                         period_ns=int(round(cfg["sim"]["dt_s"] * 1e9)))


def process_setup(cfg: RigConfig) -> RealtimeSetup:
    """The process-wide settings (``mlockall``, the frozen garbage collector), applied
    before arm: locking a few hundred MB takes ~100 ms and holds the process's memory
    map, a full collection ~50 ms with the interpreter held. Applied after arm (as the
    loop thread once did), that silenced a backend's host thread (the CAN drain) past
    its board's 5 ms watchdog at every flight's start."""
    e = cfg["executive"]
    return RealtimeSetup(lock_memory=bool(e["mlockall"]), freeze_gc=bool(e["gc_freeze"]))


def world_pacing(cfg: RigConfig, where: Placement) -> dict[str, Any]:
    """The world process's spec entries for pacing: its strategy, CPUs and priority."""
    e = cfg["executive"]
    return {"strategy": e["world_strategy"], "margin_ns": int(e["margin_us"] * 1000),
            "fifo_priority": max(0, int(e["fifo_priority"]) - 1), "cpus": where.world}


DEVICE_WRITES = 2000  # writes timed by the device check (0.2 s of ticks)
DEVICE_SHARE = 0.5  # of the period a card's write may take at its p99


class DeviceTooSlow(RuntimeError):
    """The card's write does not fit the period; ``str()`` says by how much."""


def check_device(dev: DeviceIO, ring: np.ndarray, period_ns: int, name: str,
                 buffered: bool = False) -> dict[str, Any] | None:
    """Time the card's own write before arming (an on-demand write costs a bus round
    trip: a USB device or a slow PCI board may not fit 100 us); refuse, with the
    figures, when its p99 exceeds half the period. None without a card, or for a
    ``buffered`` one (writes queue ahead of a task not yet started: nothing to time)."""
    if dev.words[DIO_KIND] == IO_NONE or buffered:
        return None
    ns = np.zeros(DEVICE_WRITES, np.int64)
    measure_write_cost(dev, ring, ns)
    p50, p99, mx = (float(np.percentile(ns, q)) / 1e3 for q in (50, 99, 100))
    out = {"writes": DEVICE_WRITES, "p50_us": p50, "p99_us": p99, "max_us": mx,
           "limit_us": DEVICE_SHARE * period_ns / 1e3}
    if p99 * 1e3 > DEVICE_SHARE * period_ns:
        raise DeviceTooSlow(
            f"refusing to arm: {name}'s write takes {p50:.0f} us (p50), {p99:.0f} us (p99), "
            f"{mx:.0f} us (max) per tick, over half the {period_ns / 1e3:.0f} us period: "
            "use a card with hardware-timed output, buffered write-ahead "
            "(its timing config), or a longer sim.dt_s")
    return out

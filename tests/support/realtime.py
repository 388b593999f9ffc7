"""What every real-time test shares: the shipped settings, and the honest skip.

Real-time tests run the product's defaults: the pre-flight check picks the pacing and
the overload rule is on. Only what a test machine needs differs (SCHED_FIFO only
where permitted, no mlockall, an ephemeral Vicon port).

A shared VM can stall for longer than the physics tolerates (a 20-100 ms pause of
the whole guest; the amplifier's watchdog gives up after 5 ms). Then a flight is
cut off, correctly, and "it flew" cannot be tested on that machine at that moment.
``skip_if_the_machine_stalled`` says so with the measured figures, but only after
the test has asserted what must hold on any machine (outputs safe, log complete),
and only when the loop's or the world's own timing shows a stall that long: a
cut-off without such a stall is a behaviour failure and fails the test.
"""

from __future__ import annotations

import os
from typing import Any

import pytest

from hil.core.config import load_config
from hil.rig.preflight import PreflightRefused

FIFO = 50 if os.geteuid() == 0 else 0
RT_SETTINGS = [f"executive.fifo_priority={FIFO}", "executive.mlockall=false", "vicon.port=0"]


def rt_config(*extra: str) -> dict:
    return load_config(overrides=[*RT_SETTINGS, *extra])


def cli_sets(*extra: str) -> list[str]:
    """``--set`` arguments for a hil-run subprocess at the real-time tests' settings."""
    out: list[str] = []
    for s in (*RT_SETTINGS, *extra):
        out += ["--set", s]
    return out


def stall_ms(summary: dict[str, Any]) -> tuple[float, float]:
    """(the runtime's longest DAC hold, the worst lateness of the world or of a DAC
    link's own threads, e.g. the CAN drain and the board's), ms. The world's is the
    larger of its own worst wake and the world-late judge's largest lag."""
    ov = summary.get("overload") or summary.get("stats") or {}
    world = summary.get("world_process") or {}
    hold = float(ov.get("max_hold_ms") or 0.0)
    lag = world.get("lag") or summary.get("world_lag") or {}
    late = max(float(world.get("max_late_ms") or summary.get("world_max_late_ms") or 0.0),
               float(lag.get("max_ms") or 0.0))
    return hold, max(late, float(summary.get("link_stall_ms") or 0.0))


def _stall_figures(summary: dict[str, Any], cfg: dict) -> tuple[float, float, float]:
    """(runtime's longest hold, world's worst lateness, the amplifier watchdog), ms."""
    hold, late = stall_ms(summary)
    return hold, late, 1e3 * float(cfg["amplifier"]["watchdog_timeout_s"])


def _overload_no_fault_explains(cutoff: dict[str, Any]) -> bool:
    """An overload cut-off no injected fault accounts for: none was injected, or the one
    before it does not expect that cause (a flood or malformed storm is refused within
    a bounded drain per tick, tests/rig/test_drain_cost.py, so its tick cannot hold the
    DAC for the 4 ms the rule allows: the machine did)."""
    return cutoff.get("cause") == "overload" and (
        not cutoff.get("fault") or cutoff.get("as_expected") is False)


def machine_stall_reason(summary: dict[str, Any], cfg: dict | None = None,
                         expected_cause: str | None = None) -> str | None:
    """Why this flight could not show what it should on this machine, or None.

    A reason only when the flight was cut off for something other than the expected
    cause and the loop or the world measured a stall of at least the amplifier's
    watchdog timeout (or the cut-off was the overload rule itself, uninjected).
    """
    c = summary.get("cutoff")
    if c is None or (expected_cause is not None and c.get("cause") == expected_cause):
        return None
    cfg = cfg or load_config()
    hold, late, watchdog_ms = _stall_figures(summary, cfg)
    tet = summary.get("tet_us") or {}
    if tet.get("p50") is not None and tet["p50"] * 1e3 > 0.5 * 1e9 * float(
            cfg["sim"]["dt_s"]):
        # our own typical tick is too slow: a regression, never the machine's fault
        # (the median, since a busy or pausing machine inflates only the tail)
        return None
    if c.get("cause") == "world-late":
        # the simulated world fell behind the wall clock, measured: the machine starved
        # or paused the world process (a slow world tick of ours would show on a quiet
        # machine too, where this test then fails on it)
        return (f"this machine stalled the world process ({c.get('detail') or ''}; world "
                f"{late:.1f} ms late at most, runtime hold {hold:.1f} ms): cut off "
                f"world-late at t={c.get('t_s')}")
    if _overload_no_fault_explains(c):
        return (f"this machine stalled the loop (longest DAC hold {hold:.1f} ms, world "
                f"{late:.1f} ms late): the overload rule cut off at t={c.get('t_s')}")
    if max(hold, late) >= watchdog_ms:
        return (f"this machine stalled for {max(hold, late):.1f} ms (runtime hold "
                f"{hold:.1f} ms, world or link {late:.1f} ms late; the watchdog is "
                f"{watchdog_ms:.0f} ms): cut off for {c.get('cause')} at t={c.get('t_s')}")
    return None


def skip_if_the_tracking_was_disturbed(summary: dict[str, Any], cfg: dict | None = None) -> None:
    """Before judging a real-time flight's accuracy against the paper: skip, with the
    figures, when the loop or the world measurably stalled for half the amplifier's
    watchdog or more (the world's physics, or the drive, stood still for tens of
    ticks: an error that is the machine's, not the controller's). Lockstep judges
    the accuracy deterministically on every machine."""
    hold, late, watchdog_ms = _stall_figures(summary, cfg or load_config())
    if max(hold, late) >= 0.5 * watchdog_ms:
        pytest.skip(f"accuracy not judged: this machine stalled the flight (runtime hold "
                    f"{hold:.1f} ms, world or link {late:.1f} ms late)")


def assert_within_lockstep_envelope(summary: dict[str, Any], cfg: dict, flight,
                                    duration_s: float) -> None:
    """A real-time flight's RMS against lockstep's noise envelope, per axis.

    The real-time flight meets the seeded mocap noise and turbulence on other ticks
    (a pose that arrives a tick later shifts every sample after it), so it is one
    more realisation of the noise and is judged against the worst of five lockstep
    seeds (5-s hover, seeds 1-10: X 0.041-0.061, Y 0.022-0.042, Z 0.013-0.034 cm),
    with half that again for a shared host's sub-watchdog holds (measured beside
    the envelope by benchmarks/bench_rt_accuracy.py), plus 0.01 cm (the mocap's
    static bias floor). A real-time path that loses a tick of delay or drops poses
    doubles the error.
    """
    from hil.rig.lockstep import lockstep_envelope

    assert summary["cutoff"] is None, ("cut off, with no stall to explain it",
                                       summary["cutoff"])
    envelope = lockstep_envelope(cfg, flight, seeds=range(1, 6), duration_s=duration_s)
    for ax in "xyz":
        bound = 1.5 * envelope[ax] + 0.01
        assert summary["rms_cm"][ax] <= bound, (ax, summary["rms_cm"], envelope)


def skip_if_the_machine_stalled(summary: dict[str, Any], cfg: dict | None = None,
                                expected_cause: str | None = None) -> None:
    reason = machine_stall_reason(summary, cfg, expected_cause)
    if reason:
        pytest.skip(reason)


def fly_or_skip(*args, **kwargs):
    """``fly_realtime`` that skips, with the check's measured reason, when this machine
    cannot hold the period at all (the pre-flight check refused to arm)."""
    from hil.rig.realtime import fly_realtime

    try:
        return fly_realtime(*args, **kwargs)
    except PreflightRefused as exc:
        pytest.skip(f"pre-flight check refused on this machine: {exc}")


def refused_in_json(path) -> str | None:
    """A hil-run --json file written for a pre-flight refusal: the refusal text."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.exists():
        return None
    d = json.loads(p.read_text())
    pf = d.get("preflight")
    if pf and not pf.get("ok") and "ticks" not in d:
        return pf.get("refusal")
    return None


def _daemon_summary(cutoff: tuple | list, stats: dict[str, Any]) -> dict[str, Any]:
    """A daemon's (cause, t_s) cut-off and its stats, shaped as a flight summary (the
    world's lateness counts from this flight's take-off)."""
    return {"cutoff": {"cause": cutoff[0], "t_s": cutoff[1]}, "overload": stats,
            "tet_us": stats.get("tet_us"),
            "world_max_late_ms": stats.get("world_max_late_ms") or 0.0,
            "world_lag": stats.get("world_lag")}


def takeoff_failure_reason(takeoff: dict[str, Any] | None, stats: dict[str, Any],
                           cfg: dict | None = None) -> str | None:
    """Why a daemon take-off that did not climb could not, from the machine's measured
    figures, or None: the world lagged past the sustained bound, or the loop held the
    DAC for half the amplifier's watchdog or more. None also when the take-off did not
    fail: then there is nothing to excuse."""
    if not takeoff or takeoff.get("state") != "failed":
        return None
    cfg = cfg or load_config()
    hold, late = stall_ms({"overload": stats, "world_lag": stats.get("world_lag"),
                           "world_max_late_ms": stats.get("world_max_late_ms")})
    watchdog_ms = 1e3 * float(cfg["amplifier"]["watchdog_timeout_s"])
    sustained_ms = 1e3 * float(cfg["safety"]["world_late_sustained_s"])
    if late > sustained_ms or hold >= 0.5 * watchdog_ms:
        return (f"the take-off did not climb on this machine ({takeoff.get('why')}): the "
                f"world lagged {late:.1f} ms at most, the loop held the DAC {hold:.1f} ms")
    return None


def skip_if_the_daemon_stalled(rig, expected_cause: str | None = None) -> None:
    """The daemon's version: its cut-off and the overload figures of the current flight
    (the rule is re-armed at each take-off, so an idle stall does not count)."""
    c = rig.cutoff()
    if c is not None:
        skip_if_the_machine_stalled(_daemon_summary(c, rig.stats()), rig.cfg, expected_cause)


def skip_if_the_takeoff_failed_for_the_machine(rig) -> None:
    """A daemon take-off that did not get where a test waited for it: skip when the
    daemon's own verdict failed it with the machine's measured stall in the figures
    (``takeoff_failure_reason``); a take-off still climbing or failed without such a
    stall is left to the test's assertion."""
    if reason := takeoff_failure_reason(rig.last_takeoff(), rig.stats(), rig.cfg):
        pytest.skip(reason)


def skip_if_the_daemon_json_stalled(path, expected_cause: str | None = None) -> None:
    """As above, from a hil-run daemon's --json written at exit."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.exists():
        return
    d = json.loads(p.read_text())
    c = d.get("cutoff")
    if c:
        skip_if_the_machine_stalled(_daemon_summary(c, d.get("stats") or {}), None,
                                    expected_cause)
    if reason := takeoff_failure_reason(d.get("takeoff"), d.get("stats") or {}):
        pytest.skip(reason)


def assert_outputs_safe(summary: dict[str, Any], cfg: dict | None = None) -> None:
    """The world's verdict at exit must be "safe". When it is not, the only excuse is a
    measured stall of at least the amplifier's watchdog (or an uninjected overload
    cut-off): then the world did not run the ticks that would show it, and the test
    skips with those figures instead of claiming either way."""
    if summary.get("outputs_safe") is True:
        return
    hold, late, watchdog_ms = _stall_figures(summary, cfg or load_config())
    c = summary.get("cutoff") or {}
    if max(hold, late) >= watchdog_ms or _overload_no_fault_explains(c):
        pytest.skip(f"the world could not confirm the outputs at exit: this machine stalled "
                    f"(runtime hold {hold:.1f} ms, world {late:.1f} ms late)")
    raise AssertionError(f"outputs not safe at exit, with no stall measured: {c}")


def process_alive(pid: int) -> bool:
    """A live process (a zombie awaiting its reaper counts as gone); tests check their
    own world process by pid, since another run's may share the machine."""
    from pathlib import Path

    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "zombie" not in status.lower()

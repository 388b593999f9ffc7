"""Faults injected into real-time flights: the world, not the runtime, judges the outputs.

Each flight is short (2-3 s) on the real loop and world process. SIGKILL is sent to a
hil-run subprocess: nothing of ours runs after it, so the verdict comes from the world
process's own report (its amplifier watchdog must zero the outputs).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.core.config import load_config
from hil.runtime.flight import load_flight
from tests.support.realtime import (
    assert_outputs_safe,
    cli_sets,
    fly_or_skip,
    process_alive,
    refused_in_json,
    rt_config,
    skip_if_the_machine_stalled,
    skip_if_the_tracking_was_disturbed,
)

pytestmark = pytest.mark.rt


def _rt(spec: str, duration: float = 2.0):
    return fly_or_skip(rt_config(), load_flight("hover"), None, duration_s=duration,
                       injections=[spec]).summary


@pytest.mark.parametrize("spec,cause,detail", [
    ("driver-error@1.0", "driver-error", "code 1"),
    ("teleport@1.0", "geofence", None),
    ("stale-pose@1.0", "stale-pose", None),
    # the shipped stall (15 ms) outlasts the amplifier's 5 ms watchdog: the amplifier
    # trips, and the resumed tick reads its fault line before the overload rule's turn
    ("stall@1.0", "driver-error", "amp-tripped"),
    # one shorter than the watchdog but over the 4 ms hold limit: the overload rule
    ("stall@1.0:ticks=42", "overload", "max_hold"),
])
def test_realtime_fault_cuts_off_with_outputs_safe_as_the_world_saw(spec, cause, detail):
    s = _rt(spec)
    c = s["cutoff"]
    assert c is not None, "the injected fault did not cut off"
    # never unsafe; "not verifiable" (None) only where a stalled world never ran that tick
    assert_outputs_safe(s)
    assert c["outputs_safe"] is not False or "fault" not in c, c
    if _cut_when_the_injected_stall_ended(spec, c):
        # the hold is the injection's, not the machine's: no stall excuse, except that a
        # world late by the watchdog's margin over a short stall saw the amplifier trip
        _skip_if_the_world_closed_the_margin(s, spec)
    else:
        if "fault" not in c:  # the right cause, not the injected fault's: a stall before it
            skip_if_the_machine_stalled(s)
        skip_if_the_machine_stalled(s, expected_cause=cause)  # cut off by a stall before it
    assert c["cause"] == cause and c["outputs_safe"] is True, c
    assert c["outputs_safe"] is True, c
    assert c["fault"] == spec.split("@")[0] and c["detect_ticks"] is not None
    assert detail is None or c["detail"] == detail, c
    assert s["outputs_safe"] is True  # and still safe when the flight ended


def _stall_ticks(spec: str) -> int:
    cfg = load_config()
    if ":ticks=" in spec:
        return int(spec.split(":ticks=")[1])
    return round(cfg["faults"]["stall_s"] / cfg["sim"]["dt_s"])


def _cut_when_the_injected_stall_ended(spec: str, c: dict) -> bool:
    return (spec.startswith("stall") and c.get("fault") == "stall"
            and c.get("detect_ticks") is not None
            and c["detect_ticks"] <= _stall_ticks(spec) + 1)


def _skip_if_the_world_closed_the_margin(s: dict, spec: str) -> None:
    cfg = load_config()
    margin_ms = 1e3 * (cfg["amplifier"]["watchdog_timeout_s"]
                       - _stall_ticks(spec) * cfg["sim"]["dt_s"])
    late = float((s.get("world_process") or {}).get("max_late_ms") or 0.0)
    if 0 < margin_ms <= late and s["cutoff"]["cause"] == "driver-error":
        pytest.skip(f"the world was {late:.1f} ms late, over the {margin_ms:.1f} ms by which "
                    "the stall fell short of the amplifier's watchdog: it tripped")


@pytest.mark.parametrize("spec,counter", [("flood@0.5", "denied_source"),
                                          ("malformed@0.5", None)])
def test_realtime_storms_do_not_cut_off_a_healthy_flight(spec, counter):
    s = _rt(spec)
    assert_outputs_safe(s)
    skip_if_the_machine_stalled(s)
    assert s["cutoff"] is None
    d = s["datagrams"]
    assert d["received"] > 3 * d["recorded"]  # the storm arrived (on any machine) ...
    skip_if_the_tracking_was_disturbed(s)
    for ax, bound in zip("xyz", (0.72, 0.70, 0.15), strict=True):
        assert s["rms_cm"][ax] <= bound
    if counter:
        assert d[counter] > 0  # ... and was refused by source before any parsing


def test_sigkill_leaves_the_world_to_zero_the_outputs(tmp_path: Path):
    report = tmp_path / "world.json"
    js = tmp_path / "refused.json"
    cmd = [sys.executable, "-m", "hil.cli.run", "--flight", "hover", "--duration", "3",
           "--estimates", "none", "--inject", "sigkill@1.0", "--world-report", str(report),
           "--json", str(js), "--quiet", *cli_sets()]
    rc = subprocess.run(cmd, timeout=180).returncode
    if rc == 2 and (why := refused_in_json(js)):
        pytest.skip(f"pre-flight check refused on this machine: {why}")
    if rc == 1:  # the flight ended, cut off, before the kill came: only a stall may do that
        skip_if_the_machine_stalled(json.loads(js.read_text()))
    assert rc == -9
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (report.exists() and report.stat().st_size):
        time.sleep(0.1)
    w = json.loads(report.read_text())
    cfg = load_config()
    wd_ticks = round(cfg["amplifier"]["watchdog_timeout_s"] / cfg["sim"]["dt_s"])
    assert w["outputs_safe"] is True and w["watchdog_tripped"] is True
    assert w["final_volts"] == [0.0, 0.0, 0.0]
    if w["safe_after_ticks"] is not None and w["safe_after_ticks"] < 0:
        # the outputs were already safe before the kill: the runtime had cut off (a
        # stall on this machine; the other real-time tests report its cause)
        pytest.skip(f"the flight was cut off before the kill ({-w['safe_after_ticks']} ticks "
                    "before the last DAC update the outputs were already safe)")
    assert wd_ticks <= w["safe_after_ticks"] <= 3 * wd_ticks
    deadline = time.monotonic() + 20  # the world exits on its own after its grace period
    while time.monotonic() < deadline and process_alive(w["pid"]):  # this run's world, no other
        time.sleep(0.1)
    assert not process_alive(w["pid"]), f"world process {w['pid']} outlived its grace period"


def test_a_world_that_falls_behind_is_cut_off_world_late_and_replays(tmp_path: Path):
    """The world process stopped (SIGSTOP) for 0.1 s mid-flight, as a starved one stops:
    the runtime sees its lag grow and latches world-late at the first wake past the
    20 ms bound, outputs safe; the summary names it with the lag, and the recording
    replays the cut-off at its tick (the event is recorded: replay has no world)."""
    import contextlib
    import os
    import signal

    from hil.rig.replay import load_recording, replay

    js, log = tmp_path / "s.json", tmp_path / "s.npz"
    cmd = [sys.executable, "-m", "hil.cli.run", "--flight", "hover", "--duration", "4",
           "--estimates", "none", "--json", str(js), "--log", str(log), *cli_sets()]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    stopped = False
    try:
        for line in proc.stderr:  # "flying hover for ..." once armed: the world is up
            if line.startswith("flying "):
                break
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "hil.rig.world"],
                             capture_output=True, text=True)
        pid = int(out.stdout.split()[0]) if out.stdout.strip() else None
        time.sleep(1.5)
        if pid is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):  # the flight ended before it
                os.kill(pid, signal.SIGSTOP)
                time.sleep(0.1)
                os.kill(pid, signal.SIGCONT)
                stopped = True
        proc.stderr.read()
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    if rc == 2 and (why := refused_in_json(js)):
        pytest.skip(f"pre-flight check refused on this machine: {why}")
    assert pid is not None, "the flight's world process was not found"
    s = json.loads(js.read_text())
    skip_if_the_machine_stalled(s, expected_cause="world-late")  # cut off before the stop
    assert stopped, "the flight ended before its world could be stopped, with no cut-off"
    assert rc == 1 and s["cutoff"]["cause"] == "world-late"
    lag_ms = float(s["cutoff"]["detail"].split(" ms")[0])
    assert 20.0 < lag_ms < 40.0, s["cutoff"]
    assert s["world_process"]["lag"]["max_ms"] >= 20.0
    assert s["outputs_safe"] is True
    rows, rep = replay(load_recording(log))
    assert rep.identical and len(rows) == s["ticks"]

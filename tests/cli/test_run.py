"""hil-run --flight: a real-time hover through the CAN backend (the board's 10 kHz
synthesis on its own paced thread), against its lockstep twin."""

from __future__ import annotations

import json

import pytest

from hil.cli.run import main as run_main
from hil.runtime.flight import load_flight
from tests.support.realtime import (
    assert_outputs_safe,
    assert_within_lockstep_envelope,
    cli_sets,
    refused_in_json,
    rt_config,
    skip_if_the_machine_stalled,
    skip_if_the_tracking_was_disturbed,
)


@pytest.fixture(scope="module")
def rt_can(tmp_path_factory):
    """One real-time ``hil-run --flight hover --dac can`` of 4 s, at the real-time tests'
    settings (SCHED_FIFO where permitted). The board's 10 kHz synthesis runs on its own
    compiled paced thread; only the bus side (frames, heartbeats) is Python."""
    js = tmp_path_factory.mktemp("rtcan") / "rt.json"
    args = ["--flight", "hover", "--dac", "can", "--duration", "4", "--estimates", "none",
            "--json", str(js), "--quiet", *cli_sets()]
    rc = run_main(args)
    if rc == 2 and (why := refused_in_json(js)):
        pytest.skip(f"pre-flight check refused on this machine: {why}")
    return rc, json.loads(js.read_text())


@pytest.mark.rt
def test_realtime_hover_through_can(rt_can):
    rc, s = rt_can
    assert s["dac"] == "can"
    assert_outputs_safe(s)
    # outputs zero either way: DISARMED by the exit path, or FAULT by its own watchdog
    assert s["can"]["board"]["state"] in ("disarmed", "fault")
    skip_if_the_machine_stalled(s)
    assert rc == 0 and s["cutoff"] is None, s["cutoff"]
    d, b = s["can"]["driver"], s["can"]["board"]
    assert d["error"] == [], d
    assert d["sent"] > 0.9 * 4 * 1000 and b["rx_ok"] > 0.9 * 4 * 1000
    assert sum(b["rejects"].values()) == 0 and b["watchdog_trips"] == 0
    assert b["state"] == "disarmed"  # the exit path's DISARM reached the board
    flight = load_flight("hover")
    for ax in "xyz":
        assert s["rms_cm"][ax] <= flight.paper_rms_cm["xyz".index(ax)], s["rms_cm"]


@pytest.mark.rt
def test_realtime_hover_through_can_within_the_lockstep_envelope(rt_can):
    _, s = rt_can
    skip_if_the_machine_stalled(s)
    # the board now rides through host pauses up to its watchdog (the backend's declared
    # tolerance): a flight that did is judged for accuracy only when nothing measurably
    # stalled it (the loop's hold, the world's lag, the link's threads)
    skip_if_the_tracking_was_disturbed(s)
    # as tests/rig/test_realtime.py: within lockstep's noise envelope (the loopback DAC)
    assert_within_lockstep_envelope(s, rt_config(), load_flight("hover"), duration_s=4.0)

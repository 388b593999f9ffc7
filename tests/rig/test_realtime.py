"""Real-time HIL on the loopback world: accuracy, clean shutdown, replay, signals.

These run the real 10 kHz loop against the world process on this machine, so they
assert behaviour (accuracy against lockstep, outputs safe, no orphan, bit-exact
replay) with generous bounds, never tight timing figures: those belong to hil-bench.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.rig.realtime import save_recording
from hil.rig.replay import load_recording, replay
from hil.runtime.flight import load_flight
from tests.support.realtime import (
    assert_outputs_safe,
    assert_within_lockstep_envelope,
    cli_sets,
    fly_or_skip,
    process_alive,
    refused_in_json,
    rt_config,
    skip_if_the_machine_stalled,
    skip_if_the_tracking_was_disturbed,
)

pytestmark = pytest.mark.rt


@pytest.fixture(scope="module")
def rt_flight(tmp_path_factory):
    cfg = rt_config()
    flight = load_flight("hover")
    res = fly_or_skip(cfg, flight, None, duration_s=5.0)
    path = tmp_path_factory.mktemp("rt") / "hover.npz"
    save_recording(path, cfg, flight, None, res)
    return cfg, flight, res, path


def test_realtime_hover_holds_lockstep_accuracy(rt_flight):
    cfg, flight, res, _ = rt_flight
    s = res.summary
    assert_outputs_safe(s, cfg)  # on any machine, whatever happened
    skip_if_the_machine_stalled(s, cfg)
    assert s["cutoff"] is None
    # the loop's longest hold and the world's lag, measured: a stalled flight's accuracy
    # is the machine's (world-late's bounds let a 20 ms gap through), lockstep judges ours
    skip_if_the_tracking_was_disturbed(s, cfg)
    assert_within_lockstep_envelope(s, cfg, flight, duration_s=5.0)
    for ax in "xyz":
        assert s["rms_cm"][ax] <= flight.paper_rms_cm["xyz".index(ax)]
    assert s["ticks"] > 0.9 * 50_000
    assert s["datagrams"]["received"] > 0.9 * 2500
    assert s["pose_age_us"]["count"] > 0


def test_realtime_shuts_down_cleanly(rt_flight):
    _, _, res, _ = rt_flight
    assert res.summary["outputs_safe"] is True
    assert res.summary["world_died"] is None
    pid = res.summary["world_process"]["pid"]  # this flight's world, not another run's
    assert pid is not None and not process_alive(pid), f"orphan world process {pid}"



def test_replay_reproduces_bit_for_bit_and_detects_tampering(rt_flight, tmp_path):
    _, _, res, path = rt_flight
    data = load_recording(path)
    rows, rep = replay(data)
    assert rep.identical, rep.message
    assert np.array_equal(rows.view(np.uint64), res.rows.view(np.uint64))
    # a changed datagram byte (inside the position) changes the outputs
    data2 = load_recording(path)
    data2["rec_bytes"][len(data2["rec_bytes"]) // 2, 33] ^= 0x40
    _, rep2 = replay(data2)
    assert not rep2.identical and "wrench" in rep2.fields or "TAMPERED" in rep2.message
    # any edit of the file's content is caught by its digest even when it changes nothing
    data3 = load_recording(path)
    data3["rec_bytes"][0, 30] ^= 0x01  # a NUL padding byte of the object name
    _, rep3 = replay(data3)
    assert not rep3.identical and "TAMPERED" in rep3.message


@pytest.mark.parametrize("after_world_s", [0.0, 3.0], ids=["while-starting", "mid-flight"])
def test_sigterm_exits_zero_with_outputs_safe(tmp_path, after_world_s):
    """SIGTERM as the world process starts (before the check and the arm) or mid-flight:
    exit 0, the summary and a complete log written, outputs safe."""
    js = tmp_path / "s.json"
    log = tmp_path / "s.npz"
    cmd = [sys.executable, "-m", "hil.cli.run", "--flight", "hover", "--duration", "20",
           "--estimates", "none", "--json", str(js), "--log", str(log), "--quiet", *cli_sets()]
    proc = subprocess.Popen(cmd)
    deadline = time.monotonic() + 120
    # wait until the flight is under way (the world has started), then SIGTERM
    while time.monotonic() < deadline and proc.poll() is None:
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "hil.rig.world"],
                             capture_output=True, text=True)  # our own world only
        if out.stdout.strip():
            break
        time.sleep(0.2)
    time.sleep(after_world_s)  # 3 s: the pre-flight check (1 s) and the arm have followed
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=180)  # a loaded machine starts the world slowly
    # a refusal within the 3 s: exit 2, or the SIGTERM's default action if it came after
    # hil-run had written the refusal and handed the handlers back on its way out
    if rc in (2, -signal.SIGTERM) and (why := refused_in_json(js)):
        pytest.skip(f"pre-flight check refused on this machine: {why}")
    s = json.loads(js.read_text())
    if s.get("stopped_before_arming"):  # it came before the arm: nothing to fly or log
        assert rc == 0 and s["signal"] == "SIGTERM"
        assert not process_alive(s["world_process"]["pid"])
        assert not log.exists()
        return
    assert s["outputs_safe"] is True and s["ticks"] > 0
    rows, rep = replay(load_recording(log))
    assert rep.identical and len(rows) == s["ticks"]  # the log is complete either way
    if s["signal"] is None:  # cut off before the signal came: only a stall may do that
        skip_if_the_machine_stalled(s)
    assert rc == 0
    assert s["signal"] == "SIGTERM"
    assert 0 < s["ticks"] < 200_000


def test_a_refused_arm_leaves_no_shared_memory_behind(monkeypatch):
    """The pre-flight refusal is an exception path: every segment this flight made is
    unlinked (an over-tight hold limit, under one period, makes every machine refuse)."""
    import hil.rig.realtime as realtime
    import hil.rig.rig as rig
    from hil.rig.preflight import PreflightRefused
    from hil.runtime.flight import load_flight

    made: list[str] = []
    real = rig._shm

    def recording(n_bytes: int):
        seg = real(n_bytes)
        made.append(seg.name)
        return seg

    monkeypatch.setattr(rig, "_shm", recording)  # where the Rig makes the world's segments
    cfg = rt_config("executive.overload_max_hold_s=0.00005")
    with pytest.raises(PreflightRefused):
        realtime.fly_realtime(cfg, load_flight("hover"), None, 1.0)
    assert len(made) == 3
    left = [n for n in made if Path(f"/dev/shm/{n.lstrip('/')}").exists()]
    assert left == [], f"shared memory left behind: {left}"

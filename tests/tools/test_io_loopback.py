"""hil-bench --io-loopback on the loopback world: the bring-up test measures what the
world's simulated analog input is configured to do (it samples the DAC half a period
after each tick), and the waveform comes back as written, within the DAC's
quantisation of what the drive commanded."""

from __future__ import annotations

import pytest

from hil.tools.io_loopback import STEPS, analyse, build_pattern
from tests.support.realtime import rt_config

pytestmark = pytest.mark.rt  # the world process and the paced writer


def test_the_loopback_world_reads_back_the_step_after_its_configured_delay():
    from hil.rig.preflight import PreflightRefused
    from hil.tools.io_loopback import run_io_loopback

    try:
        res = run_io_loopback(rt_config(), "left")
    except PreflightRefused as exc:
        pytest.skip(f"pre-flight check refused on this machine: {exc}")
    if res["writer_late_us"]["max"] > 4000.0:  # the overload rule's hold: a stalled host
        pytest.skip(f"this machine stalled the writer ({res['writer_late_us']['max']:.0f} us "
                    "late at most): the read-back shows the stall, not the DAC's delay")
    lat = res["latency_us"]
    assert res["edges_seen"] == res["edges"] == 2 * STEPS
    # the world samples at t0 + k P + P/2: 50 us after the tick's start, less how long
    # after its start the writer wrote (a few us; a late write reads a tick late)
    assert abs(lat["median"] - res["configured_delay_us"]) < 100.0
    assert lat["max"] <= 50.0 + 1.0
    wf = res["waveform"]
    assert wf["samples"] > 0.9 * 3000  # written before their sample time
    assert wf["mismatched_samples"] == 0 and wf["rms_vs_written_V"] == 0.0
    q = wf["predicted_quantisation_V"]
    assert 0.7 * q < wf["rms_vs_commanded_V"] < 1.3 * q  # uniform rounding, 3000 samples
    assert res["verdict"] == {"latency_within_one_tick": True, "every_edge_seen": True}


def test_the_analysis_finds_a_delay_that_is_there():
    """The judge can fail: a read-back delayed by three ticks reads three ticks late."""
    import numpy as np

    from hil.core.config import load_config

    cfg = load_config()
    safe = np.array([0, 0, 0])
    pat, commanded, _, wave_k0 = build_pattern(cfg, 1, safe, 65535)
    read = np.roll(pat, 3, axis=0)
    read[:3] = safe
    wrote = np.arange(len(pat)) * 100_000 + 2_000  # 2 us into each tick
    res = analyse(cfg, pat, commanded, wave_k0, 1, wrote, read, 0)
    assert res["latency_us"]["median"] == pytest.approx(3 * 100 + 50 - 2, abs=0.01)
    assert res["verdict"]["latency_within_one_tick"] is False
    assert res["waveform"]["mismatched_samples"] > 0

"""Latency compensation in flight: lockstep flights (deterministic on every machine)
at the latencies the predictor exists for.

Bounds come from the paper's Table I (hover 0.72 / 0.70 / 0.15 cm) and from the
delayed ideal loop that motivates the predictor: past its delay margin the
uncompensated loop is cut off.
"""

from __future__ import annotations

import pytest

from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight

PAPER_HOVER_CM = {"x": 0.72, "y": 0.70, "z": 0.15}


def test_zero_delay_flies_bit_identically_to_no_predictor():
    base = ["sim.actuators=wrench", "predictor.attitude_delay_scale=0",
            "predictor.position_delay_scale=0"]
    on = fly(load_config(overrides=base), load_flight("hover"), None, duration_s=1.0)
    off = fly(load_config(overrides=[*base, "predictor.enabled=false"]), load_flight("hover"),
              None, duration_s=1.0)
    assert on.summary["digest"] == off.summary["digest"]


def _hover(*sets: str) -> dict:
    cfg = load_config(overrides=["vicon.pos_noise_m=0", "vicon.rot_noise_rad=0", *sets])
    return fly(cfg, load_flight("hover"), None, sha256=False).summary


def test_a_delayed_ideal_loop_unstable_without_it_flies_with_it():
    late = ["sim.actuators=wrench", "vicon.latency_s=0.016"]
    off = _hover(*late, "predictor.enabled=false")
    assert off["cutoff"] is not None, "the uncompensated loop should not survive 16 ms"
    on = _hover(*late)
    assert on["cutoff"] is None
    for ax, bound in PAPER_HOVER_CM.items():
        assert on["rms_cm"][ax] <= bound


@pytest.mark.parametrize("latency", [0.008, 0.010, 0.012])
def test_the_voltage_path_flies_the_paper_rig_latencies(latency):
    # cut off (tilt) without compensation from 7.25 ms of transport (3 of 5 at 8 ms
    # with the shipped yaw gain; robot 1 is one of them)
    s = _hover(f"vicon.latency_s={latency}")
    assert s["cutoff"] is None
    for ax, bound in PAPER_HOVER_CM.items():
        assert s["rms_cm"][ax] <= bound
    assert _hover(f"vicon.latency_s={latency}", "predictor.enabled=false")["cutoff"] is not None


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_a_delay_30_percent_off_degrades_gracefully(scale):
    # at the default rig's latency; nearer the margin (8-12 ms of transport) the window
    # must be right to about +10 % (docs/controller.md shows the curve)
    s = _hover(f"predictor.attitude_delay_scale={1.2 * scale}",
               f"predictor.position_delay_scale={0.8 * scale}")
    assert s["cutoff"] is None
    for ax, bound in PAPER_HOVER_CM.items():
        assert s["rms_cm"][ax] <= bound


def _fly(flight: str, *sets: str) -> dict:
    cfg = load_config(overrides=["sim.seed=2", "sim.robot_seed=2", *sets])
    return fly(cfg, load_flight(flight), None, sha256=False).summary


OCCLUDED = ["vicon.occlusion=0.02", "vicon.occlusion_frames=5"]  # ~10 % of frames, in bursts


@pytest.mark.parametrize("flight", ["hover", "traj_1s"])
def test_occlusion_bursts_fly_within_the_paper(flight):
    # before the gap bridge: hover cut off (rate, a 54 rad/s yaw-rate spike after a
    # 22 ms gap), traj_1s 1.09 / 2.34 / 1.29 cm
    s = _fly(flight, *OCCLUDED)
    assert s["cutoff"] is None
    assert all(s["rms_cm"][ax] <= s["paper_rms_cm"][ax] for ax in "xyz"), s["rms_cm"]


def test_a_100_hz_camera_hovers():
    s = _fly("hover", "vicon.rate_hz=100")
    assert s["cutoff"] is None  # cut off (rate) on 5 of 5 robots uncompensated
    assert all(s["rms_cm"][ax] <= PAPER_HOVER_CM[ax] for ax in "xyz"), s["rms_cm"]


def _yaw_rate_rms(actuators: str, seed: int) -> float:
    """RMS of the estimated yaw rate over the settled hover (t > 1 s), rad/s."""
    from hil.runtime.flightlog import L_OMEGA_EST

    cfg = load_config(overrides=[f"sim.seed={seed}", f"sim.robot_seed={seed}",
                                 f"sim.actuators={actuators}"])
    rows = fly(cfg, load_flight("hover"), None, sha256=False).rows
    wz = rows[10_000:, L_OMEGA_EST + 2]
    return float((wz**2).mean() ** 0.5)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_yaw_loop_on_the_voltage_path_is_within_3x_of_ideal_actuators(seed):
    # the wrench stage's figure is the estimate's noise floor (~0.17 rad/s); the
    # voltage path used to oscillate at ~9 Hz, 1.3-3.5 rad/s (8-21x), uncompensated
    # with K_tau_z = 2e-8
    assert _yaw_rate_rms("volts", seed) <= 3.0 * _yaw_rate_rms("wrench", seed)


def test_the_1s_trajectory_at_the_paper_rigs_12_ms_is_within_the_paper():
    s = _fly("traj_1s", "vicon.latency_s=0.012")
    assert s["cutoff"] is None
    assert all(s["rms_cm"][ax] <= s["paper_rms_cm"][ax] for ax in "xyz"), s["rms_cm"]


def test_a_backends_own_output_delay_is_spanned_by_the_predictor(monkeypatch):
    """A card that shows a tick's write later (NI's hardware-timed single point: one
    period; its write-ahead queue: the queue) declares it (``output_delay_s``), and the
    rig adds it to the configured amplifier delay the predictor spans."""
    from drivers.dac.loopback import LoopbackDac
    from hil.rig.rig import Rig, with_device_delay
    from hil.runtime.predictor import LP_N_ROT, LP_N_TR

    cfg = load_config(overrides=["vicon.port=0"])
    dt = cfg["sim"]["dt_s"]
    assert with_device_delay(cfg, 0.0) is cfg
    windows = {}
    for delay in (0.0, 0.004):
        monkeypatch.setattr(LoopbackDac, "output_delay_s", lambda self, d=delay: d)
        with Rig(cfg, "none") as rig:
            rig.configure(load_flight("hover"), None, duration_s=1.0)
            assert rig.device_delay_s == delay
            windows[delay] = (int(rig.r["lp"][LP_N_ROT]), int(rig.r["lp"][LP_N_TR]))
    s_rot = cfg["predictor"]["attitude_delay_scale"]
    s_pos = cfg["predictor"]["position_delay_scale"]
    assert windows[0.004][0] - windows[0.0][0] == pytest.approx(s_rot * 0.004 / dt, abs=1)
    assert windows[0.004][1] - windows[0.0][1] == pytest.approx(s_pos * 0.004 / dt, abs=1)
    assert windows[0.004][0] > windows[0.0][0]

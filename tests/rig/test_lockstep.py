"""Lockstep flights: accuracy against Table I, determinism, config overlays; hil-sim's
log, estimates and bad input: tests/cli/test_sim.py."""

from __future__ import annotations

import pytest

from hil.core.config import ConfigError, load_config
from hil.rig.lockstep import fly, lockstep_envelope
from hil.runtime.flight import load_flight
from tests.support.configs import TABLE1_ROW1_SEEDS, seeded_config

PAPER_HOVER_1 = (0.72, 0.70, 0.15)


@pytest.mark.parametrize("seed,robot_seed", TABLE1_ROW1_SEEDS)
def test_cold_start_hover_meets_table1_row1(seed, robot_seed):
    """Default config (noise, 12 ms loop latency, offsets, drag), no prior estimates."""
    cfg = seeded_config(seed, robot_seed)
    s = fly(cfg, load_flight("hover"), None).summary
    assert s["cutoff"] is None
    for ax, bound in zip("xyz", PAPER_HOVER_1, strict=True):
        assert s["rms_cm"][ax] <= bound, (ax, s["rms_cm"])


@pytest.mark.parametrize("name", ["traj_1s", "traj_1_5s", "traj_2s"])
def test_trajectories_meet_table1(name):
    flight = load_flight(name)
    for seed in (1, 2):
        cfg = seeded_config(seed, seed)
        s = fly(cfg, flight, None).summary
        assert s["cutoff"] is None
        for ax, bound in zip("xyz", flight.paper_rms_cm, strict=True):
            assert s["rms_cm"][ax] <= bound, (name, seed, ax, s["rms_cm"])


def test_same_inputs_same_digest_and_different_seed_differs():
    flight = load_flight("hover")
    a = fly(seeded_config(1), flight, None, duration_s=1.0).summary
    b = fly(seeded_config(1), flight, None, duration_s=1.0).summary
    c = fly(seeded_config(2), flight, None, duration_s=1.0).summary
    assert a["digest"] == b["digest"]
    assert a["digest"] != c["digest"]
    est = {"thrust_offset_m_s2": 0.1, "eps_x_rad": 0.0, "eps_y_rad": 0.0,
           "torque_offset_N_m": [0.0, 0.0, 0.0]}
    d = fly(seeded_config(1), flight, est, duration_s=1.0).summary
    assert d["digest"] != a["digest"], "initial estimates are an input like the seed"


def test_config_overlay_rejects_wrong_types():
    with pytest.raises(ConfigError, match="sim.seed"):
        load_config(overrides=['sim.seed="x"'])
    with pytest.raises(ConfigError, match="robot.inertia_kg_m2"):
        load_config(overrides=["robot.inertia_kg_m2=[1.0]"])


def test_a_duration_longer_than_the_flight_holds_the_last_waypoint():
    """--duration past the flight file's end: the reference holds the last waypoint, the
    max-flight-time limit follows the duration asked for, and the RMS window says it
    was stretched over the hold."""
    from hil.core.config import load_config
    from hil.rig.assembly import flight_time_limit_s
    from hil.rig.lockstep import fly
    from hil.runtime.flight import load_flight

    cfg = load_config()
    flight = load_flight("hover")
    extra = flight.duration_s + 3.0
    res = fly(cfg, flight, None, duration_s=extra)
    s = res.summary
    assert s["cutoff"] is None, s["cutoff"]
    assert s["eval_window_s"] == [flight.eval_window_s[0], extra]
    assert flight_time_limit_s(flight, extra) == extra + 1.0
    assert flight_time_limit_s(flight, 1.0) == flight.duration_s + 1.0  # never shorter
    for ax, bound in zip("xyz", flight.paper_rms_cm, strict=True):
        assert s["rms_cm"][ax] <= bound
    short = fly(cfg, flight, None, duration_s=2.0).summary
    assert short["eval_window_s"][1] == 2.0 and short["cutoff"] is None


def test_lockstep_envelope_is_the_worst_seed_per_axis():
    cfg, flight = load_config(), load_flight("hover")
    one = [fly(load_config(overrides=[f"sim.seed={s}"]), flight, None, duration_s=2.5)
           .summary["rms_cm"] for s in (2, 3)]
    env = lockstep_envelope(cfg, flight, seeds=(2, 3), duration_s=2.5)
    assert env == {ax: max(r[ax] for r in one) for ax in "xyz"}
    assert cfg["sim"]["seed"] == 1  # the caller's config is not changed
    with pytest.raises(ValueError, match="no RMS"):  # a window the flight never reached
        lockstep_envelope(cfg, flight, seeds=(2,), duration_s=0.5)

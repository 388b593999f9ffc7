"""Flying a robot the controller does not know ([plant.truth]): lockstep flights."""

from __future__ import annotations

import pytest

from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight
from hil.runtime.flightlog import L_A_HAT


def _fly(flight: str, *sets: str):
    cfg = load_config(overrides=["sim.seed=1", "sim.robot_seed=1", *sets])
    return fly(cfg, load_flight(flight), None, sha256=False)


def test_a_heavier_robot_needs_more_thrust_and_the_adaptation_finds_it():
    g = load_config()["robot"]["gravity_m_s2"]
    nominal = _fly("hover").rows[-1, L_A_HAT]
    heavy = _fly("hover", "plant.truth.mass_scale=1.2")
    assert heavy.summary["cutoff"] is None
    # the drive's force gives 1/1.2 the acceleration: T_o_hat takes up g (1.2 - 1)
    assert heavy.rows[-1, L_A_HAT] - nominal == pytest.approx(0.2 * g, rel=0.1)


@pytest.mark.parametrize("flight", ["hover", "traj_1s"])
@pytest.mark.parametrize("robot", [1, 2, 3])
def test_robots_drawn_around_the_model_fly_within_the_paper(flight, robot):
    s = fly(load_config(overrides=[
        f"sim.seed={robot}", f"sim.robot_seed={robot}", "plant.truth.mass_draw_frac=0.1",
        "plant.truth.inertia_draw_frac=0.2", "plant.truth.thrust_lag_draw_frac=0.3"]),
        load_flight(flight), None, sha256=False).summary
    assert s["cutoff"] is None
    assert all(s["rms_cm"][ax] <= s["paper_rms_cm"][ax] for ax in "xyz"), s["rms_cm"]

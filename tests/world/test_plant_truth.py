"""The simulated robot's truth apart from the controller's model ([plant.truth])."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.plant import (
    PP_GAMMA_LAG,
    PP_J,
    PP_MASS,
    PP_THRUST_GAIN,
    plant_params,
    true_scales,
    unknowns_from_config,
)
from hil.core.config import ConfigError, load_config


def _params(*sets: str) -> np.ndarray:
    cfg = load_config(overrides=list(sets))
    return plant_params(cfg, unknowns_from_config(cfg))


def test_the_default_robot_is_the_controllers_exactly():
    cfg = load_config()
    assert true_scales(cfg) == {"mass": 1.0, "inertia": [1.0, 1.0, 1.0], "thrust_lag": 1.0}
    p = _params()
    assert p[PP_MASS] == cfg["robot"]["mass_kg"] and p[PP_THRUST_GAIN] == 1.0
    assert list(p[PP_J:PP_J + 3]) == cfg["robot"]["inertia_kg_m2"]


def test_fixed_scales_set_the_truth_and_mass_scales_the_thrust():
    p = _params("plant.truth.mass_scale=1.25", "plant.truth.inertia_scale=[1, 1, 0.7]",
                "plant.truth.thrust_lag_scale=2")
    cfg = load_config()
    assert p[PP_MASS] == pytest.approx(1.25 * cfg["robot"]["mass_kg"])
    assert p[PP_THRUST_GAIN] == pytest.approx(0.8)  # the same force, 1/1.25 the acceleration
    assert p[PP_J + 2] == pytest.approx(0.7 * cfg["robot"]["inertia_kg_m2"][2])
    assert p[PP_GAMMA_LAG] == pytest.approx(2 * cfg["robot"]["thrust_lag_per_s"])


def test_per_robot_draws_are_bounded_reproducible_and_differ_between_robots():
    sets = ["plant.truth.mass_draw_frac=0.1", "plant.truth.inertia_draw_frac=0.2",
            "plant.truth.thrust_lag_draw_frac=0.3"]
    draws = [true_scales(load_config(overrides=[*sets, f"sim.robot_seed={s}"]))
             for s in range(1, 41)]
    mass = np.array([d["mass"] for d in draws])
    inertia = np.array([d["inertia"] for d in draws])
    lag = np.array([d["thrust_lag"] for d in draws])
    assert np.all(np.abs(mass - 1) <= 0.1) and np.all(np.abs(inertia - 1) <= 0.2)
    assert np.all(np.abs(lag - 1) <= 0.3)
    assert mass.std() > 0.02 and inertia.std() > 0.05  # spread, not a constant
    assert len({round(m, 12) for m in mass}) == len(mass)
    again = true_scales(load_config(overrides=[*sets, "sim.robot_seed=7"]))
    assert again == draws[6]


def test_truth_out_of_range_is_refused():
    with pytest.raises(ConfigError, match="mass_scale"):
        load_config(overrides=["plant.truth.mass_scale=100"])

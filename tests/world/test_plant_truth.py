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


def _deriv(p: np.ndarray, pos, t: float = 0.0) -> np.ndarray:
    from firmware_sim.plant import PX_POS, plant_deriv, plant_init

    x = plant_init(np.asarray(pos, float), 0.0)
    x[PX_POS:PX_POS + 3] = pos
    dx = np.zeros_like(x)
    plant_deriv(p, x, np.zeros(4), t, dx)
    return dx


def test_the_tether_pulls_sideways_toward_its_anchor_and_hangs_its_weight():
    from firmware_sim.plant import PX_OMEGA, PX_VEL

    sets = ["plant.tether.stiffness_N_m=1.5e-4", "plant.tether.weight_N=1e-5",
            "plant.drag_N_s_m=0"]
    cfg = load_config(overrides=sets)
    p = _params(*sets)
    m, g = cfg["robot"]["mass_kg"], cfg["robot"]["gravity_m_s2"]
    dx = _deriv(p, [0.05, 0.0, 0.1])  # 5 cm beside the anchor's column, level, no thrust
    assert dx[PX_VEL] == pytest.approx(-1.5e-4 * 0.05 / m, rel=1e-9)
    assert dx[PX_VEL + 1] == pytest.approx(0.0, abs=1e-12)
    assert dx[PX_VEL + 2] == pytest.approx(-g - 1e-5 / m, rel=1e-9)
    # pulled at 5 mm above the centre of mass toward -x: it pitches the robot (about -y)
    jy = cfg["robot"]["inertia_kg_m2"][1]
    off = _deriv(_params("plant.drag_N_s_m=0"), [0.05, 0.0, 0.1])  # the same robot, no tether
    assert off[PX_VEL] == 0.0 and off[PX_VEL + 2] == pytest.approx(-g)
    assert dx[PX_OMEGA + 1] - off[PX_OMEGA + 1] == pytest.approx(
        0.005 * (-1.5e-4 * 0.05) / jy, rel=1e-6)


def test_gusts_have_the_configured_rms_and_follow_the_seed():
    from firmware_sim.plant import PX_OMEGA, PX_VEL

    sets = ["plant.gusts.force_rms_N=6e-6", "plant.gusts.torque_rms_N_m=8e-8",
            "plant.drag_N_s_m=0"]
    cfg = load_config(overrides=sets)
    p = _params(*sets)
    m, j = cfg["robot"]["mass_kg"], cfg["robot"]["inertia_kg_m2"]
    t = np.linspace(0.0, 600.0, 60_001)  # long against the slowest sine (0.3 Hz)
    still = _deriv(_params("plant.drag_N_s_m=0"), [0, 0, 0.1])  # offsets, no air
    fx = np.array([_deriv(p, [0, 0, 0.1], ti)[PX_VEL] for ti in t[::10]]) * m
    tz = (np.array([_deriv(p, [0, 0, 0.1], ti)[PX_OMEGA + 2] for ti in t[::10]])
          - still[PX_OMEGA + 2]) * j[2]
    assert np.sqrt(np.mean(fx**2)) == pytest.approx(6e-6, rel=0.15)
    assert np.sqrt(np.mean(tz**2)) == pytest.approx(8e-8, rel=0.15)
    other = _params(*sets, "sim.seed=9")
    assert not np.array_equal(other, p)  # another seed, other phases
    assert np.array_equal(_params(*sets), p)  # the same seed, the same air

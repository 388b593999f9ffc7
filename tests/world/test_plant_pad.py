"""The plant on its pad: a robot at rest stays level and in place, however long it waits.

The ground contact used to zero the velocities after each step but keep what the
torque and force offsets turned and slid inside the step (a*dt^2/2 per step), so an
idle robot rolled and yawed ~0.5 deg/s and a take-off after a minute of checks was cut
off for tilt. It must still lift off when the thrust beats gravity.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.plant import (
    PX_N,
    PX_POS,
    PX_R,
    RobotUnknowns,
    plant_init,
    plant_params,
    plant_step,
)
from hil.core.config import load_config

DT = 1e-4


def _pad(seconds: float, thrust: float, p: np.ndarray) -> np.ndarray:
    x = plant_init(np.zeros(3), 0.0)
    u = np.array([thrust, 0.0, 0.0, 0.0])
    work = np.zeros((5, PX_N))
    for k in range(int(round(seconds / DT))):
        plant_step(p, x, u, k * DT, DT, work)
    return x


def _offset_robot() -> tuple[dict, np.ndarray]:
    cfg = load_config(overrides=["plant.ground=true"])
    tmax = cfg["robot"]["torque_max_N_m"]
    # the largest offsets a drawn robot can have, on every axis, and a lateral tilt
    frac = cfg["robot"]["unknowns_draw"]["torque_offset_frac"][1]
    unknowns = RobotUnknowns(0.03, -0.03, tuple(frac * t for t in tmax), 0.5)
    return cfg, plant_params(cfg, unknowns)


def test_a_robot_left_on_its_pad_stays_level_and_in_place() -> None:
    _, p = _offset_robot()
    x = _pad(20.0, 0.0, p)  # the old contact turned it ~10 deg in this time
    assert np.array_equal(x[PX_R:PX_R + 9], np.eye(3).ravel())
    assert x[PX_POS] == 0.0 and x[PX_POS + 1] == 0.0 and x[PX_POS + 2] == 0.0


def test_it_still_lifts_off_when_the_thrust_beats_gravity() -> None:
    # no offsets: with no controller aboard, an offset robot flips once airborne
    cfg = load_config(overrides=["plant.ground=true"])
    p = plant_params(cfg, RobotUnknowns(0.0, 0.0, (0.0, 0.0, 0.0), 0.0))
    x = _pad(0.5, 1.5 * cfg["robot"]["gravity_m_s2"], p)
    assert x[PX_POS + 2] > 0.01  # airborne: the pad no longer holds it

"""A flight file flown from the floor to the floor (lockstep): the drive is cut at
touchdown, which ends the flight as planned, not as a cut-off."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.core.config import ConfigError, load_config
from hil.rig.assembly import flight_ticks
from hil.rig.lockstep import fly
from hil.runtime.flight import BIAS_SETTLE_S, load_flight
from hil.runtime.flightlog import L_POS, L_T

FLIGHT = """description = "take off to 10 cm, hover 3 s, land"
waypoints_m = [[0.0, 0.0, 0.10]]
segment_times_s = []
hover_before_s = 0.0
hover_after_s = 3.0
take_off = true
land = true
"""


def test_take_off_hover_and_land_ends_with_the_drive_cut_at_touchdown(tmp_path: Path):
    p = tmp_path / "hop.toml"
    p.write_text(FLIGHT)
    flight = load_flight(str(p))
    r = fly(load_config(), flight, None)
    s = r.summary
    assert s["start"] == "on the ground"
    assert s["cutoff"] is None, s["cutoff"]  # a touchdown is not a fault
    landed = s["landed"]
    assert landed is not None and landed["cause"] == "touchdown"
    assert landed["t_s"] == pytest.approx(flight.land_from_s, abs=0.5)
    assert landed["outputs_safe"] is True  # the world saw the drive go safe
    assert all(s["rms_cm"][ax] <= 0.72 for ax in "xy") and s["rms_cm"]["z"] <= 0.5
    z, t = r.rows[:, L_POS + 2], r.rows[:, L_T]  # the true height
    assert z[t < BIAS_SETTLE_S].max() < 1e-3  # it stood on the floor for the bias ramp


def test_a_ground_start_with_an_airborne_first_waypoint_is_refused_in_one_line():
    with pytest.raises(ConfigError, match="take_off = true"):
        flight_ticks(load_config(overrides=['sim.start="ground"']), load_flight("hover"))

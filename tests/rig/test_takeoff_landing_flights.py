"""A flight file flown from the floor to the floor (lockstep): the drive is cut at
touchdown, which ends the flight as planned, not as a cut-off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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


SIT_5S = """description = "sit on the pad 5 s (the bias ramps, then holds), climb to 10 cm"
waypoints_m = [[0.0, 0.0, 0.10]]
segment_times_s = []
hover_before_s = 5.0
hover_after_s = 1.0
take_off = true
"""


def test_the_estimates_settle_on_the_pad_instead_of_drifting(tmp_path: Path):
    """Issue #15 item 5. On a level pad the take-off's wait adapts the estimates towards
    the ones the air teaches and they stay there: nothing winds up with time on the pad
    (after 40-60 s idle T_o_hat used to reach 1.4-1.6 m/s^2 on a pad that turned the
    robot; the daemon's idle runs no controller, benchmarks/bench_daemon_idle.py). From
    no estimates (every daemon start), 5 s on the pad: no trend between the pad's two
    later halves, and the values stay (and lift off) near what 1 s in the air ends
    with; 10 s on the pad measured the same (T_o_hat -0.07..-0.10 m/s^2 against the
    air's -0.08, no trend). Why not freeze them on the pad: the pad is
    what teaches the torque offsets before the climb (0.17 cm RMS x for a first take-off
    with 0.6 s on the pad; 0.8 cm with nothing adapted below 2 mm, as reported for
    the gate of commit f95688a)."""
    from hil.runtime.flightlog import L_A_HAT, L_POS_EST, L_TAU_HAT

    p = tmp_path / "sit.toml"
    p.write_text(SIT_5S)
    flight = load_flight(str(p))
    cfg = load_config()
    r = fly(cfg, flight, None)
    assert r.summary["cutoff"] is None, r.summary["cutoff"]
    rows, t = r.rows, r.rows[:, L_T]
    up = np.flatnonzero(rows[:, L_POS_EST + 2] > 0.002)
    assert up.size and t[up[0]] == pytest.approx(flight.hover_before_s + 0.2, abs=0.1)
    lift = int(up[0])
    est = np.hstack([rows[:, L_A_HAT:L_A_HAT + 3], rows[:, L_TAU_HAT:L_TAU_HAT + 3]])
    a = cfg["adaptation"]
    bound = np.array([a["thrust_offset_bound_m_s2"], a["eps_bound_rad"], a["eps_bound_rad"],
                      *a["torque_offset_bound_N_m"]])
    pad = np.arange(len(t)) <= lift
    early = pad & (t >= 1.5) & (t < 3.25)
    late = pad & (t >= 3.25) & (t < flight.hover_before_s)
    assert early.sum() > 15_000 and late.sum() > 15_000
    # no trend with time on the pad: the later half's mean is the earlier half's
    trend = np.abs(est[late].mean(axis=0) - est[early].mean(axis=0))
    assert np.all(trend < 0.03 * bound), (trend / bound).round(3)
    # and the pad's values stay near what the air ends with (T_o_hat and tau_hat
    # fluctuate on the pad by ~0.01 and ~0.1 of their bounds, eps converges)
    air_end = est[-1]
    dev = np.abs(est[late] - air_end).max(axis=0)
    assert np.all(dev < 0.2 * bound), (dev / bound).round(3)
    assert np.any(est[lift] != 0.0)  # the pad did teach something
    assert np.all(np.abs(est[lift] - air_end) < 0.1 * bound), \
        (np.abs(est[lift] - air_end) / bound).round(3)

"""Frame conversion z-up world (x fwd, y left, z up) ↔ MAVLink NED/FRD, checked with matrices."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.daemon.mavlink_endpoint import attitude_to_ned, position_to_ned, rates_to_frd
from hil.daemon.missions import MissionItem, flight_table, ned_to_zup
from hil.daemon.params import PARAMS
from tests.support.configs import missing

T = np.diag([1.0, -1.0, -1.0])  # z-up world/body  ->  NED world / FRD body


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


angle = st.floats(-1.4, 1.4)


@settings(max_examples=200, deadline=None)
@given(angle, angle, angle)
def test_attitude_matches_matrix_conjugation(roll: float, pitch: float, yaw: float) -> None:
    r_ned = T @ _rot(roll, pitch, yaw) @ T
    np.testing.assert_allclose(_rot(*attitude_to_ned((roll, pitch, yaw))), r_ned, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=3))
def test_vectors_and_rates(v: list[float]) -> None:
    np.testing.assert_allclose(position_to_ned(v), T @ np.array(v))
    np.testing.assert_allclose(rates_to_frd(v), T @ np.array(v))
    np.testing.assert_allclose(ned_to_zup(*position_to_ned(v)), v)


def test_up_is_negative_down() -> None:
    assert position_to_ned((0.01, 0.02, 0.10)) == (0.01, -0.02, -0.10)


def test_mission_table_from_items() -> None:
    vals = {"MIS_SPEED": 0.2, "MIS_SEG_MIN_S": 0.3, "MIS_HOVER_S": 1.0}
    items = [MissionItem(0, 1, 16, 2.0, 0, 0, 0, 0.0, 0.0, -0.1),
             MissionItem(1, 1, 178, 0, 0.1, 0, 0, 0, 0, 0),  # DO_CHANGE_SPEED 0.1 m/s
             MissionItem(2, 1, 16, 0.0, 0, 0, 0, 0.0, -0.05, -0.1)]
    t = flight_table(items, vals.__getitem__)
    assert t["waypoints_m"] == [[0.0, -0.0, 0.1], [0.0, 0.05, 0.1]]
    assert t["segment_times_s"] == [0.5]  # 5 cm at 0.1 m/s
    assert t["hover_before_s"] == 2.0 and t["hover_after_s"] == 1.0


def test_param_names_fit_mavlink() -> None:
    names = [p.name for p in PARAMS]
    assert len(set(names)) == len(names)
    assert all(len(n) <= 16 and n.isascii() for n in names)
    from hil.daemon import params as P

    shipped = P.initial_values(None)  # the table has no values: the shipped config's
    assert all(p.lo <= shipped[p.name] <= p.hi for p in PARAMS)


def test_param_table_matches_config_and_saves_as_overlay(tmp_path: Path) -> None:
    from hil.core.config import load_config
    from hil.daemon import params as P

    cfg = load_config()
    vals = P.initial_values(cfg)
    for p in PARAMS:
        v = cfg
        for part in p.key.split("."):
            v = v[part]
        assert vals[p.name] == (v[p.index] if p.index is not None else v), p.name
    assert vals == P.initial_values(None)  # no config: the shipped one
    from hil.core.config import ConfigError

    with pytest.raises(ConfigError, match=r"'mavlink\.land_speed_m_s'.*missing"):
        P.initial_values(missing(cfg, "mavlink.land_speed_m_s"))
    vals["SL_LAMBDA1"] = 30.0
    vals["SL_KTAU_Y"] = 5e-8
    path = P.save(tmp_path / "p.toml", vals, cfg)
    assert P.load_file(path) == vals
    # without the daemon's own [mavlink] keys it is a valid config overlay today
    text = path.read_text().split("[mavlink]")[0]
    (tmp_path / "cfg.toml").write_text(text)
    cfg2 = load_config([tmp_path / "cfg.toml"])
    assert cfg2["controller"]["single_loop"]["lambda1"] == 30.0
    assert cfg2["controller"]["single_loop"]["K_tau"] == [6e-8, 5e-8, 4e-8]

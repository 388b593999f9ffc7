"""Flight files that take off from the floor and land (``take_off``, ``land``)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.core.config import FileKeyError
from hil.runtime.flight import (
    BIAS_SETTLE_S,
    LAND_SPEED_M_S,
    LANDED_HOLD_S,
    flight_from_dict,
)


def _flight(**kw):
    base = dict(waypoints_m=[[0.0, 0.0, 0.1], [0.05, 0.0, 0.12]], segment_times_s=[1.0],
                hover_before_s=0.0, hover_after_s=1.0)
    return flight_from_dict({**base, **kw}, "t")


def test_take_off_stands_on_the_floor_while_the_bias_ramps_then_climbs_from_rest():
    f = _flight(take_off=True)
    assert f.take_off and list(f.start) == [0.0, 0.0, 0.0]
    r = f.sample(np.array([0.0, BIAS_SETTLE_S - 1e-3, BIAS_SETTLE_S + 1.0]))
    assert r[0, 0, 2] == 0.0 and r[1, 0, 2] == 0.0  # on the floor for the bias ramp
    assert r[2, 0, 2] == pytest.approx(0.1) and np.abs(r[2, 1]).max() < 1e-9  # at rest
    assert f.land_from_s is None


def test_land_hovers_first_then_descends_at_the_landing_speed_and_holds_the_floor():
    f = _flight(land=True)
    t_hover_end = 1.0 + 1.0  # the path, then the file's 1 s hover at the last waypoint
    descent = 0.12 / LAND_SPEED_M_S
    assert f.land_from_s == pytest.approx(t_hover_end + descent)
    assert f.duration_s == pytest.approx(f.land_from_s + LANDED_HOLD_S)
    t = np.linspace(0.0, f.duration_s, 4001)
    z = f.sample(t)[:, 0, 2]
    assert z.max() <= 0.12 + 1e-9 and z.min() >= -1e-9  # no overshoot through pieces
    hover = f.sample(np.array([1.5]))[0]
    assert hover[0, 2] == pytest.approx(0.12) and np.abs(hover[1]).max() < 1e-12
    assert f.sample(np.array([f.land_from_s + 0.5]))[0, 0, 2] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("bad, key", [
    (dict(take_off=True, waypoints_m=[[0.0, 0.0, 0.0]], segment_times_s=[]), "take_off"),
    (dict(land=True, waypoints_m=[[0.0, 0.0, 0.0]], segment_times_s=[]), "land"),
    (dict(land="yes"), "land"),
])
def test_nonsense_take_offs_and_landings_are_refused_naming_the_key(bad, key):
    with pytest.raises(FileKeyError, match=key):
        _flight(**bad)

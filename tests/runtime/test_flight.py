"""Flight files, their loader, the feasibility check and the flight plot."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hil.core.config import ConfigError, load_config
from hil.runtime.flight import (
    Flight,
    FlightLimits,
    InfeasibleFlight,
    check_feasible,
    feed_forward,
    flight_from_dict,
    load_flight,
    peaks,
    shipped_flights,
)
from tests.support.configs import missing

TABLE_I = {
    "hover": (0.72, 0.70, 0.15),
    "hover2": (1.25, 0.57, 0.12),
    "traj_1s": (1.24, 1.01, 0.16),
    "traj_1_5s": (0.84, 0.82, 0.13),
    "traj_2s": (0.93, 0.57, 0.10),
}
MANOEUVRE_S = {"traj_1s": 1.0, "traj_1_5s": 1.5, "traj_2s": 2.0}

GOOD = """
waypoints_m = [[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]
segment_times_s = [0.5, 0.5]
hover_before_s = 2.0
hover_after_s = 1.0
"""


def _write(tmp_path: Path, text: str, name: str = "f.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _rig_limits() -> FlightLimits:
    return FlightLimits.from_config(load_config())


def _flight(waypoints: list[list[float]], times: list[float], name: str = "t") -> Flight:
    raw = {
        "waypoints_m": waypoints,
        "segment_times_s": times,
        "hover_before_s": 1.0,
        "hover_after_s": 1.0,
    }
    return flight_from_dict(raw, name=name)


def test_shipped_set() -> None:
    assert set(shipped_flights()) == set(TABLE_I)


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_shipped_flight_loads_and_is_feasible(name: str) -> None:
    f = load_flight(name)
    assert f.name == name
    assert f.paper_rms_cm == TABLE_I[name]
    assert f.paper_row
    check_feasible(f, _rig_limits())
    t = np.linspace(0.0, f.duration_s, 2001)
    ref = f.sample(t)
    assert np.allclose(ref[0, 0], f.waypoints[0]) and np.allclose(ref[-1, 0], f.waypoints[-1])
    assert np.all(ref[0, 1:] == 0.0) and np.all(ref[-1, 1:] == 0.0)
    assert f.duration_s == pytest.approx(
        f.hover_before_s + f.segment_times_s.sum() + f.hover_after_s
    )
    assert 0.0 <= f.eval_window_s[0] < f.eval_window_s[1] <= f.duration_s


@pytest.mark.parametrize("name,point", [("hover", [0.0, 0.0, 0.10]),
                                        ("hover2", [0.03, -0.03, 0.12])])
def test_hover_flights(name: str, point: list[float]) -> None:
    f = load_flight(name)
    assert f.duration_s == pytest.approx(5.0)
    assert f.eval_window_s == (1.0, 5.0)
    assert np.allclose(f.waypoints, [point])
    ref = f.sample(np.linspace(0, 5, 101))
    assert np.allclose(ref[:, 0], point) and np.all(ref[:, 1:] == 0.0)


@pytest.mark.parametrize("name", sorted(MANOEUVRE_S))
def test_trajectory_flights(name: str) -> None:
    f = load_flight(name)
    assert f.waypoints.shape == (3, 3)
    assert f.segment_times_s.sum() == pytest.approx(MANOEUVRE_S[name])
    assert f.hover_before_s >= 1.5 and f.hover_after_s >= 1.0
    t0, t1 = f.maneuver_s
    assert t1 - t0 == pytest.approx(MANOEUVRE_S[name])
    assert f.eval_window_s == pytest.approx((t0 - 0.5, t1 + 0.5))  # Table I's window
    assert np.allclose(f.knots, t0 + np.concatenate(([0], np.cumsum(f.segment_times_s))))
    lateral = np.ptp(f.sample(np.linspace(t0, t1, 2001))[:, 0, :2], axis=0).max()
    assert 0.10 <= lateral <= 0.15
    for k, tk in enumerate(f.knots):  # waypoints hit at their times
        assert np.allclose(f.sample(np.array([tk]))[0, 0], f.waypoints[k], atol=1e-10)


def test_faster_flights_demand_more() -> None:
    p = [peaks(load_flight(n)) for n in ("traj_2s", "traj_1_5s", "traj_1s")]
    for key in ("speed_m_s", "accel_m_s2", "thrust_max_m_s2", "tilt_rad", "rate_rad_s"):
        assert p[0][key] < p[1][key] < p[2][key], key


def test_unknown_name_lists_shipped_flights() -> None:
    with pytest.raises(ConfigError) as exc:
        load_flight("traj_3s")
    msg = str(exc.value)
    assert "traj_3s" in msg
    for name in TABLE_I:
        assert name in msg


def test_load_by_path(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD, "mine.toml")
    f = load_flight(str(p))
    assert f.name == "mine" and f.source == p
    assert f.paper_rms_cm is None
    assert f.eval_window_s == pytest.approx((1.5, 3.5))
    with pytest.raises(ConfigError, match="not found"):
        load_flight(str(tmp_path / "missing.toml"))


def test_flight_is_frozen() -> None:
    f = load_flight("traj_1s")
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.duration_s = 1.0  # type: ignore[misc]


BAD = [
    ("speed_m_s = 1.0\n", "speed_m_s"),
    ("", "waypoints_m"),  # waypoints replaced below
    ("", "segment_times_s"),
    ("", "segment_times_s[1]"),
    ("", "hover_before_s"),
    ("", "waypoints_m[1]"),
    ("", "waypoints_m[2]"),
    ("", "eval_window_s"),
    ("[paper]\nrms = [1, 2, 3]\n", "paper.rms"),
    ("[paper]\nrms_cm = [1, 2]\n", "paper.rms_cm"),
    ("", "hover_after_s"),
]
EDITS = {
    1: (
        "waypoints_m = [[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]",
        "waypoints_m = [[0.0, 0.0], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]",
    ),
    2: ("segment_times_s = [0.5, 0.5]", "segment_times_s = [1.0]"),
    3: ("segment_times_s = [0.5, 0.5]", "segment_times_s = [0.5, 0.0]"),
    4: ("hover_before_s = 2.0", "hover_before_s = -1.0"),
    5: ("[0.06, 0.08, 0.12]", "[0.06, 0.20, 0.12]"),
    6: ("[0.12, 0.0, 0.10]", "[0.12, 0.0, 0.31]"),
    7: ("hover_after_s = 1.0", "hover_after_s = 1.0\neval_window_s = [1.0, 9.0]"),
    10: ("hover_after_s = 1.0", 'hover_after_s = "long"'),
}


@pytest.mark.parametrize("i", range(len(BAD)))
def test_bad_flight_file_names_the_key(tmp_path: Path, i: int) -> None:
    extra, key = BAD[i]
    text = GOOD
    if i in EDITS:
        old, new = EDITS[i]
        assert old in text
        text = text.replace(old, new)
    if i == 1:  # first waypoint malformed -> index 0
        key = "waypoints_m[0]"
    p = _write(tmp_path, text + extra)
    with pytest.raises(ConfigError) as exc:
        load_flight(str(p))
    assert exc.value.key == key
    assert f"'{key}'" in str(exc.value)
    assert str(exc.value).startswith(f"flight file {p}: key '{key}': ")  # names the file
    assert "\n" not in str(exc.value)


BOUNDS = [  # what a flight file may ask for is bounded before anything is planned
    ("segment_times_s = [0.5, 0.5]", "segment_times_s = [0.5, 1e-9]", "segment_times_s[1]"),
    ("segment_times_s = [0.5, 0.5]", "segment_times_s = [0.5, 1e9]", "segment_times_s[1]"),
    ("hover_before_s = 2.0", "hover_before_s = 1e9", "hover_before_s"),
    ("hover_after_s = 1.0", "hover_after_s = inf", "hover_after_s"),
    ("hover_after_s = 1.0", "hover_after_s = nan", "hover_after_s"),
    ("segment_times_s = [0.5, 0.5]", "segment_times_s = [0.5, true]", "segment_times_s[1]"),
    ("waypoints_m = [[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]",
     "waypoints_m = [" + ", ".join(["[0.0, 0.0, 0.1]"] * 300) + "]", "waypoints_m"),
    ("waypoints_m = [[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]",
     "waypoints_m = []", "waypoints_m"),
    ("waypoints_m = [[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]]",
     'waypoints_m = "up"', "waypoints_m"),
    ("hover_after_s = 1.0", 'hover_after_s = 1.0\ndescription = "' + "d" * 1001 + '"',
     "description"),
    ("hover_after_s = 1.0", "hover_after_s = 1.0\ndescription = 3", "description"),
]


@pytest.mark.parametrize("old, new, key", BOUNDS, ids=[k for *_, k in BOUNDS])
def test_flight_file_bounds(tmp_path: Path, old: str, new: str, key: str) -> None:
    assert old in GOOD
    p = _write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(ConfigError) as exc:
        load_flight(str(p))
    assert exc.value.key == key and str(p) in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)


def test_a_short_segment_is_sampled_by_the_feasibility_check() -> None:
    """Issue #16: a 5 cm move in a 1 ns segment passed (the millisecond grid stepped over
    it). Segments are now >= 1 ms by the file's rule, and each is sampled 65 times."""
    f = _flight([[0.0, 0.0, 0.10], [0.05, 0.0, 0.10]], [1e-3])
    with pytest.raises(InfeasibleFlight) as exc:
        check_feasible(f, _rig_limits())
    assert exc.value.limit == "thrust_max_m_s2" and exc.value.value > 1e4


def test_missing_required_key(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD.replace("hover_after_s = 1.0", ""))
    with pytest.raises(ConfigError, match="hover_after_s"):
        load_flight(str(p))


def test_bad_toml_is_one_line(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD + "oops = [\n")
    with pytest.raises(ConfigError) as exc:
        load_flight(str(p))
    assert "\n" not in str(exc.value)


# --------------------------------------------------------------------------- feasibility


def test_same_waypoints_in_a_tenth_of_a_second_are_refused() -> None:
    f = _flight([[0.0, 0.0, 0.10], [0.06, 0.08, 0.12], [0.12, 0.0, 0.10]], [0.05, 0.05])
    with pytest.raises(InfeasibleFlight) as exc:
        check_feasible(f, _rig_limits())
    e = exc.value
    assert isinstance(e, ConfigError)
    assert e.limit == "thrust_max_m_s2" and "thrust_max_m_s2" in str(e)
    t0, t1 = f.maneuver_s
    assert t0 < e.t_first <= e.t_peak <= t1  # at rest at t0: not yet exceeded
    assert e.value > 15.7 and f"t = {e.t_peak:.3f} s" in str(e)


def test_feasibility_names_each_limit() -> None:
    f = load_flight("traj_1s")
    p = peaks(f)
    base = _rig_limits()
    cases = [
        (dataclasses.replace(base, tilt_max_rad=0.5 * p["tilt_rad"]), "tilt_max_rad"),
        (dataclasses.replace(base, rate_max_rad_s=0.5 * p["rate_rad_s"]), "rate_max_rad_s"),
        (
            dataclasses.replace(base, torque_max_N_m=(0.5 * p["torque_xy_N_m"],) * 2 + (1.0,)),
            "torque_max_N_m (x/y)",
        ),
        (
            dataclasses.replace(base, thrust_max_m_s2=0.5 * (9.81 + p["thrust_max_m_s2"])),
            "thrust_max_m_s2",
        ),
        (
            dataclasses.replace(base, thrust_min_m_s2=0.5 * (9.81 + p["thrust_min_m_s2"])),
            "thrust_min_m_s2",
        ),
        (
            dataclasses.replace(base, volume_m=((-0.15, 0.10), (-0.15, 0.15), (0.0, 0.3))),
            "tracking volume (x)",
        ),
    ]
    for limits, name in cases:
        with pytest.raises(InfeasibleFlight) as exc:
            check_feasible(f, limits)
        assert exc.value.limit == name, str(exc.value)
        t0, t1 = f.maneuver_s
        assert t0 < exc.value.t_first <= t1


def test_fast_drop_needs_less_than_the_thrust_floor() -> None:
    f = _flight([[0.0, 0.0, 0.25], [0.0, 0.0, 0.05]], [0.25])
    limits = dataclasses.replace(_rig_limits(), thrust_max_m_s2=1e3)
    with pytest.raises(InfeasibleFlight) as exc:
        check_feasible(f, limits)
    assert exc.value.limit == "thrust_min_m_s2"
    t0, t1 = f.maneuver_s
    assert t0 <= exc.value.t_peak <= 0.5 * (t0 + t1)  # the drop's start accelerates down


def test_feed_forward_matches_closed_forms() -> None:
    f = load_flight("traj_1s")
    ff = feed_forward(f, FlightLimits.shipped())
    ref = f.sample(ff.t)
    a = ref[:, 2] + np.array([0, 0, 9.81])
    assert np.allclose(ff.thrust, np.linalg.norm(a, axis=1))
    cos = a[:, 2] / np.linalg.norm(a, axis=1)
    assert np.allclose(np.cos(ff.tilt), cos)
    # the angular rate is the rate of turn of the thrust direction: finite differences
    z = a / np.linalg.norm(a, axis=1)[:, None]
    dz = np.gradient(z, ff.t, axis=0)
    inner = slice(5, -5)
    assert np.allclose(ff.rate[inner], np.linalg.norm(dz, axis=1)[inner], atol=1e-2)
    omega = np.cross(z, dz)
    domega = np.gradient(omega, ff.t, axis=0)
    want = 1.42e-9 * np.linalg.norm(domega, axis=1)
    # the 5th derivative jumps at the knots, which spoils the FD there only
    away = np.min(np.abs(ff.t[:, None] - f.knots[None, :]), axis=1) > 2.5e-3
    assert np.allclose(ff.torque_xy[away], want[away], atol=2e-3 * want.max())


def test_limits_from_config() -> None:
    cfg = load_config()
    lim = FlightLimits.from_config(cfg)
    assert lim.thrust_max_m_s2 == cfg["robot"]["thrust_max_m_s2"]
    assert lim.torque_max_N_m == tuple(cfg["robot"]["torque_max_N_m"])
    assert lim.inertia_kg_m2 == tuple(cfg["robot"]["inertia_kg_m2"])
    assert lim.thrust_min_m_s2 == cfg["controller"]["gamma_floor_m_s2"]


# --------------------------------------------------------------------------- plot


@pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None, reason="plot extra missing")
def test_plot_writes_png(tmp_path: Path) -> None:
    from hil.tools.plot import plot_flight

    f = load_flight("traj_1_5s")
    t = np.linspace(0.0, f.duration_s, 900)
    ref = f.sample(t)[:, 0]
    pos = ref + 0.002 * np.sin(7.0 * t)[:, None]
    out = plot_flight(t, pos, ref, tmp_path / "sub" / "fig.png", title="1.5 s", window=(1.5, 4))
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    with pytest.raises(ValueError):
        plot_flight(t, pos[:, :2], ref, tmp_path / "bad.png")


def test_limits_from_config_names_a_missing_key() -> None:
    with pytest.raises(ConfigError, match=r"'limits\.tilt_max_rad'.*missing"):
        FlightLimits.from_config(missing(load_config(), "limits.tilt_max_rad"))
    with pytest.raises(ConfigError, match=r"'safety'.*missing"):
        FlightLimits.from_config(missing(load_config(), "safety"))
    assert FlightLimits.shipped() == FlightLimits.from_config(load_config())


def test_limits_from_config_sections() -> None:
    cfg = load_config().replace({
        "limits.tilt_max_rad": 0.2, "limits.rate_max_rad_s": 3.0,
        "safety.volume_min_m": [-0.1, -0.1, 0.0], "safety.volume_max_m": [0.1, 0.1, 0.2]})
    lim = FlightLimits.from_config(cfg)
    assert lim.tilt_max_rad == 0.2 and lim.rate_max_rad_s == 3.0
    assert lim.volume_m == ((-0.1, 0.1), (-0.1, 0.1), (0.0, 0.2))
    with pytest.raises(InfeasibleFlight) as exc:  # traj_1s goes 12 cm in x
        check_feasible(load_flight("traj_1s"), lim)
    assert exc.value.limit == "tracking volume (x)"


FLIGHT_FUZZ = 400  # seeded; ~4 s here
FLIGHT_FUZZ_S = 30.0


def test_fuzzed_flight_files_are_refused_in_one_line_or_load_valid(tmp_path: Path) -> None:
    """Issue #16, deliver 5: damaged flight files (the shipped ones and GOOD, with hostile
    values and garbled lines) are refused with one ConfigError line naming the file, or
    load as a flight whose every number is finite and within the file's bounds, which
    the feasibility check then passes or refuses (InfeasibleFlight); nothing else."""
    from hil.runtime import flight as F
    from tests.support import fuzz

    texts = [GOOD, *(p.read_text() for p in sorted(F.FLIGHT_DIR.glob("*.toml")))]
    limits = _rig_limits()
    rng = np.random.default_rng(1616)
    p = tmp_path / "fuzz.toml"
    refused = loaded = 0
    for i in fuzz.cases(FLIGHT_FUZZ, FLIGHT_FUZZ_S):
        p.write_text(fuzz.mutate_text(rng, texts[i % len(texts)]))
        try:
            f = load_flight(str(p))
        except ConfigError as e:
            assert "\n" not in str(e) and str(p) in str(e), (i, str(e))
            refused += 1
            continue
        loaded += 1
        assert 1 <= len(f.waypoints) <= F.MAX_WAYPOINTS
        for a in (f.waypoints, f.segment_times_s, f.coef, f.knots):
            assert np.all(np.isfinite(a)), i
        assert 0 < f.duration_s <= 2 * F.HOVER_MAX_S + F.SEGMENT_S[1] * F.MAX_WAYPOINTS
        assert 0 <= f.eval_window_s[0] < f.eval_window_s[1] <= f.duration_s + 1e-9
        try:
            check_feasible(f, limits)
        except InfeasibleFlight as e:
            assert "\n" not in str(e)
    assert refused > 50 and loaded > 20, (refused, loaded)

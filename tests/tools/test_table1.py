"""Table I runner: the JSON shape, the single-loop meets every paper cell, the printout.

One seed of all five rows for both controllers (~10 flights, ~1.5 s after warm-up).
"""

from __future__ import annotations

import json

import pytest

from hil.tools.table1 import AXES, CONTROLLERS, PAPER_FLIGHTS, aggregate, format_table, run_table1
from tests.support.configs import cascaded_config


@pytest.fixture(scope="module")
def table(dispatching: None) -> tuple[dict, list[str]]:
    msgs: list[str] = []
    result = run_table1(cascaded_config(), seeds=1, progress=msgs.append)
    return result, msgs


def test_json_shape(table: tuple[dict, list[str]]) -> None:
    result, _ = table
    back = json.loads(json.dumps(result, allow_nan=False))  # strict JSON, no NaN
    rows = back["rows"]
    assert [(r["flight"], r["controller"]) for r in rows] == [
        (f, c) for f in PAPER_FLIGHTS for c in CONTROLLERS]
    for row_index, r in enumerate(rows):
        for key in ("rms_cm", "rms_cm_std", "rms_cm_max", "rms_cm_p95", "paper_rms_cm"):
            assert set(r[key]) == set(AXES), key
        assert r["seeds"] == 1 and r["cutoffs"] == 0
        assert isinstance(r["meets_paper"], bool)
        assert isinstance(r["every_robot_meets_paper"], bool)
        assert [v["robot_seed"] for v in r["robots"]] == [p["robot_seed"] for p in r["per_seed"]]
        # each seed its own robot; each paper row its own noise (a different flight)
        assert [p["seed"] for p in r["per_seed"]] == [100 * (row_index // len(CONTROLLERS)) + 1]
        assert [p["robot_seed"] for p in r["per_seed"]] == [1]
    assert back["wall_s"] > 0
    assert set(back["cascaded_gains"]) == {"Kp", "Kd", "K_att", "tilt_max_rad"}


def test_single_loop_meets_every_paper_cell(table: tuple[dict, list[str]]) -> None:
    result, _ = table
    for r in result["rows"]:
        if r["controller"] == "single_loop":
            assert r["meets_paper"], r
            assert all(r["rms_cm"][ax] <= r["paper_rms_cm"][ax] for ax in AXES)


def test_controllers_fly_different_flights(table: tuple[dict, list[str]]) -> None:
    """Same robot, noise and reference, different controller: the logs must differ."""
    result, _ = table
    by = {(r["flight"], r["controller"]): r["per_seed"][0]["digest"] for r in result["rows"]}
    for f in PAPER_FLIGHTS:
        assert by[(f, "single_loop")] != by[(f, "cascaded")]


def test_progress_and_table_text(table: tuple[dict, list[str]]) -> None:
    result, msgs = table
    assert len(msgs) == len(PAPER_FLIGHTS) * len(CONTROLLERS)
    assert msgs[0] == "[1/10] hover single_loop seed 1 ..."
    assert msgs[-1] == "[10/10] traj_2s cascaded seed 1 ..."
    text = format_table(result)
    lines = text.splitlines()
    for f in PAPER_FLIGHTS:
        for c in CONTROLLERS:
            assert sum(ln.split()[:2] == [f, c] for ln in lines) == 1, (f, c)
    assert "(0.72)" in text and "(1.24)" in text  # the paper's cells sit beside ours


def test_aggregate_counts_cutoffs_and_spread() -> None:
    per = [{"rms_cm": {"x": 1.0, "y": 2.0, "z": 0.1}, "cutoff": None},
           {"rms_cm": {"x": 3.0, "y": 2.0, "z": 0.3}, "cutoff": None},
           {"rms_cm": {"x": float("nan"), "y": 9.0, "z": 9.0}, "cutoff": {"cause": "tilt"}}]
    agg = aggregate(per)
    assert agg["cutoffs"] == 1
    assert agg["rms_cm"] == {"x": 2.0, "y": 2.0, "z": pytest.approx(0.2)}
    assert agg["rms_cm_std"]["x"] == 1.0 and agg["rms_cm_std"]["y"] == 0.0
    assert agg["rms_cm_max"]["x"] == 3.0
    none = aggregate(per[2:])
    assert none["rms_cm"]["x"] is None and none["cutoffs"] == 1


def test_each_robot_is_judged_against_every_cell_and_named_when_it_fails() -> None:
    """Deliver 1 of issue #27: a mean within the paper hides no robot outside it."""
    from hil.tools.table1 import robot_verdicts

    paper = {"x": 1.24, "y": 1.01, "z": 0.16}
    per = [{"seed": 1, "robot_seed": 1, "rms_cm": {"x": 1.30, "y": 0.90, "z": 0.10},
            "cutoff": None},
           {"seed": 2, "robot_seed": 2, "rms_cm": {"x": 0.90, "y": 0.80, "z": 0.10},
            "cutoff": None},
           {"seed": 3, "robot_seed": 3, "rms_cm": {"x": 1.00, "y": 1.02, "z": 0.17},
            "cutoff": None},
           {"seed": 4, "robot_seed": 4, "rms_cm": {"x": float("nan"), "y": 0.1, "z": 0.1},
            "cutoff": {"cause": "rate"}}]
    v = robot_verdicts(per, paper)
    assert [r["fails"] for r in v] == [["x"], [], ["y", "z"], ["cut-off rate"]]
    agg = aggregate(per[:3])
    assert agg["rms_cm"]["x"] < paper["x"]  # the mean meets X while robot 1 does not
    assert agg["rms_cm_p95"]["x"] == pytest.approx(1.27)  # numpy's linear p95 of 3
    row = {"flight": "traj_1s", "controller": "single_loop", **agg, "paper_rms_cm": paper,
           "meets_paper": False, "robots": v[:3]}
    text = format_table({"rows": [row], "seeds": 3, "wall_s": 1.0})
    assert "1/3" in text and "robot 1 exceeds x" in text and "robot 3 exceeds y, z" in text


def test_rejects_zero_seeds() -> None:
    with pytest.raises(ValueError, match="seeds"):
        run_table1(cascaded_config(), seeds=0, progress=None)

"""Lockstep flights: accuracy against Table I, determinism, the log, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.cli.sim import main as sim_main
from hil.core.config import ConfigError, load_config
from hil.rig.lockstep import fly
from hil.runtime import flightlog
from hil.runtime.flight import load_flight

PAPER_HOVER_1 = (0.72, 0.70, 0.15)


@pytest.mark.parametrize("seed,robot_seed", [(1, 0), (2, 1), (3, 2), (4, 5), (5, 9)])
def test_cold_start_hover_meets_table1_row1(seed, robot_seed):
    """Default config (noise, 12 ms loop latency, offsets, drag), no prior estimates."""
    cfg = load_config(overrides=[f"sim.seed={seed}", f"sim.robot_seed={robot_seed}"])
    s = fly(cfg, load_flight("hover"), None).summary
    assert s["cutoff"] is None
    for ax, bound in zip("xyz", PAPER_HOVER_1, strict=True):
        assert s["rms_cm"][ax] <= bound, (ax, s["rms_cm"])


@pytest.mark.parametrize("name", ["traj_1s", "traj_1_5s", "traj_2s"])
def test_trajectories_meet_table1(name):
    flight = load_flight(name)
    for seed in (1, 2):
        cfg = load_config(overrides=[f"sim.seed={seed}", f"sim.robot_seed={seed}"])
        s = fly(cfg, flight, None).summary
        assert s["cutoff"] is None
        for ax, bound in zip("xyz", flight.paper_rms_cm, strict=True):
            assert s["rms_cm"][ax] <= bound, (name, seed, ax, s["rms_cm"])


def test_same_inputs_same_digest_and_different_seed_differs():
    flight = load_flight("hover")
    a = fly(load_config(overrides=["sim.seed=1"]), flight, None, duration_s=1.0).summary
    b = fly(load_config(overrides=["sim.seed=1"]), flight, None, duration_s=1.0).summary
    c = fly(load_config(overrides=["sim.seed=2"]), flight, None, duration_s=1.0).summary
    assert a["digest"] == b["digest"]
    assert a["digest"] != c["digest"]
    est = {"thrust_offset_m_s2": 0.1, "eps_x_rad": 0.0, "eps_y_rad": 0.0,
           "torque_offset_N_m": [0.0, 0.0, 0.0]}
    d = fly(load_config(overrides=["sim.seed=1"]), flight, est, duration_s=1.0).summary
    assert d["digest"] != a["digest"], "initial estimates are an input like the seed"


def test_log_is_one_numpy_call_and_complete(tmp_path):
    out = tmp_path / "f.npy"
    js = tmp_path / "f.json"
    rc = sim_main(["--flight", "hover", "--duration", "0.5", "--estimates", "none", "--log",
                   str(out), "--json", str(js), "--quiet"])
    assert rc == 0
    log = np.load(out)
    assert log.dtype == flightlog.LOG_DTYPE
    assert len(log) == 5000
    assert np.allclose(np.diff(log["t"]), 1e-4)
    s = json.loads(js.read_text())
    for key in ("rms_cm", "max_err_cm", "cutoff", "sim_s", "wall_s", "rtf", "jit_s", "digest",
                "estimates", "truth"):
        assert key in s
    assert s["digest"] == flightlog.digest(np.ascontiguousarray(log).view(np.float64)
                                           .reshape(len(log), -1))


def test_estimates_persist_between_flights(tmp_path):
    store = tmp_path / "est.json"
    assert sim_main(["--duration", "2", "--estimates", str(store), "--quiet"]) == 0
    saved = json.loads(store.read_text())["robobee-1"]
    assert saved["torque_offset_N_m"] != [0.0, 0.0, 0.0]
    js = tmp_path / "second.json"
    assert sim_main(["--duration", "0.2", "--estimates", str(store), "--json", str(js),
                     "--quiet"]) == 0
    assert json.loads(js.read_text())["initial_estimates"] == saved


def test_estimates_none_saves_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_STATE_DIR", str(tmp_path))
    assert sim_main(["--duration", "0.2", "--estimates", "none", "--quiet"]) == 0
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("args,key", [
    (["--flight", "nope"], "flight"),
    (["--set", "robot.mass_kg=-1"], "robot.mass_kg"),
    (["--set", "robot.inertia_kg_m2=[0.0,1e-9,1e-9]"], "robot.inertia_kg_m2[0]"),
    (["--set", "robot.massss=1"], "robot.massss"),
    (["--set", "vicon.loss=2"], "vicon.loss"),
    (["--duration", "-1"], "--duration"),
])
def test_bad_input_fails_with_one_line_naming_the_key(args, key, capsys):
    rc = sim_main(args + ["--estimates", "none"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and key in err, err


def test_config_overlay_rejects_wrong_types():
    with pytest.raises(ConfigError, match="sim.seed"):
        load_config(overrides=['sim.seed="x"'])
    with pytest.raises(ConfigError, match="robot.inertia_kg_m2"):
        load_config(overrides=["robot.inertia_kg_m2=[1.0]"])


def test_cli_entry_point_help():
    out = subprocess.run([sys.executable, "-m", "hil.cli.sim", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--estimates" in out.stdout and "--flight" in out.stdout


def test_a_duration_longer_than_the_flight_holds_the_last_waypoint():
    """--duration past the flight file's end: the reference holds the last waypoint, the
    max-flight-time limit follows the duration asked for, and the RMS window says it
    was stretched over the hold."""
    from hil.core.config import load_config
    from hil.rig.assembly import flight_time_limit_s
    from hil.rig.lockstep import fly
    from hil.runtime.flight import load_flight

    cfg = load_config()
    flight = load_flight("hover")
    extra = flight.duration_s + 3.0
    res = fly(cfg, flight, None, duration_s=extra)
    s = res.summary
    assert s["cutoff"] is None, s["cutoff"]
    assert s["eval_window_s"] == [flight.eval_window_s[0], extra]
    assert flight_time_limit_s(flight, extra) == extra + 1.0
    assert flight_time_limit_s(flight, 1.0) == flight.duration_s + 1.0  # never shorter
    for ax, bound in zip("xyz", flight.paper_rms_cm, strict=True):
        assert s["rms_cm"][ax] <= bound
    short = fly(cfg, flight, None, duration_s=2.0).summary
    assert short["eval_window_s"][1] == 2.0 and short["cutoff"] is None

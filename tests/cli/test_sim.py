"""hil-sim: the log and the JSON summary it writes, estimates kept between flights,
one-line errors naming the key or the spec, injected faults and the CAN backend from
the command line, the entry point's --help."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.cli.sim import main as sim_main
from hil.rig.lockstep import fly
from hil.runtime import flightlog
from hil.runtime.flight import load_flight
from hil.runtime.safety import CAUSE_NAMES
from tests.support.configs import seeded_config


# ---- the log, the summary, estimates, bad input ------------------------------------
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


@pytest.mark.rt
def test_cli_entry_point_help():
    out = subprocess.run([sys.executable, "-m", "hil.cli.sim", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--estimates" in out.stdout and "--flight" in out.stdout


# ---- --inject (the fault classes themselves: tests/rig/test_fault_injection.py) ----
def test_log_of_a_cut_off_flight_is_readable_with_one_numpy_call(tmp_path):
    out = tmp_path / "cut.npy"
    rc = sim_main(["--duration", "1.5", "--estimates", "none", "--inject", "sigterm@1.0",
                   "--log", str(out), "--quiet"])
    assert rc == 1  # ended in a cut-off
    log = np.load(out)
    assert log["cutoff"][-1] == CAUSE_NAMES.index("kill")


@pytest.mark.parametrize("spec", ["warp@1.0", "stall", "stall@x", "teleport@1:offset=1,2",
                                  "tilt@-1"])
def test_bad_inject_specs_fail_with_one_line(spec, capsys):
    assert sim_main(["--inject", spec, "--estimates", "none"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "inject" in err


# ---- --dac can (flights through the board: tests/rig/test_can_flight.py) ----------
def test_sim_cli_through_can_is_deterministic(tmp_path):
    digests = []
    for i in range(2):
        js = tmp_path / f"s{i}.json"
        rc = sim_main(["--flight", "hover", "--dac", "can", "--duration", "0.5", "--seed", "1",
                       "--estimates", "none", "--json", str(js), "--quiet"])
        assert rc == 0
        s = json.loads(js.read_text())
        assert s["dac"] == "can" and s["cutoff"] is None
        d, b = s["can"]["driver"], s["can"]["board"]
        assert d["error"] == [] and d["sent"] == 500  # one SETPOINT per ms
        assert b["rx_ok"] >= 499 and sum(b["rejects"].values()) == 0
        assert b["watchdog_trips"] == 0 and b["state"] == "armed"
        digests.append(s["digest"])
    assert digests[0] == digests[1]
    lb = fly(seeded_config(1), load_flight("hover"), None,
             duration_s=0.5).summary
    assert lb["digest"] != digests[0]  # the board's waveform is not the loopback one


def test_json_is_strict_json_with_null_for_what_has_no_value(tmp_path):
    """A flight too short for its evaluation window has no RMS: null, not bare NaN
    (which jq, browsers and strict parsers refuse)."""
    import json as _json

    from hil.cli.sim import main as sim_main

    out = tmp_path / "s.json"
    assert sim_main(["--flight", "hover", "--duration", "0.3", "--estimates", "none",
                     "--quiet", "--json", str(out)]) == 0

    def refuse(name):
        raise AssertionError(f"non-JSON constant {name} in the output")

    s = _json.loads(out.read_text(), parse_constant=refuse)
    assert s["rms_cm"] == {"x": None, "y": None, "z": None}

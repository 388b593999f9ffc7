"""The estimates store is checked whole on load, before a flight: one line naming the
file and the key for anything that is not four finite estimates of the right length
within the config schema's range of the same quantity (issue #16)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.tools import estimates_store as E

GOOD = {"thrust_offset_m_s2": 0.3, "eps_x_rad": -0.02, "eps_y_rad": 0.02,
        "torque_offset_N_m": [2e-7, -1e-7, 5e-8]}


def _with(**edit: object) -> dict:
    return {"robobee-1": {**GOOD, **edit}}


BAD = [
    ("[1, 2]", "", "JSON object"),
    ('{"robobee-1": 3}', "robobee-1", "table of estimates"),
    ("{", "", "not valid JSON"),
    ("\xff\xfe", "", "not valid JSON"),
    ("[" * 100_000 + "]" * 100_000, "", "not valid JSON"),
    (json.dumps(_with(torque_offset_N_m=[0, 0])), "robobee-1.torque_offset_N_m", "list of 3"),
    (json.dumps(_with(torque_offset_N_m=0.1)), "robobee-1.torque_offset_N_m", "list of 3"),
    (json.dumps(_with(thrust_offset_m_s2=float("nan"))), "robobee-1.thrust_offset_m_s2",
     "finite"),
    (json.dumps(_with(thrust_offset_m_s2=True)), "robobee-1.thrust_offset_m_s2", "number"),
    (json.dumps(_with(thrust_offset_m_s2="0.3")), "robobee-1.thrust_offset_m_s2", "number"),
    (json.dumps(_with(eps_x_rad=9.0)), "robobee-1.eps_x_rad", "[-0.5, 0.5]"),
    (json.dumps(_with(eps_y_rad=1e308)), "robobee-1.eps_y_rad", "[-0.5, 0.5]"),
    (json.dumps(_with(torque_offset_N_m=[0, 0, 1e9])), "robobee-1.torque_offset_N_m[2]",
     "[-1, 1]"),
    (json.dumps(_with(extra=1)), "robobee-1.extra", "unknown key"),
    (json.dumps({"robobee-1": {k: v for k, v in GOOD.items() if k != "eps_x_rad"}}),
     "robobee-1.eps_x_rad", "missing"),
    (json.dumps({"robobee-1": GOOD, "other": {**GOOD, "eps_x_rad": 2.0}}), "other.eps_x_rad",
     "[-0.5, 0.5]"),  # another robot's bad entry: the file is refused whole
    (json.dumps({"": GOOD}), "", "robot name"),
]


@pytest.mark.parametrize("text, key, says", BAD, ids=[f"{k or 'file'}:{s}" for _, k, s in BAD])
def test_a_bad_estimates_file_is_one_line_naming_file_and_key(
        tmp_path: Path, text: str, key: str, says: str) -> None:
    p = tmp_path / "estimates.json"
    p.write_text(text, encoding="latin-1" if "\xff" in text else "utf-8")
    with pytest.raises(E.EstimatesFileError) as e:
        E.load(p, "robobee-1")
    msg = str(e.value)
    assert msg.startswith(f"estimates file {p}: ") and says in msg and "\n" not in msg, msg
    assert e.value.key == key


def test_a_good_store_round_trips_and_an_absent_robot_is_none(tmp_path: Path) -> None:
    p = tmp_path / "e.json"
    E.save(p, "robobee-1", GOOD)
    E.save(p, "robobee-2", {**GOOD, "eps_x_rad": 0.01})
    assert E.load(p, "robobee-1") == GOOD
    assert E.load(p, "robobee-2")["eps_x_rad"] == 0.01
    assert E.load(p, "nobody") is None and E.load(tmp_path / "none.json", "robobee-1") is None
    with pytest.raises(E.EstimatesFileError, match="not a regular file"):
        E.load(tmp_path, "robobee-1")
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (E.MAX_BYTES + 1))
    with pytest.raises(E.EstimatesFileError,
                       match="bytes is larger than the 1048576-byte cap on estimates files"):
        E.load(big, "robobee-1")


EST_FUZZ = 1500  # seeded; ~1 s here
EST_FUZZ_S = 20.0


def test_fuzzed_estimates_files_are_refused_in_one_line_or_load_valid(tmp_path: Path) -> None:
    """Damaged stores (hostile values and garbled lines in the JSON, and damaged bytes)
    are refused with one line naming the file, or load as four finite estimates of the
    right lengths within the schema's ranges; never any other exception."""
    from hil.core.config import check_key
    from tests.support import fuzz

    good = json.dumps({"robobee-1": GOOD, "robobee-2": {**GOOD, "eps_x_rad": 0.01}},
                      indent=1)
    rng = np.random.default_rng(16)
    p = tmp_path / "estimates.json"
    refused = loaded = 0
    for i in fuzz.cases(EST_FUZZ, EST_FUZZ_S):
        if i % 3:
            p.write_text(fuzz.mutate_text(rng, good))
        else:
            p.write_bytes(fuzz.mutate_bytes(rng, good.encode()))
        try:
            est = E.load(p, "robobee-1")
        except E.EstimatesFileError as e:
            assert str(e).startswith(f"estimates file {p}: ") and "\n" not in str(e), str(e)
            refused += 1
            continue
        loaded += 1
        if est is None:
            continue
        assert sorted(est) == sorted(GOOD)
        for key, rule in (("thrust_offset_m_s2", "robot.unknowns.thrust_offset_m_s2"),
                          ("eps_x_rad", "robot.unknowns.eps_x_rad"),
                          ("eps_y_rad", "robot.unknowns.eps_y_rad"),
                          ("torque_offset_N_m", "robot.unknowns.torque_offset_N_m")):
            check_key(rule, est[key])  # raises if out of range or not a number
        assert len(est["torque_offset_N_m"]) == 3
    assert refused > 100 and loaded > 20, (refused, loaded)

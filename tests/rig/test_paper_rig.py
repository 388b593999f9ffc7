"""The shipped paper rig (configs/rigs/paper-rig.toml) flies Table I's hover within the
paper's errors, and the uncompensated loop cannot fly it (lockstep, robot 1)."""

from __future__ import annotations

import configs
from hil.core.config import load_config
from hil.rig.lockstep import fly
from hil.runtime.flight import load_flight

RIG = configs.path("rigs", "paper-rig.toml")


def _hover(*sets: str) -> dict:
    cfg = load_config([RIG], overrides=["sim.seed=1", "sim.robot_seed=1", *sets])
    return fly(cfg, load_flight("hover"), None, sha256=False).summary


def test_the_paper_rig_is_harder_and_the_single_loop_meets_the_paper_on_it():
    s = _hover()
    assert s["cutoff"] is None
    assert all(s["rms_cm"][ax] <= s["paper_rms_cm"][ax] for ax in "xyz"), s["rms_cm"]
    easy = fly(load_config(overrides=["sim.seed=1", "sim.robot_seed=1"]),
               load_flight("hover"), None, sha256=False).summary
    assert s["rms_cm"]["z"] > 1.5 * easy["rms_cm"]["z"]  # the air and the robot cost


def test_uncompensated_the_paper_rig_is_cut_off():
    assert _hover("predictor.enabled=false")["cutoff"] is not None

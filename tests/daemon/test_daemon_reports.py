"""The daemon says why: a take-off that does not climb, a world that falls behind.

- A robot too weak for its controller's belief (the true thrust map 0.7 of nominal) on
  the lockstep daemon climbs to about 6 cm and stays there with no cut-off: the daemon
  reports the failed take-off at ERROR severity with its figures, and the flight file
  keeps them. A normal robot's take-off reports reaching its height.
- The loopback world process stopped (SIGSTOP) mid-hover for 0.1 s: the world-late
  cut-off latches within its 20 ms bound, the ground station gets it at CRITICAL with
  the measured lag, SYS_STATUS claims the simulated world (PROPULSION), the flight file
  keeps the figures, and the reset is accepted once the world has caught up.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from hil.core import recorder
from hil.core.config import load_config
from hil.daemon.mavlink_endpoint import MavlinkEndpoint
from hil.daemon.rig import RigVehicle
from hil.rig.preflight import PreflightRefused
from tests.support.mavlink import Client, arm_when_armable, long_text, until
from tests.support.realtime import (
    RT_SETTINGS,
    skip_if_the_daemon_stalled,
    skip_if_the_takeoff_failed_for_the_machine,
)

pytestmark = pytest.mark.rt  # the daemon's loop thread, wall-clock paced

WEAK_ROBOT = ["robot.unknowns_from=config", "actuation.factors=[0.7, 1.0, 1.0, 1.0]"]


@contextlib.contextmanager
def served(cfg: dict, logs: Path, world: str):
    rig = RigVehicle(cfg, world=world, log_dir=logs)
    client = Client()
    ep = None
    try:
        try:
            rig.start()
        except PreflightRefused as exc:
            pytest.skip(f"pre-flight check refused on this machine: {exc}")
        ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{client.port}", cfg=cfg,
                             telemetry_hz=20.0, params_file=logs / "params.toml")
        ep.start()
        client.heartbeat()
        yield rig, client
    finally:
        if ep is not None:
            ep.stop()
        rig.close()
        client.close()


def _land(rig: RigVehicle, c: Client) -> None:
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.telemetry()["landed"], 20.0)


def test_a_take_off_that_stalls_below_its_height_says_why(tmp_path):
    cfg = load_config(overrides=WEAK_ROBOT)
    with served(cfg, tmp_path, "lockstep") as (rig, c):
        assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
            mav.MAV_RESULT_ACCEPTED
        severity, text = long_text(c, "take-off to 0.100 m failed", timeout=15.0)
        assert severity == mav.MAV_SEVERITY_ERROR
        assert "not within 1 cm of 0.100 m" in text, text
        # the figures that tell the robot from the machine: no world process here
        assert "loop: longest DAC hold" in text and "T_o_hat +3.000" in text, text
        assert "drive saturated" in text and "world" not in text.split("failed:")[1]
        assert rig.cutoff() is None  # no cut-off hides it: it was said
        z = rig.telemetry()["pos"][2]
        assert 0.03 < z < 0.09, z  # off the pad, short of the height
        assert rig.telemetry()["takeoff"] == "failed"
        _land(rig, c)
        meta = recorder.read_sidecar(rig.last_log)["meta"]
        assert meta["takeoff"]["state"] == "failed"
        assert meta["takeoff"]["why"].startswith("not within 1 cm")
        assert "T_o_hat" in meta["takeoff"]["figures"]
        assert meta["world_lag"] is None  # the lockstep world never falls behind


def test_a_take_off_that_climbs_says_it_reached_its_height(tmp_path):
    with served(load_config(), tmp_path, "lockstep") as (rig, c):
        assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
            mav.MAV_RESULT_ACCEPTED
        severity, text = long_text(c, "take-off: at 0.100 m", timeout=15.0)
        assert severity == mav.MAV_SEVERITY_INFO
        t = float(text.split("m ")[1].split(" s")[0])
        assert 1.0 < t < 2.6, text  # the plan: 0.6 s of bias, 1.0 s of climb
        _land(rig, c)
        meta = recorder.read_sidecar(rig.last_log)["meta"]
        assert meta["takeoff"]["state"] == "reached" and meta.get("cutoff") is None


def test_a_world_that_falls_behind_cuts_off_world_late_and_says_so(tmp_path):
    cfg = load_config(overrides=RT_SETTINGS)
    with served(cfg, tmp_path, "loopback") as (rig, c):
        sys_status = c.wait("SYS_STATUS")
        assert sys_status.onboard_control_sensors_present & mav.MAV_SYS_STATUS_SENSOR_PROPULSION
        assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.08) == \
            mav.MAV_RESULT_ACCEPTED
        up = until(lambda: rig.telemetry()["pos"][2] > 0.05, 8.0)
        skip_if_the_daemon_stalled(rig)
        if not up:
            skip_if_the_takeoff_failed_for_the_machine(rig)
        assert up
        pid = rig.rig.world_pid
        os.kill(pid, signal.SIGSTOP)  # the world process stops, as a starved one would
        try:
            time.sleep(0.1)
        finally:
            os.kill(pid, signal.SIGCONT)
        assert until(lambda: rig.cutoff() is not None, 2.0)
        skip_if_the_daemon_stalled(rig, expected_cause="world-late")
        cause, t_cut = rig.cutoff()
        assert cause == "world-late"
        severity, text = long_text(c, "CUT-OFF: world-late", timeout=5.0)
        assert severity == mav.MAV_SEVERITY_CRITICAL
        lag_ms = float(text.split("(")[1].split(" ms behind")[0])
        assert 20.0 < lag_ms < 40.0, text  # latched at the first wake past the bound
        assert "loop: longest DAC hold" in text, text
        assert until(lambda: rig._rec is None, 3.0)  # the file closed after the cut-off
        meta = recorder.read_sidecar(rig.last_log)["meta"]
        assert meta["cutoff"]["cause"] == "world-late"
        assert meta["cutoff"]["detail"].endswith("ms behind the wall clock")
        assert meta["world_lag"]["max_ms"] >= 20.0
        assert until(lambda: rig.telemetry()["world_keeps_up"], 2.0)  # caught up
        # the reset, once the fall has come to rest (a tumbling robot still trips the
        # rate or tilt check: an operator retries)
        assert until(lambda: c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
                     == mav.MAV_RESULT_ACCEPTED, 5.0, step=0.5)
        assert until(lambda: rig.cutoff() is None, 2.0)

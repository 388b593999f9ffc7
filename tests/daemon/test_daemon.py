"""The daemon: the real 10 kHz loop and world process, driven by a pymavlink client.

One rig for the module (start-up compiles and starts the world once): heartbeat,
parameters, a whole mission (arm, take off, upload, fly, telemetry tracks the
reference, land at touchdown with the drive cut), a kill mid-flight and its reset.
Arm refusal with a stale pose uses a rig without a world. SIGTERM to a daemon
subprocess mid-flight must leave the outputs safe (the world's own report), the
flight log complete and readable, and exit 0.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from hil.core import recorder
from hil.daemon.mavlink_endpoint import MavlinkEndpoint
from hil.daemon.rig import RigVehicle
from hil.daemon.state import State
from hil.rig.preflight import PreflightRefused
from hil.runtime.safety import CAUSE_NAMES
from tests.support.mavlink import (
    MISSION,
    Client,
    arm_when_armable,
    first_heartbeat,
    state_of,
    text_of,
    until,
    upload_mission,
)
from tests.support.realtime import (
    cli_sets,
    rt_config,
    skip_if_the_daemon_json_stalled,
    skip_if_the_daemon_stalled,
    skip_if_the_takeoff_failed_for_the_machine,
)

pytestmark = pytest.mark.rt


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    logs = tmp_path_factory.mktemp("flights")
    cfg = rt_config()  # the shipped overload rule and pacing choice
    rig = RigVehicle(cfg, log_dir=logs)
    try:
        rig.start()
    except PreflightRefused as exc:
        rig.close()
        pytest.skip(f"pre-flight check refused on this machine: {exc}")
    client = Client()
    ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{client.port}", cfg=cfg, telemetry_hz=20.0,
                         params_file=logs / "params.toml")
    ep.start()
    client.heartbeat()
    yield rig, ep, client, logs
    ep.stop()
    rig.close()
    client.close()


def test_heartbeat_and_standby(daemon):
    rig, _, c, _ = daemon
    hb = c.heartbeat()
    assert hb.type == mav.MAV_TYPE_FLAPPING_WING and state_of(hb) == State.STANDBY
    assert rig.pose_fresh()  # the world's Vicon stream reaches the loop


def test_idle_on_the_pad_changes_no_estimate_and_no_attitude(daemon):
    """Issue #15 items 3 and 5, in the daemon: idling, the loop runs the estimator but
    no controller, so the adaptive estimates stay exactly as they are, and the robot at
    rest keeps its attitude (it used to turn ~0.5 deg/s on its pad). 2 s here;
    benchmarks/bench_daemon_idle.py measures 600 s."""
    from hil.rig.daemon_host import SN_R
    from hil.runtime.control.layout import CS_A_HAT, CS_TAU_HAT

    rig, ep, _, _ = daemon
    assert ep.state in (State.STANDBY, State.CUTOFF)

    def sample() -> tuple[np.ndarray, float]:
        cs = rig.r["cs"]
        est = np.concatenate([cs[CS_A_HAT:CS_A_HAT + 3], cs[CS_TAU_HAT:CS_TAU_HAT + 3]])
        r22 = rig._snap()[SN_R + 8]
        return est.copy(), float(np.degrees(np.arccos(np.clip(r22, -1.0, 1.0))))

    est0, tilt0 = sample()
    tilts = []
    for _ in range(20):
        time.sleep(0.1)
        est, tilt = sample()
        np.testing.assert_array_equal(est, est0)
        tilts.append(tilt)
    assert max(abs(t - tilt0) for t in tilts) < 0.2, (tilt0, tilts)  # mocap noise only


def test_parameter_round_trip_with_range_check(daemon):
    _, _, c, _ = daemon
    c.clear()
    c.mav.param_set_send(1, 1, b"SL_K_GAMMA", 35.0, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SL_K_GAMMA").param_value == 35.0
    c.mav.param_set_send(1, 1, b"SL_K_GAMMA", -5.0, mav.MAV_PARAM_TYPE_REAL32)  # out of range
    c.mav.param_request_read_send(1, 1, b"SL_K_GAMMA", -1)
    vals = [c.wait("PARAM_VALUE", lambda m: m.param_id == "SL_K_GAMMA").param_value
            for _ in range(2)]
    assert vals[-1] == 35.0  # the refused value changed nothing
    c.mav.param_set_send(1, 1, b"SL_K_GAMMA", 40.0, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SL_K_GAMMA").param_value == 40.0


def test_mission_flight_tracks_the_reference_and_lands(daemon):
    rig, ep, c, logs = daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
        mav.MAV_RESULT_ACCEPTED
    took_off = until(lambda: abs(rig.telemetry()["pos"][2] - 0.10) < 0.003, 6.0)
    skip_if_the_daemon_stalled(rig)
    if not took_off:
        skip_if_the_takeoff_failed_for_the_machine(rig)
    assert took_off
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    err = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < ep.mission.duration_s:
        t = rig.telemetry()
        err.append(float(np.linalg.norm(t["pos"] - t["ref"])))
        time.sleep(0.02)
    skip_if_the_daemon_stalled(rig)
    assert rig.cutoff() is None
    # within the paper's 1-s trajectory errors (Table I: 1.24 / 1.01 / 0.16 cm, a norm of
    # 1.6 cm); 20 Hz snapshots also lag the reference a little
    assert np.sqrt(np.mean(np.square(err))) < 0.016
    # reached the last waypoint, within the paper's 1-s trajectory X error (1.24 cm; the
    # compensated loop overshot it by 6 mm once on a loaded machine)
    assert abs(rig.telemetry()["pos"][0] - 0.12) < 0.0124
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    landed = until(lambda: rig.telemetry()["landed"], 10.0)
    skip_if_the_daemon_stalled(rig)  # a stall while landing cuts off: CUTOFF, not STANDBY
    assert landed
    t = rig.telemetry()
    assert t["pos"][2] < 0.005 and not t["armed"]
    hb = c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    log = recorder.load(rig.last_log)  # one crash-safe file per flight
    # take-off, the whole mission and the landing are in it (rows the recorder had to
    # drop on a starved machine are counted in the sidecar, not silently lost)
    dropped = recorder.read_sidecar(rig.last_log)["dropped"]
    assert (len(log) + dropped) * 1e-4 > ep.mission.duration_s + 0.5
    assert log["pos_est"][-1][2] < 0.005
    assert np.all(np.diff(np.rint(log["t"] / 1e-4)) >= 1)


def _skip_if_the_fall_left_it_tilted(rig: RigVehicle, cause: tuple[str, float]) -> None:
    """An earlier test cut off in the air by this machine's stall dropped the robot; it
    lies as it fell, and the pre-arm check rightly refuses it past its tilt limit (the
    lockstep daemon's tests hold that refusal on any machine): nothing left to fly."""
    time.sleep(0.3)  # at rest, the estimator settled on it
    roll, pitch, _ = rig.telemetry()["euler"]
    tilt = math.degrees(math.acos(math.cos(roll) * math.cos(pitch)))
    limit = float(rig.cfg["mavlink"]["prearm_tilt_deg"])
    if tilt > limit:
        pytest.skip(f"an earlier test's cut-off ({cause[0]} at t={cause[1]:.3f} s, this "
                    f"machine's stall) dropped the robot, which lies tilted {tilt:.1f} deg "
                    f"> {limit:g} deg: the pre-arm check refuses it, as it must")


def test_kill_mid_flight_cuts_off_with_statustext_and_reset_needs_a_clear_cause(daemon):
    rig, _, c, _ = daemon
    if rig.telemetry()["armed"] and rig.cutoff() is None:  # an earlier test ended aloft
        c.command(mav.MAV_CMD_NAV_LAND)
        until(lambda: not rig.telemetry()["armed"], 15.0)
    if rig.cutoff() is not None:  # an earlier test's stall: the operator's reset first
        cause = rig.cutoff()
        c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        until(lambda: rig.cutoff() is None, 2.0)
        _skip_if_the_fall_left_it_tilted(rig, cause)
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.08) == \
        mav.MAV_RESULT_ACCEPTED
    took_off = until(lambda: rig.telemetry()["pos"][2] > 0.05, 6.0)
    skip_if_the_daemon_stalled(rig)
    if not took_off:
        skip_if_the_takeoff_failed_for_the_machine(rig)
    assert took_off
    c.clear()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.MAV_RESULT_ACCEPTED
    c.text("kill")
    assert until(lambda: rig.cutoff() is not None, 1.0)
    assert rig.cutoff()[0] == "kill"
    hb = c.heartbeat(lambda m: state_of(m) == State.CUTOFF)
    assert hb.system_status == mav.MAV_STATE_EMERGENCY
    assert until(lambda: rig.telemetry()["pos"][2] < 0.005, 3.0)  # fell to the floor
    log = recorder.load(rig.last_log)
    assert log["cutoff"][-1] == CAUSE_NAMES.index("kill")
    # the operator's reset clears the kill; the robot is on the floor, so it re-arms
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.cutoff() is None, 2.0)


def test_arm_refused_when_pose_is_stale(tmp_path):
    cfg = rt_config()
    rig = RigVehicle(cfg, world="none", log_dir=tmp_path)
    try:
        rig.start()
    except PreflightRefused as exc:
        rig.close()
        pytest.skip(f"pre-flight check refused on this machine: {exc}")
    c = Client()
    ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{c.port}", cfg=cfg)
    ep.start()
    try:
        c.heartbeat()
        assert not rig.pose_fresh()
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
        assert "stale" in c.text("stale")
    finally:
        ep.stop()
        rig.close()
        c.close()


def _climbed_or_told_why(c: Client, timeout: float) -> bool:
    """True once LOCAL_POSITION_NED shows the robot above 6 cm or the daemon says the
    take-off reached its height; False at the daemon's verdict that it did not (a
    failed take-off, a cut-off) or after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c.pump(0.1)
        for m in c.inbox:
            if m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.06:
                return True
            if m.get_type() == "STATUSTEXT":
                t = text_of(m)
                if t.startswith("take-off: at"):
                    return True
                if t.startswith(("take-off to", "CUT-OFF")):
                    return False
        c.inbox.clear()
    return False


def test_sigterm_mid_flight_leaves_outputs_safe_log_complete_exit_zero(tmp_path: Path):
    report = tmp_path / "world.json"
    c = Client()
    js = tmp_path / "daemon.json"
    cmd = [sys.executable, "-m", "hil.cli.run", "--mavlink", f"udpout:127.0.0.1:{c.port}",
           "--log-dir", str(tmp_path), "--world-report", str(report), "--json", str(js),
           "--quiet", *cli_sets()]
    proc = subprocess.Popen(cmd)
    climbed = False
    try:
        up = first_heartbeat(c, proc)
        if not up and proc.poll() == 2:
            pytest.skip("the daemon refused to arm on this machine (pre-flight check)")
        assert up, "the daemon never sent a heartbeat"
        # the first Vicon frames arrive just after the first heartbeat: a ground station
        # retries an arm refused for a stale pose
        assert until(lambda: c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                      == mav.MAV_RESULT_ACCEPTED, 10.0, step=0.2)
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
            mav.MAV_RESULT_ACCEPTED
        climbed = _climbed_or_told_why(c, 10.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        c.close()
    w = json.loads(report.read_text())
    assert w["outputs_safe"] is True and w["final_volts"] == [0.0, 0.0, 0.0]
    if not climbed:
        # the daemon's own verdict: a machine's measured stall skips; a take-off it saw
        # reach its height only reached this ground station late (a starved link)
        skip_if_the_daemon_json_stalled(js)
        climbed = (json.loads(js.read_text()).get("takeoff") or {}).get("state") == "reached"
    assert climbed, "the take-off neither climbed above 6 cm within 10 s nor said why"
    logs = sorted(tmp_path.glob("*-takeoff.npy"))
    assert logs
    log = np.load(logs[-1])  # one numpy call
    assert len(log) > 1000 and log["cutoff"][-1] == CAUSE_NAMES.index("kill")
    meta = recorder.read_sidecar(logs[-1])
    assert meta is None or meta.get("closed", True)

"""The daemon with its robot stepped in the loop itself (``--world lockstep``), on the
shipped config, driven by a pymavlink ground station the way MAVProxy sends.

Lockstep runs the full physics (plant, amplifier, actuators, the Vicon emulator and
parser) on the loop's virtual time, paced to the wall clock: a host stall delays the
robot as much as the drive, so these flights run to their end on any machine and never
skip. What they settle: a whole mission tracks within the paper's Table I and lands,
each flight file holds exactly its own flight (its ticks contiguous: lockstep never
skips one), a kill on the pad and the operator's reset leave it flyable, and after a
kill in the air the pre-arm check tells the truth about the robot the fall left.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from drivers.dac.ring import ERR_AMP_TRIPPED, H_DRIVER_ERROR
from hil.core import recorder
from hil.core.config import load_config
from hil.daemon.mavlink_endpoint import MavlinkEndpoint
from hil.daemon.rig import RigVehicle
from hil.daemon.state import State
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

pytestmark = pytest.mark.rt  # wall-clock paced, and it starts the daemon's loop thread

DT = 1e-4
# the paper's Table I, 1-s trajectory RMS errors (x, y, z), cm
TABLE_I_TRAJ_1S_CM = (1.24, 1.01, 0.16)


@contextlib.contextmanager
def _served(logs: Path, *overrides: str):
    """The lockstep daemon on the shipped config, its endpoint and a ground station."""
    cfg = load_config(overrides=list(overrides))  # the shipped config, or as a test asks
    rig = RigVehicle(cfg, world="lockstep", log_dir=logs)
    client = Client()
    ep = None
    try:
        rig.start()
        ep = MavlinkEndpoint(rig, f"udpout:127.0.0.1:{client.port}", cfg=cfg,
                             telemetry_hz=20.0, params_file=logs / "params.toml")
        ep.start()
        client.heartbeat()
        yield rig, ep, client
    finally:
        if ep is not None:
            ep.stop()
        rig.close()
        client.close()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """One daemon for the flights that leave the robot level on its pad."""
    with _served(tmp_path_factory.mktemp("flights")) as served:
        yield served


@pytest.fixture
def own_daemon(tmp_path):
    """A daemon of its own, for a test that leaves the robot where it fell."""
    with _served(tmp_path) as served:
        yield served


def _tick_of(rig: RigVehicle) -> int:
    return int(round(rig.telemetry()["t"] / DT))


def _flight_file(path) -> np.ndarray:
    log = recorder.load(path)
    assert recorder.read_sidecar(path)["dropped"] == 0
    ticks = np.rint(log["t"] / DT).astype(np.int64)
    assert np.all(np.diff(ticks) == 1), "a lockstep flight's rows are one per tick"
    return log


def _land_and_disarm(rig: RigVehicle, c: Client) -> None:
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.telemetry()["landed"], 30.0)
    c.clear()
    r = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert r == mav.MAV_RESULT_ACCEPTED, [text_of(m) for m in c.inbox
                                          if m.get_type() == "STATUSTEXT"]
    c.heartbeat(lambda m: state_of(m) == State.STANDBY)


def test_a_mission_on_the_full_physics_tracks_within_table_i_and_lands(daemon):
    rig, ep, c = daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    k_takeoff = _tick_of(rig)
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
        mav.MAV_RESULT_ACCEPTED
    assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.10) < 0.002, 10.0)
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    k_mission = _tick_of(rig)
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.telemetry()["flight_done"], ep.mission.duration_s + 10.0)
    k_done = _tick_of(rig)
    _land_and_disarm(rig, c)
    assert rig.cutoff() is None

    log = _flight_file(rig.last_log)
    ticks = np.rint(log["t"] / DT).astype(np.int64)
    # its own flight: from the take-off command's tick to the touchdown, nothing before
    assert k_takeoff <= ticks[0] <= k_takeoff + 2000
    assert log["pos"][-1][2] < 0.005 and log["cutoff"][-1] == 0
    assert np.all(np.isfinite(log["pos"]))  # the true position: the world is in the loop
    # the mission, judged on the true position as the paper judged its flights
    m = (ticks >= k_mission) & (ticks <= k_done)
    assert m.sum() > ep.mission.duration_s / DT * 0.9
    rms_cm = 100 * np.sqrt(np.mean((log["pos"][m] - log["ref"][m]) ** 2, axis=0))
    assert np.all(rms_cm < TABLE_I_TRAJ_1S_CM), rms_cm
    print(f"mission RMS (true position) cm: {np.round(rms_cm, 3).tolist()}")


def test_a_kill_on_the_pad_and_the_reset_leave_it_flyable_each_file_its_own(daemon):
    rig, _, c = daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.08) == \
        mav.MAV_RESULT_ACCEPTED
    time.sleep(0.2)  # the bias ramps up on the pad before the climb (0.6 s)
    assert rig.telemetry()["pos"][2] < 0.002
    c.clear()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.MAV_RESULT_ACCEPTED
    c.text("kill")
    assert until(lambda: rig.cutoff() is not None and rig._rec is None, 2.0)
    killed_file, k_kill = rig.last_log, rig.cutoff()[1] / DT
    assert c.heartbeat(lambda m: state_of(m) == State.CUTOFF).system_status == \
        mav.MAV_STATE_EMERGENCY
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED  # reset
    assert until(lambda: rig.cutoff() is None, 2.0)

    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    k_takeoff = _tick_of(rig)
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.08) == \
        mav.MAV_RESULT_ACCEPTED
    assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.08) < 0.002, 10.0)
    _land_and_disarm(rig, c)
    assert rig.cutoff() is None and rig.last_log != killed_file

    first, second = _flight_file(killed_file), _flight_file(rig.last_log)
    t1, t2 = (np.rint(f["t"] / DT).astype(np.int64) for f in (first, second))
    kill = CAUSE_NAMES.index("kill")
    assert first["cutoff"][-1] == kill and t1[0] <= k_kill <= t1[-1]
    assert t1[-1] < k_takeoff <= t2[0]  # no row of the killed flight in the next file
    assert not np.any(second["cutoff"])
    assert second["pos"][:, 2].max() > 0.075 and second["pos"][-1][2] < 0.005


def test_after_a_kill_in_the_air_the_pre_arm_check_tells_the_truth(own_daemon):
    """A robot killed in the air drops to the floor and comes to rest as the fall left
    it (10-30 degrees of tilt in trials here): the reset clears the latch, and arming
    is refused with the tilt as its reason exactly when the robot lies tilted."""
    rig, _, c = own_daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.06) == \
        mav.MAV_RESULT_ACCEPTED
    assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.06) < 0.002, 10.0)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.cutoff() is not None, 1.0)
    assert until(lambda: rig.telemetry()["pos"][2] < 0.002
                  and np.linalg.norm(rig.telemetry()["rates"]) < 0.5, 5.0)  # at rest
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    assert until(lambda: rig.cutoff() is None, 2.0)
    time.sleep(0.3)  # the estimator settles (0.1 s of fresh, still poses)
    roll, pitch, _ = rig.telemetry()["euler"]
    tilt = math.degrees(math.acos(math.cos(roll) * math.cos(pitch)))
    c.clear()
    result = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    limit = float(rig.cfg["mavlink"]["prearm_tilt_deg"])
    if tilt > limit + 0.5:
        assert result == mav.MAV_RESULT_DENIED
        assert "tilted" in c.text("tilted")
    elif tilt < limit - 0.5:
        assert result == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED


def test_take_off_is_refused_while_the_amplifier_reports_a_trip(daemon):
    """A trip after the arm (the board starved while armed on the pad) would cut the
    first flying tick off: the take-off is refused with the reason, and the disarm
    resets the board's latch, as the operator would."""
    rig, _, c = daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    rig.drv.out_buf[H_DRIVER_ERROR] |= ERR_AMP_TRIPPED  # the board's fault line
    c.clear()
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.08) == \
        mav.MAV_RESULT_DENIED
    assert "watchdog tripped" in c.text("watchdog")
    assert rig.cutoff() is None and rig.telemetry()["pos"][2] < 0.002
    c.clear()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    assert "fault was reset" in c.text("reset")
    assert not int(rig.drv.out_buf[H_DRIVER_ERROR]) & ERR_AMP_TRIPPED
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED


def test_a_host_stall_delays_the_lockstep_daemon_and_cuts_nothing_off(tmp_path: Path):
    """``hil-run --world lockstep`` stopped whole (SIGSTOP, as a paused VM is) for 0.3 s
    mid-hover, 75 times the amplifier's watchdog: the robot and the drive were stopped
    together, so it flies on and lands, and SIGTERM then exits 0."""
    c = Client()
    js = tmp_path / "daemon.json"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli.run", "--world", "lockstep",
                             "--mavlink", f"udpout:127.0.0.1:{c.port}", "--log-dir",
                             str(tmp_path), "--json", str(js), "--quiet"])
    try:
        up = first_heartbeat(c, proc)
        assert up, f"the daemon never sent a heartbeat (exit {proc.poll()})"
        assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == \
            mav.MAV_RESULT_ACCEPTED
        c.wait("LOCAL_POSITION_NED", lambda m: m.z < -0.095, timeout=15)
        for _ in range(3):
            proc.send_signal(signal.SIGSTOP)
            time.sleep(0.3)
            proc.send_signal(signal.SIGCONT)
            time.sleep(0.5)
        c.clear()
        assert state_of(c.heartbeat()) == State.FLYING
        assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        c.wait("EXTENDED_SYS_STATE",
               lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, timeout=30)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        c.close()
    out = json.loads(js.read_text())
    assert out["cutoff"] is None
    # the stall is in the loop's own measurement: how far it ran behind the wall clock
    assert out["stats"]["wake_us"]["max"] > 250_000
    log = _flight_file(out["last_log"])
    assert log["pos"][:, 2].max() > 0.095 and log["pos"][-1][2] < 0.005
    assert not np.any(log["cutoff"])


@pytest.mark.parametrize("on_failure", ["continue", "land"])
def test_a_full_disk_mid_flight_is_an_error_the_logging_bit_and_a_failed_file(
        small_disk, on_failure):
    """Issue #25 item 2: the flight log's disk fills in the air (a 1 MiB tmpfs holds
    about 0.3 s of a 10 kHz log). The ground station gets one STATUSTEXT at ERROR
    naming the file and the cause, SYS_STATUS's LOGGING bit goes unhealthy, the flight
    goes on (or lands, as recorder.on_failure says), and the file says failed."""
    with _served(small_disk, f'recorder.on_failure="{on_failure}"') as (rig, _, c):
        assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.06) == \
            mav.MAV_RESULT_ACCEPTED
        m = c.wait("STATUSTEXT", lambda m: "flight log" in text_of(m), timeout=30.0)
        assert m.severity == mav.MAV_SEVERITY_ERROR
        assert "No space left" in text_of(m) or "failed" in text_of(m), text_of(m)
        st = c.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_present
                    & mav.MAV_SYS_STATUS_LOGGING and not m.onboard_control_sensors_health
                    & mav.MAV_SYS_STATUS_LOGGING)
        assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        assert rig.cutoff() is None  # a lost log is not a cut-off
        if on_failure == "land":
            assert until(lambda: rig.telemetry()["landed"], 30.0)
        else:
            time.sleep(0.5)
            assert rig.telemetry()["armed"] and not rig.telemetry()["landed"]
            assert rig.telemetry()["flight"] == "takeoff"
        path = rig._rec.path if rig._rec is not None else rig.last_log
    got = recorder.read(path)
    assert got.state == "failed" and got.counted > 0
    assert any("writer failed" in u for u in got.unverified())


def test_a_takeoff_to_a_height_it_cannot_hover_at_is_refused(own_daemon):
    """Issue #25 item 6: a take-off to 1 nm was accepted. Below twice the touchdown
    height a hover reads as landed; a non-finite or out-of-volume height flies nowhere:
    each is refused with its reason (COMMAND_ACK DENIED from a ground station), and the
    robot stays on its pad, armed and flyable."""
    rig, _, c = own_daemon
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    for alt in (1e-9, 0.005, math.nan, math.inf, -0.1, 10.0):
        ok, why = rig.takeoff(alt)
        assert not ok and "outside" in why, (alt, why)
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e-9) == \
        mav.MAV_RESULT_DENIED
    assert rig.telemetry()["flight"] is None and rig.telemetry()["armed"]
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.06) == \
        mav.MAV_RESULT_ACCEPTED
    assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.06) < 0.003, 10.0)
    _land_and_disarm(rig, c)


FUZZ_S = float(os.environ.get("HIL_FUZZ_S", "60"))  # the minute
EXTREMES = (math.nan, math.inf, -math.inf, 1e38, -1e38, -1.0, 0.0, 7.0, 1e-30)
# commands that do what they say with any parameter (a kill, a disarm): not fuzzed here
NOT_FUZZED = {mav.MAV_CMD_DO_FLIGHTTERMINATION, mav.MAV_CMD_COMPONENT_ARM_DISARM}


def _random_frame(rng: np.random.Generator) -> bytes:
    """A MAVLink 2 frame of a known message id with random payload bytes and a correct
    CRC: it parses, and its fields are whatever the bytes say (NaN, huge, negative)."""
    from pymavlink.generator.mavcrc import x25crc

    ids = sorted(mav.mavlink_map)
    msgid = int(ids[int(rng.integers(len(ids)))])
    cls = mav.mavlink_map[msgid]
    payload = rng.bytes(cls.unpacker.size)
    head = bytes([0xFD, len(payload), 0, 0, int(rng.integers(256)), 255, 190,
                  msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = x25crc(head[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    return head + payload + crc.crc.to_bytes(2, "little")


def test_a_minute_of_hostile_mavlink_leaves_the_daemon_flying(own_daemon):
    """Issue #25: random bytes, valid frames of every message with random fields, and
    every command with non-finite and extreme parameters. The daemon keeps its heartbeat
    at 1 Hz, answers every command, changes no parameter, reports no internal error, and
    then flies a normal take-off and landing."""
    rig, ep, c = own_daemon
    params = {spec.name: rig.get_param(spec.name) for spec in rig.param_table()}
    addr = ep.conn.port.getsockname()
    sock = c.conn.port
    rng = np.random.default_rng(25)
    beats: list[float] = []
    t_end = time.monotonic() + FUZZ_S
    sent = 0
    while time.monotonic() < t_end:
        for _ in range(20):
            kind = int(rng.integers(3))
            if kind == 0:
                data = rng.bytes(int(rng.integers(1, 300)))
            elif kind == 1:
                data = _random_frame(rng)
            else:  # a frame cut or with a bit flipped
                f = bytearray(_random_frame(rng))
                f[int(rng.integers(len(f)))] ^= 1 << int(rng.integers(8))
                data = bytes(f[:int(rng.integers(1, len(f) + 1))])
            sock.sendto(data, addr)
            sent += 1
        c.pump(0.01)  # (0.0 reads nothing: pymavlink's timeout ends before the read)
        beats += [time.monotonic() for m in c.inbox if m.get_type() == "HEARTBEAT"]
        c.inbox.clear()
    gaps = np.diff(beats) if len(beats) > 1 else np.array([FUZZ_S])
    assert len(beats) >= 0.8 * FUZZ_S and gaps.max() < 2.5, (len(beats), gaps.max())
    # every command id the dialect knows, each with a run of extreme parameters: an ACK
    cmds = [v for k, v in vars(mav).items() if k.startswith("MAV_CMD_") and isinstance(v, int)
            and v not in NOT_FUZZED and v < 65536]
    unanswered = []
    for i, cmd in enumerate(sorted(set(cmds))):
        p = [EXTREMES[(i + j) % len(EXTREMES)] for j in range(7)]
        try:
            c.command(cmd, *p)
        except AssertionError:
            unanswered.append(cmd)
    assert unanswered == [], unanswered
    # and every parameter set to each extreme: refused, unchanged
    for name in params:
        for v in (math.nan, math.inf, -1e38, 1e38):
            c.mav.param_set_send(1, 1, name.encode(), v, mav.MAV_PARAM_TYPE_REAL32)
    time.sleep(0.5)
    after = {name: rig.get_param(name) for name in params}
    assert after == params
    assert ep.stats().get("internal_errors", 0) == 0, ep.stats()
    assert rig.cutoff() is None
    print(f"fuzz: {sent} datagrams, {len(beats)} heartbeats (largest gap {gaps.max():.2f} s), "
          f"{len(set(cmds))} commands answered")
    c.clear()
    assert arm_when_armable(c) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.06) == \
        mav.MAV_RESULT_ACCEPTED
    assert until(lambda: abs(rig.telemetry()["pos"][2] - 0.06) < 0.003, 10.0)
    _land_and_disarm(rig, c)

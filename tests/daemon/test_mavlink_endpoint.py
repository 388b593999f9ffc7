"""The daemon's MAVLink 2 endpoint driven by a pymavlink client over 127.0.0.1.

Each test opens a client on ``udpin:127.0.0.1:0`` (an ephemeral port) and points the
endpoint at it with ``udpout:``, the SITL arrangement, against a SimulatedVehicle.
Every wait is bounded (a few seconds at most).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from hil.daemon import params as P
from hil.daemon import signing
from hil.daemon.mavlink_endpoint import MavlinkEndpoint, open_link
from hil.daemon.state import State
from hil.daemon.vehicle import SimulatedVehicle
from hil.runtime.safety import CAUSE_KILL
from tests.support.mavlink import (
    MISSION,
    WAIT,
    Client,
    long_text,
    state_of,
    text_of,
    upload_mission,
)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Callable[..., tuple[MavlinkEndpoint, Client]]]:
    made: list[tuple[MavlinkEndpoint, Client]] = []

    def make(key: bytes | None = None, client_key: bytes | None = None, **kw: Any
             ) -> tuple[MavlinkEndpoint, Client]:
        client = Client(client_key)
        vehicle = kw.pop("vehicle", None) or SimulatedVehicle(tick_s=0.001)
        kw.setdefault("telemetry_hz", 50.0)
        kw.setdefault("params_file", tmp_path / "params.toml")
        ep = MavlinkEndpoint(vehicle, f"udpout:127.0.0.1:{client.port}", signing_key=key, **kw)
        ep.start()
        made.append((ep, client))
        client.heartbeat()  # the client now knows where to answer
        return ep, client

    yield make
    for ep, client in made:
        ep.stop()
        client.close()



def test_heartbeat_type_and_state(rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    hb = c.heartbeat()
    assert hb.type == mav.MAV_TYPE_FLAPPING_WING
    assert hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    assert hb.system_status == mav.MAV_STATE_STANDBY
    assert state_of(hb) == State.STANDBY
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1
    assert hb._msgbuf[0] == mav.PROTOCOL_MARKER_V2  # MAVLink 2 on the wire
    t0 = time.monotonic()
    c.heartbeat()
    assert time.monotonic() - t0 < 1.6  # ~1 Hz
    c.wait("SYS_STATUS")
    c.wait("ATTITUDE")
    c.wait("LOCAL_POSITION_NED")


def test_arm_refused_when_pose_stale(rig: Callable[..., tuple[MavlinkEndpoint, Client]]
                                     ) -> None:
    v = SimulatedVehicle(tick_s=0.001)
    v.set_pose_fresh(False)
    ep, c = rig(vehicle=v)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    assert "pose stale" in c.text("arm refused")
    assert state_of(c.heartbeat()) == State.STANDBY
    ss = c.wait("SYS_STATUS")
    assert not ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    assert not ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    v.set_pose_fresh(True)
    # just back: the estimate has not settled yet (SETTLE_S), then it has
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    assert "estimator settling" in c.text("arm refused")
    time.sleep(0.3)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.heartbeat(lambda m: state_of(m) == State.ARMED).base_mode & (
        mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_telemetry_frames_are_ned(rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    v = SimulatedVehicle(tick_s=0.001, start_pos=(0.03, 0.02, 0.0))
    v.set_attitude(0.1, 0.2, 0.3, rates=(1.0, 2.0, 3.0))
    ep, c = rig(vehicle=v)
    lp = c.wait("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((0.03, -0.02, 0.0), abs=1e-6)
    att = c.wait("ATTITUDE")
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.1, -0.2, -0.3), abs=1e-5)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((1, -2, -3), abs=1e-5)
    # climb: z up becomes D negative, and so does the climb rate (level and at rest first:
    # the pre-arm check refuses a robot tilted 13 deg and turning)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    v.set_attitude(0.0, 0.0, 0.3)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.2) == mav.MAV_RESULT_ACCEPTED
    lp = c.wait("LOCAL_POSITION_NED", lambda m: m.vz < -0.1)
    assert lp.z < 0
    tgt = c.wait("POSITION_TARGET_LOCAL_NED")
    assert tgt.z == pytest.approx(-0.2, abs=1e-6) and tgt.coordinate_frame == 1


def test_mission_upload_fly_track_land(rig: Callable[..., tuple[MavlinkEndpoint, Client]]
                                       ) -> None:
    v = SimulatedVehicle(tick_s=0.001)
    assert v.set_param("LND_SPEED", 0.25)[0]
    ep, c = rig(vehicle=v)
    ack = upload_mission(c, MISSION)
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    assert ep.mission is not None and len(ep.mission.waypoints) == 3
    assert ep.mission.waypoints[1] == pytest.approx([0.06, 0.08, 0.12])  # our frame, z up
    c.text("mission: 3 waypoints")
    # mission download returns what was uploaded
    c.mav.mission_request_list_send(1, 1, 0)
    assert c.wait("MISSION_COUNT").count == 3
    c.mav.mission_request_int_send(1, 1, 1, 0)
    it = c.wait("MISSION_ITEM_INT")
    assert (it.seq, it.x, it.y, it.z) == (1, 600, -800, pytest.approx(-0.12))

    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_DENIED  # not armed
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.10) == mav.MAV_RESULT_ACCEPTED
    c.wait("LOCAL_POSITION_NED", lambda m: abs(m.z + 0.10) < 1e-3)
    c.clear()
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    assert state_of(c.heartbeat()) == State.FLYING
    # telemetry tracks the reference over the whole flight
    pos: dict[int, tuple[float, float, float]] = {}
    ref: dict[int, tuple[float, float, float]] = {}
    # generous: on a loaded CI machine the lazily stepped vehicle lags the wall clock
    deadline = time.monotonic() + ep.mission.duration_s + 4.0
    while time.monotonic() < deadline:
        c.pump()
        for m in c.inbox:
            if m.get_type() == "LOCAL_POSITION_NED":
                pos[m.time_boot_ms] = (m.x, m.y, m.z)
            elif m.get_type() == "POSITION_TARGET_LOCAL_NED":
                ref[m.time_boot_ms] = (m.x, m.y, m.z)
        c.inbox.clear()
    both = sorted(set(pos) & set(ref))
    assert len(both) > 30
    err = max(math.dist(pos[k], ref[k]) for k in both)
    assert err < 5e-3
    assert max(ref[k][0] for k in both) == pytest.approx(0.12, abs=1e-3)  # reached N = 12 cm
    # the streamed reference is the planned path (sampled at 20 Hz, so checked point by
    # point against the plan, not by whether a sample caught the passing waypoint)
    plan = ep.mission.sample(np.arange(0.0, ep.mission.duration_s, 1e-3))[:, 0, :]
    ned = np.column_stack([plan[:, 0], -plan[:, 1], -plan[:, 2]])
    off = max(float(np.min(np.linalg.norm(ned - np.array(ref[k]), axis=1))) for k in both)
    assert off < 1e-3
    # and the plan passes through the middle waypoint (E = -8 cm) at its knot
    mid = ep.mission.sample(np.array([ep.mission.knots[1]]))[0, 0]
    assert mid == pytest.approx([0.06, 0.08, 0.12], abs=1e-6)
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    hb = c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.wait("LOCAL_POSITION_NED").z == pytest.approx(0.0, abs=1e-4)


def test_mission_refusals(rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    outside = [(0.0, 0.0, -0.10, 0.0), (0.25, 0.0, -0.10, 0.0)]
    ack = upload_mission(c, outside)
    assert ack.type == mav.MAV_MISSION_INVALID
    assert "tracking volume" in _chunked_text(c, "mission refused")
    assert ep.mission is None
    ack = upload_mission(c, MISSION, frame=mav.MAV_FRAME_LOCAL_ENU)
    assert ack.type == mav.MAV_MISSION_UNSUPPORTED_FRAME
    # too fast: 12 cm in 0.05 s asks for far more than the robot has
    assert ep.vehicle.set_param("MIS_SPEED", 2.0)[0]
    assert ep.vehicle.set_param("MIS_SEG_MIN_S", 0.05)[0]
    ack = upload_mission(c, MISSION)
    assert ack.type == mav.MAV_MISSION_INVALID
    text = _chunked_text(c, "mission refused")
    assert "infeasible" in text and "limit" in text
    assert ep.mission is None


def _chunked_text(c: Client, starts: str) -> str:
    """Reassemble a chunked STATUSTEXT (MAVLink 2 id/chunk_seq) that begins with ``starts``."""
    return long_text(c, starts)[1]


def test_mission_request_retries_and_timeout(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig(mission_timeout_s=0.1, mission_retries=3)
    ack = upload_mission(c, MISSION, skip_first=2)  # two requests lost: the daemon asks again
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    assert ep.stats()["mission_retries"] >= 2
    c.clear()
    c.mav.mission_count_send(1, 1, 2, 0)  # ... and then never answer
    ack = c.wait("MISSION_ACK")
    assert ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    c.text("timed out")


def _param(c: Client, name: str) -> Any:
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    return c.wait("PARAM_VALUE", lambda m: P.normalize_name(m.param_id) == name)


def test_param_round_trip_range_and_persist(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]], tmp_path: Path) -> None:
    ep, c = rig()
    pv = _param(c, "SL_LAMBDA1")
    assert pv.param_value == pytest.approx(27.0) and pv.param_type == mav.MAV_PARAM_TYPE_REAL32
    assert pv.param_count == len(P.PARAMS) and pv.param_index == P.INDEX["SL_LAMBDA1"]
    c.mav.param_set_send(1, 1, b"SL_LAMBDA1", 30.0, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait("PARAM_VALUE").param_value == pytest.approx(30.0)
    assert ep.vehicle.get_param("SL_LAMBDA1") == 30.0
    # out of range: refused, value unchanged, reason said
    c.mav.param_set_send(1, 1, b"SL_LAMBDA1", 5000.0, mav.MAV_PARAM_TYPE_REAL32)
    assert "outside" in c.text("param set refused")
    assert c.wait("PARAM_VALUE").param_value == pytest.approx(30.0)
    assert _param(c, "SL_LAMBDA1").param_value == pytest.approx(30.0)
    # a float32 gain survives the trip to float32 precision
    c.mav.param_set_send(1, 1, b"SL_KTAU_X", 7e-8, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait("PARAM_VALUE").param_value == pytest.approx(7e-8, rel=1e-6)
    # the whole list, every index once
    c.clear()
    c.mav.param_request_list_send(1, 1)
    seen = set()
    while len(seen) < len(P.PARAMS):
        seen.add(c.wait("PARAM_VALUE").param_index)
    assert seen == set(range(len(P.PARAMS)))
    # persist on request, as a config overlay
    assert c.command(mav.MAV_CMD_PREFLIGHT_STORAGE, 1) == mav.MAV_RESULT_ACCEPTED
    saved = P.load_file(tmp_path / "params.toml")
    assert saved["SL_LAMBDA1"] == 30.0 and saved["SL_KTAU_X"] == pytest.approx(7e-8)
    assert c.command(mav.MAV_CMD_PREFLIGHT_STORAGE, 2) == mav.MAV_RESULT_ACCEPTED  # defaults
    assert _param(c, "SL_LAMBDA1").param_value == pytest.approx(27.0)
    assert c.command(mav.MAV_CMD_PREFLIGHT_STORAGE, 0) == mav.MAV_RESULT_ACCEPTED  # read back
    assert _param(c, "SL_LAMBDA1").param_value == pytest.approx(30.0)
    # a saved file edited out of range is refused whole, with its name and key said
    f = tmp_path / "params.toml"
    f.write_text(f.read_text().replace("lambda1 = 30.0", "lambda1 = 1e9"))
    assert c.command(mav.MAV_CMD_PREFLIGHT_STORAGE, 0) == mav.MAV_RESULT_DENIED
    assert "controller.single_loop.lambda1" in c.text("params file:")
    assert _param(c, "SL_LAMBDA1").param_value == pytest.approx(30.0)  # nothing applied


def test_kill_cutoff_statustext_and_reset(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_DENIED  # airborne
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.MAV_RESULT_ACCEPTED
    st = c.wait("STATUSTEXT", lambda m: "CUT-OFF: kill" in text_of(m))
    assert st.severity == mav.MAV_SEVERITY_CRITICAL
    hb = c.heartbeat()
    assert hb.system_status == mav.MAV_STATE_EMERGENCY and state_of(hb) == State.CUTOFF
    assert hb.custom_mode >> 8 == CAUSE_KILL
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert ep.vehicle.cutoff()[0] == "kill"
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    assert "reset first" in c.text("arm refused")
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED  # reset
    assert state_of(c.heartbeat()) == State.STANDBY


def test_reset_refused_while_cause_persists(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    v = SimulatedVehicle(tick_s=0.001)
    ep, c = rig(vehicle=v)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    v.set_pose_fresh(False)  # mocap lost while armed: the vehicle trips stale-pose
    assert "stale-pose" in c.text("CUT-OFF")
    assert (c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            == mav.MAV_RESULT_TEMPORARILY_REJECTED)
    v.set_pose_fresh(True)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED


def test_unsupported_and_retransmitted_commands(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    assert c.command(mav.MAV_CMD_DO_SET_SERVO, 1, 1500) == mav.MAV_RESULT_UNSUPPORTED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    # a ground station retransmits (confirmation 1) when it missed our ACK: same ACK again,
    # not "already armed"
    assert (c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)
            == mav.MAV_RESULT_ACCEPTED)
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -1) == mav.MAV_RESULT_DENIED


def test_nan_means_unused_and_hostile_parameters_are_refused_with_an_ack(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    """MAVSDK fills unused COMMAND_LONG parameters with NaN: they are "unused", and a
    value no command can take (NaN where required, inf, out of range, fractional) is
    refused with a STATUSTEXT; every command gets its ACK and the handler never fails."""
    nan, inf = math.nan, math.inf
    ep, c = rig()
    arm = mav.MAV_CMD_COMPONENT_ARM_DISARM
    assert c.command(arm, 1, nan, nan, nan, nan, nan, nan) == mav.MAV_RESULT_ACCEPTED
    assert c.command(arm, 0, nan, nan, nan, nan, nan, nan) == mav.MAV_RESULT_ACCEPTED
    assert c.command(arm, 1, nan, nan, nan, nan, nan, nan) == mav.MAV_RESULT_ACCEPTED
    assert c.command(arm, 0, 21196, nan, nan, nan, nan, nan) == mav.MAV_RESULT_ACCEPTED  # kill
    assert c.wait("STATUSTEXT", lambda m: "CUT-OFF: kill" in text_of(m))
    # MAVSDK's reset of the latch: disarm with NaN padding
    assert c.command(arm, 0, nan, nan, nan, nan, nan, nan) == mav.MAV_RESULT_ACCEPTED
    assert state_of(c.heartbeat(lambda m: state_of(m) == State.STANDBY)) == State.STANDBY
    refused = [
        (arm, (nan,), "param1 is required"),
        (arm, (0.5,), "whole number"),
        (arm, (2,), "must be in [0, 1]"),
        (arm, (0, inf), "must be in"),
        (mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, nan), "param7 is required"),
        (mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, inf), "must be in"),
        (mav.MAV_CMD_DO_FLIGHTTERMINATION, (nan,), "param1 is required"),
        (mav.MAV_CMD_PREFLIGHT_STORAGE, (7,), "must be in [0, 2]"),
        (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (1e30, 1e6), "must be in"),
        (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (mav.MAVLINK_MSG_ID_ATTITUDE, nan), "required"),
        (mav.MAV_CMD_REQUEST_MESSAGE, (-3,), "must be in"),
        (mav.MAV_CMD_REQUEST_MESSAGE, (inf,), "must be in"),
    ]
    for cmd, params, why in refused:
        c.clear()
        assert c.command(cmd, *params) == mav.MAV_RESULT_DENIED, (cmd, params)
        assert why in c.text("param"), (cmd, params)
    assert ep.stats().get("internal_errors", 0) == 0
    assert state_of(c.heartbeat()) == State.STANDBY  # nothing above changed the state


def test_no_command_can_silence_or_slow_the_heartbeat(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    """A ground station declares the link lost without HEARTBEAT: a message interval of
    -1 (stop) or slower than 1 s is refused with the reason, and the heartbeat goes on
    at its rate; other streams may still be stopped, and HEARTBEAT set faster or back to
    its default."""
    ep, c = rig()
    hb = mav.MAVLINK_MSG_ID_HEARTBEAT
    for us in (-1, 5e6, 1e9):
        c.clear()
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, hb, us) == mav.MAV_RESULT_DENIED
        assert "keeps the link" in c.text("keeps the link"), us
    c.clear()
    t0 = time.monotonic()
    beats = 0
    while time.monotonic() - t0 < 2.5:
        c.heartbeat()
        beats += 1
    assert beats >= 2  # still about 1 Hz (the default), not stopped
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 5e5) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 0) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE,
                     -1) == mav.MAV_RESULT_ACCEPTED
    assert ep.stats().get("internal_errors", 0) == 0


def test_heartbeat_follows_a_state_change_at_once(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    """The armed flag reaches the ground station with the change, not up to 1 s later."""
    ep, c = rig()
    c.clear()
    c.heartbeat()  # a fresh one: the next periodic one is ~1 s away
    t0 = time.monotonic()
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    hb = c.heartbeat(lambda m: state_of(m) == State.ARMED)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert time.monotonic() - t0 < 0.5  # generous: the 1 Hz one would take ~1 s
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    t1 = time.monotonic()
    c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    assert time.monotonic() - t1 < 0.5


def test_mavftp_is_refused_at_once_with_a_nak(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    """MAVProxy asks for the parameters by MAVFTP first: a NAK (UnknownCommand) for the
    same sequence lets it fall back at once; a runt payload is ignored, not fatal."""
    ep, c = rig()
    req = bytearray(251)
    req[0:2] = (41).to_bytes(2, "little")  # seq
    req[3] = 4  # OpenFileRO
    req[4] = len(b"@PARAM/param.pck")
    req[12:12 + req[4]] = b"@PARAM/param.pck"
    c.clear()
    c.mav.file_transfer_protocol_send(0, 1, 1, list(req))
    m = c.wait("FILE_TRANSFER_PROTOCOL", timeout=1.0)
    pay = bytes(m.payload)
    assert int.from_bytes(pay[0:2], "little") == 42  # answers this request
    assert pay[3] == 129 and pay[5] == 4 and pay[4] == 1 and pay[12] == 7  # NAK, UnknownCommand
    c.mav.file_transfer_protocol_send(0, 1, 1, [0] * 251)  # a zero payload: still a NAK
    c.wait("FILE_TRANSFER_PROTOCOL", timeout=1.0)
    assert ep.stats()["ftp_refused"] == 2 and ep.stats().get("internal_errors", 0) == 0


def test_mavproxy_land_do_land_start_lands(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    assert c.command(mav.MAV_CMD_DO_LAND_START) == mav.MAV_RESULT_DENIED  # not flying
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_DO_LAND_START) == mav.MAV_RESULT_ACCEPTED
    assert state_of(c.heartbeat(lambda m: state_of(m) == State.LANDING)) == State.LANDING


def test_signing_refuses_unsigned_accepts_signed(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]], tmp_path: Path) -> None:
    keyfile = tmp_path / "mavlink.key"
    key = signing.generate_key(keyfile)
    assert os.stat(keyfile).st_mode & 0o777 == 0o600
    assert signing.load_key(keyfile) == key
    ep, c = rig(key=key, client_key=key)  # c verifies the daemon's signatures too
    addr = ep.conn.port.getsockname()
    arm = (1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    # a peer without the key
    plain = mav.MAVLink(None, srcSystem=254, srcComponent=190)
    c.conn.port.sendto(plain.command_long_encode(*arm).pack(plain), addr)
    assert c.wait("COMMAND_ACK", keep=("STATUSTEXT",)).result == mav.MAV_RESULT_DENIED
    assert "unsigned command 400 refused" in c.text("signing required")
    assert state_of(c.heartbeat()) == State.STANDBY
    # a peer with the wrong key
    wrong = mav.MAVLink(None, srcSystem=253, srcComponent=190)
    signing.enable(wrong, os.urandom(32), link_id=3)
    c.conn.port.sendto(wrong.command_long_encode(*arm).pack(wrong), addr)
    assert c.wait("COMMAND_ACK").result == mav.MAV_RESULT_DENIED
    assert state_of(c.heartbeat()) == State.STANDBY
    st = ep.stats()
    assert st["signing_refused_unsigned"] == 1
    assert st["signing_refused_bad_signature"] == 1
    assert st["signing_refused_commands"] == 2
    # the key holder is obeyed
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert state_of(c.heartbeat(lambda m: state_of(m) == State.ARMED)) == State.ARMED
    hb = c.heartbeat()
    assert hb._signed  # what the daemon sends is signed


def test_key_file_formats_and_modes(tmp_path: Path) -> None:
    key = bytes(range(32))
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    raw.chmod(0o600)
    assert signing.load_key(raw) == key
    hexf = tmp_path / "hex.key"
    hexf.write_text(key.hex()[:32] + "\n" + key.hex()[32:] + "\n")
    hexf.chmod(0o600)
    assert signing.load_key(hexf) == key
    hexf.chmod(0o644)
    with pytest.raises(signing.KeyFileError, match="chmod 600"):
        signing.load_key(hexf)
    short = tmp_path / "short.key"
    short.write_text("abcd")
    short.chmod(0o600)
    with pytest.raises(signing.KeyFileError, match="32 raw bytes"):
        signing.load_key(short)
    with pytest.raises(signing.KeyFileError, match="exists"):
        signing.generate_key(raw)
    assert signing.key_from_passphrase("robobee") == __import__("hashlib").sha256(
        b"robobee").digest()


def test_garbage_is_ignored_and_counted(
        rig: Callable[..., tuple[MavlinkEndpoint, Client]]) -> None:
    ep, c = rig()
    addr = ep.conn.port.getsockname()
    sock = c.conn.port
    rnd = __import__("random").Random(3)
    for _ in range(50):
        sock.sendto(bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 300))), addr)
    # a fake v2 header promising 255 bytes: must not swallow the next good datagram
    sock.sendto(bytes([0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0]), addr)
    pv = _param(c, "SL_LAMBDA2")
    assert pv.param_value == pytest.approx(243.0)
    # a good packet with its CRC broken
    good = c.mav.param_request_read_encode(1, 1, b"SL_LAMBDA3", -1).pack(c.mav)
    sock.sendto(good[:-1] + bytes([good[-1] ^ 0xFF]), addr)
    st = ep.stats()
    deadline = time.monotonic() + WAIT
    while (st := ep.stats()).get("rx_garbage_packets", 0) < 50:
        assert time.monotonic() < deadline, st
        time.sleep(0.02)
    assert st["rx_garbage_bytes"] > 1000
    assert st.get("internal_errors", 0) == 0
    c.heartbeat()  # link still up
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED


def test_udpout_to_a_loopback_station_listens_on_loopback_only() -> None:
    """The daemon's default link (udpout to 127.0.0.1) must not take packets from other
    interfaces: its socket is bound to 127.0.0.1, not 0.0.0.0."""
    conn = open_link("udpout:127.0.0.1:14550", 1, 1)
    try:
        assert conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        conn.close()
    conn = open_link("udpout:localhost:14550", 1, 1)
    try:
        assert conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        conn.close()

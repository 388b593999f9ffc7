"""What unmodified ground stations send, scripted with pymavlink over 127.0.0.1 (issue #15).

MAVSDK pads unused COMMAND_LONG params with NaN, changes modes with PX4's
MAV_CMD_DO_SET_MODE (hold, start_mission), asks for EXTENDED_SYS_STATE, HOME_POSITION
and AUTOPILOT_VERSION at connect and follows missions by MISSION_CURRENT and
MISSION_ITEM_REACHED; MAVProxy lands with DO_LAND_START, changes modes by name only
with hil.daemon.mode_map's table (DO_SET_MODE with a whole custom_mode) and prints
"fence breach" unless SYS_STATUS says the geofence is healthy. Against a
SimulatedVehicle; every wait bounded.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from hil.daemon import signing
from hil.daemon.mavlink_endpoint import CAPABILITIES, SENSORS, MavlinkEndpoint
from hil.daemon.state import State
from hil.daemon.vehicle import SimulatedVehicle
from tests.support.mavlink import (
    AUTO_LAND,
    AUTO_LOITER,
    AUTO_MISSION,
    AUTO_READY,
    AUTO_TAKEOFF,
    CUSTOM,
    MISSION,
    Client,
    px4_mode,
    state_of,
    text_of,
    upload_mission,
)

NAN = math.nan
ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mav.MAV_CMD_DO_SET_MODE
Rig = Callable[..., tuple[MavlinkEndpoint, Client]]


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    made: list[tuple[MavlinkEndpoint, Client]] = []

    def make(vehicle: SimulatedVehicle | None = None, key: bytes | None = None,
             client_key: bytes | None = None, **kw: Any) -> tuple[MavlinkEndpoint, Client]:
        client = Client(client_key)
        kw.setdefault("telemetry_hz", 50.0)
        ep = MavlinkEndpoint(vehicle or SimulatedVehicle(tick_s=0.001),
                             f"udpout:127.0.0.1:{client.port}", signing_key=key,
                             params_file=tmp_path / "params.toml", **kw)
        ep.start()
        made.append((ep, client))
        client.heartbeat()
        return ep, client

    yield make
    for ep, client in made:
        ep.stop()
        client.close()


def _mode_hb(c: Client, mode: tuple[int, int], timeout: float = 4.0) -> Any:
    """The HEARTBEAT in ``mode``; the texts and the mission progress sent ahead of it
    are kept (on a loaded machine the first waypoint may be reached before it)."""
    return c.wait("HEARTBEAT", lambda m: px4_mode(m) == mode, timeout,
                  keep=("STATUSTEXT", "MISSION_ITEM_REACHED"))


def _take_off(c: Client, alt: float = 0.10) -> None:
    """MAVSDK's arm() and takeoff(): NaN padding, the altitude in param7."""
    assert c.command(ARM, 1, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, alt,
                     pad=NAN) == mav.MAV_RESULT_ACCEPTED


# ------------------------------------------------------------------ 1. flight modes
def test_heartbeat_carries_px4_modes_and_changes_at_once(rig: Rig) -> None:
    """READY on the ground, TAKEOFF while climbing, LOITER once there: the HEARTBEAT
    with the new mode follows the command at once (generous 0.5 s; the 1 Hz one takes ~1 s)."""
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.2))
    hb = c.heartbeat()
    assert hb.base_mode & CUSTOM and px4_mode(hb) == AUTO_READY
    assert hb.autopilot == mav.MAV_AUTOPILOT_GENERIC  # not claiming to be PX4
    c.clear()
    c.heartbeat()
    t0 = time.monotonic()
    _take_off(c)
    hb = _mode_hb(c, AUTO_TAKEOFF)
    assert time.monotonic() - t0 < 0.5 + 0.2  # two commands' round trips, then the HB
    assert state_of(hb) == State.FLYING and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    _mode_hb(c, AUTO_LOITER)  # 10 cm at 0.2 m/s: the take-off ends, the robot hovers
    assert "take-off complete" in c.text("complete")


def test_mavsdk_mission_by_mode_hold_and_land_by_mode(rig: Rig) -> None:
    """start_mission() = DO_SET_MODE(AUTO.MISSION), hold() = AUTO.LOITER, and AUTO.LAND;
    MAVSDK sets SAFETY_ARMED in param1 when armed, which changes nothing."""
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.3))
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    _take_off(c)
    _mode_hb(c, AUTO_LOITER)
    base = CUSTOM | mav.MAV_MODE_FLAG_SAFETY_ARMED
    c.clear()
    t0 = time.monotonic()
    assert c.command(SET_MODE, base, 4, 4, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_MISSION, timeout=0.5)
    assert time.monotonic() - t0 < 0.7
    c.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 0)
    # asked again while flying it: accepted, the mission is not restarted
    assert c.command(SET_MODE, base, 4, 4, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    assert c.command(SET_MODE, base, 4, 3, pad=NAN) == mav.MAV_RESULT_ACCEPTED  # hold
    hb = _mode_hb(c, AUTO_LOITER, timeout=0.5)
    assert state_of(hb) == State.FLYING
    cur = c.wait("MISSION_CURRENT", lambda m: m.mission_state == mav.MISSION_STATE_PAUSED)
    assert cur.total == len(MISSION) and cur.mission_mode == 2
    held = c.wait("POSITION_TARGET_LOCAL_NED")
    time.sleep(0.3)
    c.clear()
    later = c.wait("POSITION_TARGET_LOCAL_NED")
    assert (later.x, later.y, later.z) == pytest.approx((held.x, held.y, held.z), abs=1e-6)
    assert c.command(SET_MODE, base, 4, 6, pad=NAN) == mav.MAV_RESULT_ACCEPTED  # land
    hb = _mode_hb(c, AUTO_LAND, timeout=0.5)
    assert state_of(hb) == State.LANDING
    assert c.command(SET_MODE, base, 4, 6, pad=NAN) == mav.MAV_RESULT_ACCEPTED  # again: ok
    hb = c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    assert px4_mode(hb) == AUTO_READY and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_mission_start_command_and_auto_with_sub_mode_0(rig: Rig) -> None:
    """MAV_CMD_MISSION_START flies the mission; so does AUTO with sub mode 0 (PX4's
    MISSION; a pymavlink script's ``set_mode(4)`` sends it: DO_SET_MODE(1, 4, 0))."""
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.5))
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_DENIED  # none uploaded
    assert "no mission uploaded" in c.text("mission start refused")
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    _take_off(c)
    _mode_hb(c, AUTO_LOITER)
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_MISSION)
    _mode_hb(c, AUTO_LOITER, timeout=ep.mission.duration_s + 4)  # flown to its end
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.5))  # back on the pad
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    assert c.command(ARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0.1) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_LOITER)
    assert c.command(SET_MODE, CUSTOM, 4) == mav.MAV_RESULT_ACCEPTED  # set_mode(4)
    _mode_hb(c, AUTO_MISSION)


def _f32(x: int) -> float:
    """A COMMAND_LONG param as it travels: float32."""
    import struct

    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def test_mode_names_for_pymavlink_decode_to_the_modes_they_name() -> None:
    """hil.daemon.mode_map: every HEARTBEAT custom_mode is named; each name pymavlink
    sends (its inverse of the table: the last number of a name) is, after the float32 of
    param2, a whole custom_mode with that name's PX4 main and sub mode."""
    from pymavlink import mavutil

    from hil.daemon.mode_map import MAV_TYPE, mode_names, pymavlink_json
    from hil.daemon.state import Mode, mavlink_mode

    names = mode_names()
    for state in State:
        for mode in Mode:
            custom = mavlink_mode(state, 0, mode)[1]
            if (state in (State.INIT, State.CUTOFF)) == (mode == Mode.NONE):
                assert custom in names, (state, mode)
    assert names[mavlink_mode(State.CUTOFF, 9)[1]] == "CUTOFF_KILL"
    inverse = {name: num for num, name in names.items()}  # mode_mapping_byname's way
    want = {"AUTO": (4, 4), "MISSION": (4, 4), "LOITER": (4, 3), "HOLD": (4, 3),
            "LAND": (4, 6), "READY": (4, 1)}
    for name, (main, sub) in want.items():
        v = int(_f32(inverse[name]))
        assert v >= 1 << 16 and ((v >> 16) & 0xFF, (v >> 24) & 0xFF) == (main, sub), name
    # the JSON is what pymavlink reads: {"<MAV_TYPE>": {"<custom_mode>": "NAME"}}
    js = pymavlink_json()
    assert list(js) == [str(MAV_TYPE)] and MAV_TYPE == mavutil.mavlink.MAV_TYPE_FLAPPING_WING
    assert {int(k): v for k, v in js[str(MAV_TYPE)].items()} == names


def test_mode_map_install_merges_into_pymavlinks_file(tmp_path: Path) -> None:
    import json

    from hil.daemon.mode_map import MAV_TYPE, install, main

    f = tmp_path / ".pymavlink" / "custom_mode_map.json"
    f.parent.mkdir()
    f.write_text(json.dumps({"2": {"0": "MINE"}, str(MAV_TYPE): {"1": "OLD"}}))
    assert install(f) == f
    data = json.loads(f.read_text())
    assert data["2"] == {"0": "MINE"}  # another vehicle type's entry is kept
    assert "OLD" not in data[str(MAV_TYPE)].values() and "AUTO" in data[str(MAV_TYPE)].values()
    assert main(["--path", str(tmp_path / "new.json")]) == 0
    assert json.loads((tmp_path / "new.json").read_text())[str(MAV_TYPE)]["0"] == "INIT"


def test_whole_custom_mode_in_do_set_mode_and_the_set_mode_message(rig: Rig) -> None:
    """What MAVProxy's ``mode auto`` / ``mode loiter`` / ``mode land`` send with the mode
    names (DO_SET_MODE param2 = a whole custom_mode, float32, zero padding), and the
    SET_MODE message (#11) with a whole custom_mode: the modes they name; the ACK is
    DO_SET_MODE's. A number that is neither a main mode nor PX4's layout is refused."""
    from hil.daemon.mode_map import mode_names

    by = {name: num for num, name in mode_names().items()}
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.2))
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    _take_off(c)
    _mode_hb(c, AUTO_LOITER)
    assert c.command(SET_MODE, CUSTOM, _f32(by["AUTO"])) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_MISSION, timeout=0.5)
    assert c.command(SET_MODE, CUSTOM, _f32(by["LOITER"])) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_LOITER, timeout=0.5)
    for bad, why in [(300, "neither a main mode"), (65535, "neither a main mode")]:
        assert c.command(SET_MODE, CUSTOM, bad) == mav.MAV_RESULT_DENIED
        assert why in c.text(why)
    # SET_MODE (#11): a whole custom_mode, answered as DO_SET_MODE
    c.clear()
    c.mav.set_mode_send(1, CUSTOM, by["LAND"])
    ack = c.wait("COMMAND_ACK", lambda m: m.command == SET_MODE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_LAND, timeout=0.5)
    c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    c.clear()
    c.mav.set_mode_send(1, CUSTOM, 3)  # ArduCopter's AUTO number: not PX4's layout
    ack = c.wait("COMMAND_ACK", lambda m: m.command == SET_MODE, keep=("STATUSTEXT",))
    assert ack.result == mav.MAV_RESULT_DENIED
    assert "not a PX4 custom_mode" in c.text("custom_mode 3")
    assert ep.stats().get("internal_errors", 0) == 0


def test_unsupported_modes_are_refused_with_a_reason(rig: Rig) -> None:
    ep, c = rig()
    _take_off(c)
    _mode_hb(c, AUTO_LOITER)
    for params, why in [((CUSTOM, 3, 0), "mode POSCTL unsupported"),
                        ((CUSTOM, 6, 0), "mode OFFBOARD unsupported"),
                        ((CUSTOM, 4, 5), "AUTO.RTL unsupported"),
                        ((CUSTOM, 4, 2), "AUTO.TAKEOFF unsupported"),
                        ((mav.MAV_MODE_AUTO_ARMED & ~CUSTOM, 4, 4), "only custom modes"),
                        ((CUSTOM, NAN, 4), "param2 is required")]:
        c.clear()
        assert c.command(SET_MODE, *params, pad=NAN) == mav.MAV_RESULT_DENIED, params
        assert why in c.text(why.split()[-1]), params
    assert px4_mode(c.heartbeat()) == AUTO_LOITER  # nothing above changed the mode
    # hold on the ground is refused; MAVProxy's land (DO_LAND_START) lands
    assert c.command(mav.MAV_CMD_DO_LAND_START) == mav.MAV_RESULT_ACCEPTED
    _mode_hb(c, AUTO_LAND)
    c.heartbeat(lambda m: state_of(m) == State.STANDBY)
    assert c.command(SET_MODE, CUSTOM, 4, 3) == mav.MAV_RESULT_DENIED
    assert "hold refused in STANDBY" in c.text("hold refused")


# ------------------------------------------------------------------ 2. progress, state
def test_mission_progress_reached_and_current_as_mavsdk_reads_them(rig: Rig) -> None:
    """MISSION_ITEM_REACHED once per waypoint, in order, as the flight passes it;
    MISSION_CURRENT the waypoint flown to, ACTIVE then COMPLETE (MAVSDK's progress:
    current = reached + 1, finished at current == total)."""
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.5))
    items = [*MISSION[:2], (0.09, -0.04, -0.11, 0.0), MISSION[2]]  # 4 waypoints
    assert upload_mission(c, items).type == mav.MAV_MISSION_ACCEPTED
    cur = c.wait("MISSION_CURRENT", lambda m: m.total == 4)
    assert (cur.seq, cur.mission_state) == (0, mav.MISSION_STATE_NOT_STARTED)
    _take_off(c)
    _mode_hb(c, AUTO_LOITER)
    c.clear()
    t0 = time.monotonic()
    assert c.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_ACCEPTED
    reached, currents = [], []
    deadline = t0 + ep.mission.duration_s + 5
    while len(reached) < 4 and time.monotonic() < deadline:
        c.pump()
        for m in c.inbox:
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append((m.seq, time.monotonic() - t0))
            elif m.get_type() == "MISSION_CURRENT":
                currents.append((m.seq, m.mission_state))
        c.inbox.clear()
    assert [s for s, _ in reached] == [0, 1, 2, 3]
    # each at (about) its knot: the planned pass, not all at the end
    knots = [0.0, *ep.mission.knots[1:4]]
    for (_, t), k in zip(reached, knots, strict=True):
        assert k - 0.05 <= t <= k + 1.5, (reached, knots)
    seqs = [s for s, st in currents if st == mav.MISSION_STATE_ACTIVE]
    assert seqs == sorted(seqs) and {1, 2, 3} <= set(seqs)
    assert "mission complete" in c.text("mission complete", timeout=ep.mission.duration_s + 4)
    assert px4_mode(c.heartbeat()) == AUTO_LOITER
    done = c.wait("MISSION_CURRENT")  # streamed at 1 Hz
    assert (done.seq, done.total, done.mission_state) == (3, 4, mav.MISSION_STATE_COMPLETE)


def test_extended_sys_state_streamed_on_change_and_on_request(rig: Rig) -> None:
    ep, c = rig(vehicle=SimulatedVehicle(tick_s=0.001, speed_m_s=0.2))
    es = c.wait("EXTENDED_SYS_STATE")
    assert es.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    # MAVSDK's set_rate at connect; then a request answered at once
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 5e5, pad=NAN) == (
        mav.MAV_RESULT_ACCEPTED)
    c.clear()
    assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, 245, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    c.wait("EXTENDED_SYS_STATE", timeout=0.3)
    _take_off(c)
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_TAKEOFF,
           timeout=0.5)
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_IN_AIR)
    assert c.command(mav.MAV_CMD_NAV_LAND, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_LANDING,
           timeout=0.5)
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND,
           timeout=6)
    assert state_of(c.heartbeat()) == State.STANDBY


def test_home_position_and_autopilot_version_on_request(rig: Rig) -> None:
    """Both as MAV_CMD_REQUEST_MESSAGE (MAVSDK) and the legacy commands; the home is the
    pad in NED; the capabilities are what the endpoint does, no more."""
    v = SimulatedVehicle(tick_s=0.001, start_pos=(0.03, 0.02, 0.0))
    ep, c = rig(vehicle=v)
    for cmd, p in [(mav.MAV_CMD_REQUEST_MESSAGE, (242,)), (mav.MAV_CMD_GET_HOME_POSITION, ())]:
        c.clear()
        assert c.command(cmd, *p, pad=NAN) == mav.MAV_RESULT_ACCEPTED
        home = c.wait("HOME_POSITION", timeout=0.5)
        assert (home.x, home.y, home.z) == pytest.approx((0.03, -0.02, 0.0), abs=1e-6)
    for cmd, p in [(mav.MAV_CMD_REQUEST_MESSAGE, (148,)),
                   (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,))]:
        c.clear()
        assert c.command(cmd, *p, pad=NAN) == mav.MAV_RESULT_ACCEPTED
        av = c.wait("AUTOPILOT_VERSION", timeout=0.5)
        assert av.capabilities == CAPABILITIES and av.uid != 0
        for bit in ("MAVLINK2", "MISSION_INT", "PARAM_FLOAT", "COMMAND_INT",
                    "FLIGHT_TERMINATION"):
            assert av.capabilities & getattr(mav, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
        for bit in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "FTP",
                    "MISSION_FENCE", "MISSION_RALLY", "TERRAIN"):
            assert not av.capabilities & getattr(mav, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, 33, pad=NAN) == mav.MAV_RESULT_UNSUPPORTED


# ------------------------------------------------------------------ 3. health bits
def _sys_status(c: Client) -> Any:
    c.clear()
    return c.wait("SYS_STATUS", timeout=3)


def _has(ss: Any, bit: int) -> bool:
    return bool(ss.onboard_control_sensors_health & bit)


def test_sys_status_bits_tell_the_truth(rig: Rig) -> None:
    """Present: mocap, attitude estimate, drive, geofence, pre-arm; never a GPS, IMU or
    magnetometer the robot does not have. Health follows pose, level, cut-off, fence."""
    v = SimulatedVehicle(tick_s=0.001)
    ep, c = rig(vehicle=v)
    ss = _sys_status(c)
    assert ss.onboard_control_sensors_present == SENSORS
    for absent in ("GPS", "3D_GYRO", "3D_ACCEL", "3D_MAG", "RC_RECEIVER"):
        assert not ss.onboard_control_sensors_present & getattr(
            mav, f"MAV_SYS_STATUS_SENSOR_{absent}"), absent
    for bit in (mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION, mav.MAV_SYS_STATUS_AHRS,
                mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, mav.MAV_SYS_STATUS_GEOFENCE,
                mav.MAV_SYS_STATUS_PREARM_CHECK):
        assert _has(ss, bit), bit
    assert not ss.onboard_control_sensors_enabled & mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    # tilted on the pad: not armable, and arming says why
    v.set_attitude(0.35, 0.0, 0.0)
    ss = _sys_status(c)
    assert not _has(ss, mav.MAV_SYS_STATUS_PREARM_CHECK)
    assert _has(ss, mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION)
    assert c.command(ARM, 1, pad=NAN) == mav.MAV_RESULT_DENIED
    assert "tilted 20.1 deg > 10 deg" in c.text("arm refused")
    v.set_attitude(0.0, 0.0, 0.0)
    assert _has(_sys_status(c), mav.MAV_SYS_STATUS_PREARM_CHECK)
    # mocap lost: position, attitude estimate and pre-arm all unhealthy
    v.set_pose_fresh(False)
    ss = _sys_status(c)
    for bit in (mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION, mav.MAV_SYS_STATUS_AHRS,
                mav.MAV_SYS_STATUS_PREARM_CHECK):
        assert not _has(ss, bit), bit
    v.set_pose_fresh(True)
    time.sleep(0.3)  # the estimate settles
    assert _has(_sys_status(c), mav.MAV_SYS_STATUS_PREARM_CHECK)
    # a latched cut-off: the drive is not healthy and nothing is armable until reset
    assert c.command(ARM, 0, 21196, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    ss = _sys_status(c)
    assert not _has(ss, mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
    assert not _has(ss, mav.MAV_SYS_STATUS_PREARM_CHECK)
    assert c.command(ARM, 0, pad=NAN) == mav.MAV_RESULT_ACCEPTED  # the reset
    ss = _sys_status(c)
    assert _has(ss, mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
    assert _has(ss, mav.MAV_SYS_STATUS_PREARM_CHECK)
    assert c.command(ARM, 1, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    ss = _sys_status(c)
    assert ss.onboard_control_sensors_enabled & mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS


def _mavproxy_fence_says(messages: list[Any]) -> list[str]:
    """MAVProxy's fence module on SYS_STATUS (healthy starts True; a clear health bit
    says "fence breach")."""
    said, healthy = [], True
    bits = mav.MAV_SYS_STATUS_GEOFENCE
    for m in messages:
        now = (m.onboard_control_sensors_health & bits) == bits
        if healthy and not now:
            said.append("fence breach")
        elif not healthy and now:
            said.append("fence OK")
        healthy = now
    return said


def test_no_fence_breach_on_connect_but_outside_the_fence_is_one(rig: Rig) -> None:
    ep, c = rig()
    msgs = [c.wait("SYS_STATUS", timeout=3) for _ in range(2)]
    assert _mavproxy_fence_says(msgs) == []
    ep2, c2 = rig(vehicle=SimulatedVehicle(tick_s=0.001, start_pos=(0.2, 0.0, 0.0)))
    ss = c2.wait("SYS_STATUS", timeout=3)
    assert _mavproxy_fence_says([ss]) == ["fence breach"]  # 20 cm out of a 15 cm fence
    assert c2.command(ARM, 1) == mav.MAV_RESULT_DENIED
    assert "outside the geofence" in c2.text("arm refused")


# ------------------------------------------------------------------ 5. refusals seen
def test_every_refusal_has_its_statustext_before_its_ack(rig: Rig) -> None:
    """Five refused arms in a row: five reasons, each ahead of its ACK, and a
    retransmission (confirmation 1) repeats the reason with the ACK."""
    v = SimulatedVehicle(tick_s=0.001)
    v.set_pose_fresh(False)
    ep, c = rig(vehicle=v)
    c.clear()
    for _ in range(5):
        c.mav.command_long_send(1, 1, ARM, 0, 1, NAN, NAN, NAN, NAN, NAN, NAN)
    c.mav.command_long_send(1, 1, ARM, 1, 1, NAN, NAN, NAN, NAN, NAN, NAN)
    order: list[str] = []
    deadline = time.monotonic() + 4
    while order.count("ACK") < 6 and time.monotonic() < deadline:
        c.pump()
        for m in c.inbox:
            if m.get_type() == "COMMAND_ACK" and m.command == ARM:
                order.append("ACK")
            elif m.get_type() == "STATUSTEXT" and "pose stale" in text_of(m):
                order.append("TEXT")
        c.inbox.clear()
    assert order == ["TEXT", "ACK"] * 6


def test_under_signing_the_arm_refusal_is_seen_despite_polls(rig: Rig, tmp_path: Path
                                                            ) -> None:
    """A client without the key polls (REQUEST_MESSAGE, 10 Hz) and asks to arm: the
    arm's refusal reaches the operator (the old 1/s limit gave it to the polls)."""
    key = signing.generate_key(tmp_path / "k.key")
    ep, c = rig(key=key, client_key=key)
    addr = ep.conn.port.getsockname()
    plain = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    c.clear()
    for i in range(12):
        msg = plain.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 242, *[NAN] * 6)
        c.conn.port.sendto(msg.pack(plain), addr)
        if i == 6:
            arm = plain.command_long_encode(1, 1, ARM, 0, 1, *[NAN] * 6)
            c.conn.port.sendto(arm.pack(plain), addr)
        time.sleep(0.1)
    texts = []
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline and not any("command 400" in t for t in texts):
        c.pump()
        texts += [text_of(m) for m in c.inbox if m.get_type() == "STATUSTEXT"]
        c.inbox.clear()
    assert "unsigned command 400 refused: signing required" in texts
    assert sum("command 512" in t for t in texts) == 12  # each poll told too
    assert state_of(c.heartbeat()) == State.STANDBY


class LaggingVehicle(SimulatedVehicle):
    """Reports its latched cut-off 80 ms late, as the rig's 20 Hz snapshot does."""

    lag_s = 0.08

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.killed_at: float | None = None

    def kill(self) -> tuple[bool, str]:
        self.killed_at = time.monotonic()
        return super().kill()

    def cutoff(self) -> tuple[str, float] | None:
        if self.killed_at is not None and time.monotonic() - self.killed_at < self.lag_s:
            return None
        return super().cutoff()


def test_kill_statustext_gives_the_latched_ticks_time(rig: Rig) -> None:
    v = LaggingVehicle(tick_s=0.001)
    ep, c = rig(vehicle=v)
    _take_off(c)
    time.sleep(0.3)
    c.clear()
    assert c.command(ARM, 0, 21196, pad=NAN) == mav.MAV_RESULT_ACCEPTED
    st = c.wait("STATUSTEXT", lambda m: "CUT-OFF: kill" in text_of(m))
    told = float(text_of(st).split("t=")[1].rstrip("s"))
    latched = v.cutoff()
    assert latched is not None and told == pytest.approx(latched[1], abs=5e-4)
    assert sum("CUT-OFF" in text_of(m) for m in c.inbox if m.get_type() == "STATUSTEXT") == 0


# ------------------------------------------------------------------ 6. MAVProxy's wp x 1e7
WPL = """QGC WPL 110
0\t1\t1\t16\t0.3\t0\t0\t0\t0.0\t0.0\t-0.10\t1
1\t0\t1\t16\t0\t0\t0\t0\t0.06\t-0.08\t-0.12\t1
2\t0\t1\t16\t0.3\t0\t0\t0\t0.12\t0.0\t-0.10\t1
"""


def _mavproxy_wp_load(c: Client, path: Path) -> Any:
    """MAVProxy's ``wp load``: mavwp reads the file as MISSION_ITEMs, and each requested
    item goes out as MISSION_ITEM_INT with x, y multiplied by 1e7 (whatever the frame);
    the MISSION_ACK."""
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader(target_system=1, target_component=1)
    loader.load(str(path))
    c.clear()
    c.mav.mission_count_send(1, 1, loader.count(), mav.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 8
    while time.monotonic() < deadline:
        c.pump()
        for i, m in enumerate(c.inbox):
            if m.get_type() == "MISSION_ACK":
                c.inbox[: i + 1] = [x for x in c.inbox[:i] if x.get_type() == "STATUSTEXT"]
                return m
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                del c.inbox[: i + 1]
                w = loader.wp(m.seq)
                c.mav.mission_item_int_send(1, 1, w.seq, w.frame, w.command, w.current,
                                            w.autocontinue, w.param1, w.param2, w.param3,
                                            w.param4, int(w.x * 1.0e7), int(w.y * 1.0e7), w.z,
                                            mav.MAV_MISSION_TYPE_MISSION)
                break
    raise AssertionError("no MISSION_ACK")


def test_mavproxy_wp_load_local_mission_is_read_at_1e7(rig: Rig, tmp_path: Path) -> None:
    """The same three waypoints as the spec-scaled MISSION: accepted at 1e7 and said so,
    planned in metres exactly as the spec upload is, downloaded at 1e7 again (MAVProxy's
    ``wp list`` divides by 1e7)."""
    ep, c = rig()
    wpl = tmp_path / "m.txt"
    wpl.write_text(WPL)
    ack = _mavproxy_wp_load(c, wpl)
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    assert "read as metres x 1e7" in c.text("mission: local")
    assert ep.mission is not None
    assert ep.mission.waypoints.ravel().tolist() == pytest.approx(
        [0.0, 0.0, 0.10, 0.06, 0.08, 0.12, 0.12, 0.0, 0.10], abs=1e-6)
    c.mav.mission_request_int_send(1, 1, 1, 0)
    it = c.wait("MISSION_ITEM_INT")
    assert (it.x, it.y) == (600000, -800000)
    # the spec's client still gets the spec: the same mission at 1e4, no remark
    c.clear()
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    assert ep.mission.waypoints[1].tolist() == pytest.approx([0.06, 0.08, 0.12])
    assert not any("x 1e7" in text_of(m) for m in c.inbox if m.get_type() == "STATUSTEXT")
    c.mav.mission_request_int_send(1, 1, 1, 0)
    assert (c.wait("MISSION_ITEM_INT").x, 600) == (600, 600)


def test_xy_scale_rule_edges() -> None:
    """The spec unless its reading is absurd (> 10 m) and 1e7 fits the volume; a spec
    mission just outside the volume is never shrunk into it."""
    from hil.daemon.missions import INT_SCALE, MAVPROXY_INT_SCALE, MissionItem, local_xy_scale

    vol = ((-0.15, 0.15), (-0.15, 0.15), (0.0, 0.3))

    def items(*xy: tuple[int, int]) -> list[MissionItem]:
        return [MissionItem(i, 1, 16, 0, 0, 0, 0, x / INT_SCALE, y / INT_SCALE, -0.1,
                            raw_xy=(x, y)) for i, (x, y) in enumerate(xy)]

    assert local_xy_scale(items((0, 0), (1200, -800)), vol) == INT_SCALE  # 12 cm, 8 cm
    assert local_xy_scale(items((0, 0), (1200000, -800000)), vol) == MAVPROXY_INT_SCALE
    assert local_xy_scale(items((0, 0), (2000, 0)), vol) == INT_SCALE  # 20 cm: refused later
    assert local_xy_scale(items((0, 0), (90_000, 0)), vol) == INT_SCALE  # 9 m: not absurd
    assert local_xy_scale(items((0, 0), (100_001, 0)), vol) == MAVPROXY_INT_SCALE  # 1 cm
    assert local_xy_scale(items((0, 0), (2_000_000, 0)), vol) == INT_SCALE  # 20 cm at 1e7
    assert local_xy_scale(items((0, 0), (1000, 0)), vol) == INT_SCALE  # ambiguous: the spec
    legacy = [MissionItem(0, 1, 16, 0, 0, 0, 0, 50.0, 0.0, -0.1)]  # MISSION_ITEM: floats
    assert local_xy_scale(legacy, vol) == INT_SCALE


# ------------------------------------------------------------------ no input stops it
def test_fuzzed_commands_all_get_an_ack(rig: Rig) -> None:
    """400 COMMAND_LONG/COMMAND_INT of the handled commands (and a few others) with
    random, NaN, infinite and huge params: every one is answered, nothing raises."""
    import random

    rnd = random.Random(15)
    cmds = [ARM, SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
            mav.MAV_CMD_DO_LAND_START, mav.MAV_CMD_MISSION_START,
            mav.MAV_CMD_DO_FLIGHTTERMINATION, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            mav.MAV_CMD_GET_HOME_POSITION, mav.MAV_CMD_DO_SET_SERVO, 0, 65535]
    specials = [NAN, math.inf, -math.inf, 0.0, 1.0, -1.0, 4.0, 21196.0, 3.4e38, -3.4e38]

    def value() -> float:
        return rnd.choice(specials) if rnd.random() < 0.5 else rnd.uniform(-1e4, 1e4)

    ep, c = rig()
    assert upload_mission(c, MISSION).type == mav.MAV_MISSION_ACCEPTED
    for i in range(400):
        cmd = rnd.choice(cmds)
        p = [value() for _ in range(7)]
        c.pump(0.0)
        if i % 2:
            c.mav.command_long_send(1, 1, cmd, 0, *p)
        else:
            xy = [rnd.randrange(-2**31, 2**31) for _ in range(2)]
            c.mav.command_int_send(1, 1, 1, cmd, 0, 0, *p[:4], *xy, p[6])
        c.wait("COMMAND_ACK", lambda m, k=cmd: m.command == k, timeout=2)
    assert ep.stats().get("internal_errors", 0) == 0
    c.heartbeat()  # still serving

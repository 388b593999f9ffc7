"""The real MAVSDK client (the ``mavsdk`` wheel's native library) flies the daemon's
endpoint over 127.0.0.1, unmodified: connect, health, arm, take off to 0.10 m,
mission_raw upload and start, progress, hold, land, landed_state ON_GROUND, disarm.

Against a SimulatedVehicle (the endpoint and the lifecycle are the real ones), against
the daemon with its robot stepped in the loop (``--world lockstep``: the full physics,
default config, on any machine), and against the real-time daemon (the 10 kHz loop and
the world process; skipped on a machine that stalls): every call MAVSDK makes must come
back Success. MAVSDK's ``health_all_ok`` needs a GPS fix,
gyro, accelerometer and magnetometer, none of which the robot has, and the daemon does
not claim them: the test waits for what is true instead (armable, local position, home)
and asserts ``health_all_ok`` stays False.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from hil.daemon.mavlink_endpoint import MavlinkEndpoint
from hil.daemon.missions import INT_SCALE
from hil.daemon.state import State
from hil.daemon.vehicle import SimulatedVehicle
from tests.support.mavlink import free_udp_port

mavsdk = pytest.importorskip(
    "mavsdk", reason="the mavsdk wheel (pip install mavsdk) is not installed")
try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
except (ImportError, OSError) as exc:  # a wheel without its native library
    pytest.skip(f"mavsdk's native binding cannot load: {exc}", allow_module_level=True)

WAIT = 15.0  # per step: generous for a loaded machine


async def _until(what: str, get: Callable[[], Awaitable[Any]], ok: Callable[[Any], bool],
                 timeout: float = WAIT) -> Any:
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = await get()
        if ok(last):
            return last
        await asyncio.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s (last: {last})")


def _waypoint(seq: int, n: float, e: float, d: float, hold: float = 0.0) -> Any:
    """A MAV_FRAME_LOCAL_NED NAV_WAYPOINT as mission_raw takes it: x, y by the spec, x 1e4."""
    return MissionItem(seq, 1, 16, int(seq == 0), 1, hold, 0.0, 0.0, 0.0,
                       round(n * INT_SCALE), round(e * INT_SCALE), d, 0)


def _fly_against(vehicle: Any, tmp_path: Path, cfg: Any = None) -> MavlinkEndpoint:
    port = free_udp_port()
    ep = MavlinkEndpoint(vehicle, f"udpout:127.0.0.1:{port}", cfg=cfg, telemetry_hz=20.0,
                         params_file=tmp_path / "params.toml")
    ep.start()
    try:
        asyncio.run(asyncio.wait_for(_fly(port, ep), 240))
    finally:
        ep.stop()
    assert ep.stats().get("internal_errors", 0) == 0
    assert ep.lifecycle.state == State.STANDBY
    return ep


def test_mavsdk_flies_take_off_mission_hold_land_disarm(tmp_path: Path) -> None:
    _fly_against(SimulatedVehicle(tick_s=0.001, speed_m_s=0.5), tmp_path)


@pytest.mark.rt
def test_mavsdk_flies_the_real_daemon(tmp_path: Path, real_daemon) -> None:
    """The acceptance sequence on the daemon's own loop and world, default config."""
    from tests.support.realtime import skip_if_the_daemon_stalled

    rig, cfg = real_daemon
    try:
        _fly_against(rig, tmp_path, cfg)
    except AssertionError:
        skip_if_the_daemon_stalled(rig)  # a stalled machine, not the protocol
        raise


@pytest.mark.rt
def test_mavsdk_flies_the_lockstep_daemon(tmp_path: Path, lockstep_daemon) -> None:
    """The acceptance sequence on the full physics, default config, on any machine: the
    daemon's loop steps the robot itself (``--world lockstep``), so no stall skips it."""
    rig, cfg = lockstep_daemon
    _fly_against(rig, tmp_path, cfg)
    assert rig.cutoff() is None


async def _fly(port: int, ep: MavlinkEndpoint) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        drone = await sdk.first_autopilot(timeout_s=WAIT)
        assert drone is not None, "MAVSDK found no autopilot"
        tel, act, mis = TelemetryAsync(drone), ActionAsync(drone), MissionRawAsync(drone)

        health = await _until("armable, local position and home", tel.health,
                              lambda h: h.is_armable and h.is_local_position_ok
                              and h.is_home_position_ok)
        assert not health.is_global_position_ok and not health.is_gyrometer_calibration_ok
        assert await tel.health_all_ok() is False  # no GPS/IMU is claimed
        await _until("flight mode READY", tel.flight_mode, lambda m: m == FlightMode.READY)
        await _until("landed state", tel.landed_state, lambda s: s == LandedState.ON_GROUND)

        await act.arm()
        await _until("armed", tel.armed, bool)
        await act.set_takeoff_altitude(0.10)
        await act.takeoff()
        await _until("hovering at 10 cm", tel.position_velocity_ned,
                     lambda pv: abs(pv.position.down_m + 0.10) < 2e-3)
        await _until("HOLD after the take-off", tel.flight_mode, lambda m: m == FlightMode.HOLD)
        assert await tel.in_air()

        items = [_waypoint(0, 0.0, 0.0, -0.10, 0.3), _waypoint(1, 0.05, -0.05, -0.12),
                 _waypoint(2, 0.10, 0.0, -0.12), _waypoint(3, 0.06, 0.04, -0.10, 0.3)]
        await mis.upload_mission(items)
        await mis.start_mission()
        await _until("MISSION", tel.flight_mode, lambda m: m == FlightMode.MISSION, 3)
        seen = set()

        async def progress() -> Any:
            p = await mis.mission_progress()
            seen.add(p.current)
            return p

        await _until("mission progress past waypoint 1", progress, lambda p: p.current >= 2)
        await act.hold()
        await _until("HOLD", tel.flight_mode, lambda m: m == FlightMode.HOLD, 3)
        assert not await mis.is_mission_finished()
        assert max(seen) >= 2

        await act.land()
        await _until("LAND", tel.flight_mode, lambda m: m == FlightMode.LAND, 3)
        await _until("on the ground", tel.landed_state, lambda s: s == LandedState.ON_GROUND, 30)
        await act.disarm()
        await _until("disarmed", tel.armed, lambda a: not a)
        assert not await tel.in_air()

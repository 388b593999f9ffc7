"""The real MAVProxy (``mavproxy.py``, unmodified, a subprocess driven through its stdin)
flies the daemon's endpoint over 127.0.0.1 with its own commands: ``arm throttle``,
``takeoff 0.1``, ``wp load FILE``, ``mode auto``, ``mode loiter``, ``land``, ``disarm``.

MAVProxy's ``mode`` needs pymavlink's name table for the vehicle type; for the daemon's
flapping wing that is the entry ``python -m hil.daemon.mode_map --install`` writes, put
here in the subprocess's own HOME (``tests`` never touch the user's). Without it
MAVProxy answers ``mode auto`` locally with "No mode mapping available" (asserted
below). After the session MAVProxy's own telemetry log (``mav.tlog``) is read back: the
daemon's HEARTBEAT modes, MISSION_ITEM_REACHED and landed states as MAVProxy got them.

Against a SimulatedVehicle (the endpoint and the lifecycle are the real ones), and
against the real daemon rig (the 10 kHz loop and the world process, default config).
MAVProxy is not in the ``test`` extra: its wheel pulls in opencv-python, vtk and
matplotlib; ``pip install MAVProxy`` (1.8.75 tried) to run these.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.daemon import mode_map
from hil.daemon.mavlink_endpoint import MavlinkEndpoint
from hil.daemon.state import Mode, State
from hil.daemon.vehicle import SimulatedVehicle
from tests.support.mavlink import free_udp_port

pytestmark = pytest.mark.rt  # spawns MAVProxy

pytest.importorskip("MAVProxy", reason="MAVProxy is not installed (pip install MAVProxy)")
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or \
    shutil.which("mavproxy.py")
if MAVPROXY is None:
    pytest.skip("MAVProxy's mavproxy.py script is not on PATH", allow_module_level=True)

SESSION_S = 80.0  # the whole MAVProxy session, start to disarm
MODULES = "wp,arm,mode,cmdlong,param,misc"  # MAVProxy's own modules the session uses

# four local waypoints (NED, m), hold 0.3 s at the ends: QGC WPL 110, MAV_FRAME_LOCAL_NED
WPL = """QGC WPL 110
0\t1\t1\t16\t0.3\t0\t0\t0\t0.0\t0.0\t-0.10\t1
1\t0\t1\t16\t0\t0\t0\t0\t0.05\t-0.05\t-0.12\t1
2\t0\t1\t16\t0\t0\t0\t0\t0.10\t0.0\t-0.12\t1
3\t0\t1\t16\t0.3\t0\t0\t0\t0.06\t0.04\t-0.10\t1
"""


class MavProxy:
    """``mavproxy.py`` listening on 127.0.0.1:port; commands through stdin, its output
    kept line by line. ``close()`` always ends it (terminate, then kill)."""

    def __init__(self, port: int, home: Path, mode_names: bool = True) -> None:
        home.mkdir(parents=True, exist_ok=True)
        if mode_names:
            mode_map.install(home / ".pymavlink" / "custom_mode_map.json")
        env = {k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")}
        env.update(HOME=str(home), PYTHONUNBUFFERED="1")
        self.dir = home
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self.proc = subprocess.Popen(
            [sys.executable, "-u", MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--mav20",
             f"--default-modules={MODULES}", "--state-basedir", str(home)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, cwd=home, env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line.rstrip())

    def output(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def send(self, command: str) -> int:
        """Type ``command``; the number of output lines before it (for :meth:`expect`)."""
        with self._lock:
            mark = len(self.lines)
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def expect(self, pattern: str, since: int = 0, timeout: float = 15.0) -> str:
        """The first output line from ``since`` on matching ``pattern``."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                hit = next((x for x in self.lines[since:] if rx.search(x)), None)
            if hit is not None:
                return hit
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"MAVProxy never printed /{pattern}/ within {timeout} s;"
                                     f" its output:\n{self.output()[-3000:]}")
            time.sleep(0.05)

    def close(self) -> None:
        """End MAVProxy; what it printed while it served is ``session_output``."""
        with self._lock:
            self.session_lines = len(self.lines)
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            except OSError:
                pass
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(2)


def _until(what: str, cond: Callable[[], Any], timeout: float, mp: MavProxy) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if v := cond():
            return v
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout} s; MAVProxy's output:\n"
                         f"{mp.output()[-3000:]}")


def _tlog(path: Path) -> list[Any]:
    """What MAVProxy received, from its telemetry log."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() == 1 and m.get_type() != "BAD_DATA":
            out.append(m)
    return out


def _session(ep: MavlinkEndpoint, vehicle: Any, port: int, tmp_path: Path,
             climb_s: float) -> list[Any]:
    """The acceptance sequence from MAVProxy's own commands; MAVProxy's tlog."""
    wpl = tmp_path / "mission.txt"
    wpl.write_text(WPL)
    mp = MavProxy(port, tmp_path / "mavproxy")
    t_end = time.monotonic() + SESSION_S
    left = lambda: max(1.0, t_end - time.monotonic())  # noqa: E731
    try:
        mp.expect(r"Received \d+ parameters", timeout=min(30.0, left()))
        mp.expect(r"^READY> |READY>", timeout=5.0)  # the mode's name, from the map

        since = mp.send("arm throttle")
        mp.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", since, timeout=min(20.0, left()))
        _until("armed", lambda: ep.state == State.ARMED, 5.0, mp)

        since = mp.send("takeoff 0.1")
        mp.expect(r"NAV_TAKEOFF: ACCEPTED", since, timeout=5.0)
        _until("hovering at 10 cm", lambda: ep.lifecycle.mode == Mode.LOITER and abs(
            float(vehicle.telemetry()["pos"][2]) - 0.10) < 3e-3, min(climb_s, left()), mp)
        mp.expect(r"LOITER>|Mode LOITER", since, timeout=5.0)

        since = mp.send(f"wp load {wpl}")
        mp.expect(r"(Sent all 4|Loaded 4 waypoints? in)", since, timeout=min(20.0, left()))
        _until("the mission uploaded", lambda: ep.mission is not None, 5.0, mp)

        since = mp.send("mode auto")
        mp.expect(r"DO_SET_MODE: ACCEPTED", since, timeout=5.0)
        mp.expect(r"AUTO>|Mode AUTO", since, timeout=5.0)  # the prompt names the mode
        mp.expect(r"waypoint 2", since, timeout=min(25.0, left()))  # MISSION_CURRENT moved on

        since = mp.send("mode loiter")
        mp.expect(r"DO_SET_MODE: ACCEPTED", since, timeout=5.0)
        _until("LOITER (hold)", lambda: ep.lifecycle.mode == Mode.LOITER, 5.0, mp)

        since = mp.send("land")
        mp.expect(r"ACCEPTED", since, timeout=5.0)
        _until("landed and disarmed by touchdown", lambda: ep.state == State.STANDBY,
               min(30.0, left()), mp)
        since = mp.send("disarm")
        mp.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", since, timeout=5.0)
        mp.expect(r"DISARMED", 0, timeout=5.0)
        time.sleep(1.2)  # a 1 Hz heartbeat and EXTENDED_SYS_STATE after the touchdown
    finally:
        mp.close()
    assert time.monotonic() < t_end + 10.0
    # MAVProxy's own exit may print a traceback of its threads ("Clean shutdown
    # impossible, forcing an exit"): only what it printed while serving is judged
    served = mp.lines[:mp.session_lines]
    assert not any("Traceback" in x for x in served), "\n".join(served[-60:])
    return _tlog(mp.dir / "mav.tlog")


def _check_tlog(msgs: list[Any]) -> None:
    """The daemon's telemetry as MAVProxy received it: armed, took off, mission
    progressed (MISSION_ITEM_REACHED 0, 1 in order, MISSION_CURRENT on to 2), held
    (PAUSED), landed, disarmed."""
    from pymavlink.dialects.v20 import common as mav

    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb and all(m.type == mav.MAV_TYPE_FLAPPING_WING for m in hb)
    names = mode_map.mode_names()
    seen = [names.get(m.custom_mode) for m in hb]
    order = [x for i, x in enumerate(seen) if i == 0 or seen[i - 1] != x]
    for a, b in (("READY", "TAKEOFF"), ("TAKEOFF", "LOITER"), ("LOITER", "AUTO"),
                 ("AUTO", "LOITER"), ("LOITER", "LAND"), ("LAND", "READY")):
        assert f"{a},{b}" in ",".join(order), order
    assert any(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED for m in hb)
    assert not hb[-1].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    reached = [m.seq for m in msgs if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached[:2] == [0, 1], reached  # in order, each once
    assert reached == sorted(set(reached)), reached
    cur = [(m.seq, m.mission_state) for m in msgs if m.get_type() == "MISSION_CURRENT"]
    assert (2, mav.MISSION_STATE_ACTIVE) in cur, cur  # flying to waypoint 2 ...
    assert cur[-1][1] in (mav.MISSION_STATE_PAUSED, mav.MISSION_STATE_COMPLETE), cur  # held
    landed = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert mav.MAV_LANDED_STATE_IN_AIR in landed
    assert landed[-1] == mav.MAV_LANDED_STATE_ON_GROUND
    z = [m.z for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert min(z) < -0.09  # it flew (NED: up is negative)


def _endpoint(vehicle: Any, tmp_path: Path, cfg: Any = None) -> tuple[MavlinkEndpoint, int]:
    port = free_udp_port()
    ep = MavlinkEndpoint(vehicle, f"udpout:127.0.0.1:{port}", cfg=cfg, telemetry_hz=20.0,
                         params_file=tmp_path / "params.toml")
    ep.start()
    return ep, port


def test_mavproxy_without_the_mode_names_has_no_mode_command(tmp_path: Path) -> None:
    """Why the map exists: pymavlink knows no modes for a generic flapping wing, so
    MAVProxy refuses ``mode auto`` (and ``mode 4``) itself, nothing is sent."""
    ep, port = _endpoint(SimulatedVehicle(tick_s=0.001), tmp_path)
    mp = MavProxy(port, tmp_path / "bare", mode_names=False)
    try:
        mp.expect(r"Received \d+ parameters", timeout=30.0)
        for cmd in ("mode auto", "mode 4"):
            mp.expect(r"No mode mapping available", mp.send(cmd), timeout=5.0)
        time.sleep(0.5)
        assert "DO_SET_MODE" not in mp.output()
    finally:
        mp.close()
        ep.stop()


def _fly(vehicle: Any, tmp_path: Path, cfg: Any = None, climb_s: float = 10.0,
         on_failure: Callable[[], None] = lambda: None) -> None:
    """MAVProxy's sequence against ``vehicle``; ``on_failure`` runs before a failed
    step's assertion goes on (a real-time rig skips there on a measured stall)."""
    ep, port = _endpoint(vehicle, tmp_path, cfg)
    try:
        msgs = _session(ep, vehicle, port, tmp_path, climb_s=climb_s)
    except AssertionError:
        on_failure()
        raise
    finally:
        ep.stop()
    assert ep.stats().get("internal_errors", 0) == 0
    _check_tlog(msgs)


def test_mavproxy_flies_arm_takeoff_wp_load_mode_auto_land_disarm(tmp_path: Path) -> None:
    _fly(SimulatedVehicle(tick_s=0.001, speed_m_s=0.3), tmp_path)


def test_mavproxy_flies_the_lockstep_daemon(tmp_path: Path, lockstep_daemon) -> None:
    """The acceptance sequence on the full physics, default config, on any machine."""
    rig, cfg = lockstep_daemon
    _fly(rig, tmp_path, cfg, climb_s=15.0)
    assert rig.cutoff() is None


def test_mavproxy_flies_the_real_daemon(tmp_path: Path, real_daemon) -> None:
    """The acceptance sequence on the daemon's own loop and world, default config."""
    from tests.support.realtime import skip_if_the_daemon_stalled

    rig, cfg = real_daemon
    # a stalled machine, not the protocol, is a skip with its figures
    _fly(rig, tmp_path, cfg, climb_s=15.0, on_failure=lambda: skip_if_the_daemon_stalled(rig))
    assert rig.cutoff() is None

"""A pymavlink ground station for the daemon's tests: ``Client`` (keeps what it
received, for ordered waits), the heartbeat's state, and a mission upload the way a
ground station does it, with the traj_1s mission in NED."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mav

from hil.daemon.mavlink_endpoint import open_link
from hil.daemon.missions import INT_SCALE
from hil.daemon.state import State

WAIT = 4.0


class Client:
    """A pymavlink ground station that keeps everything it received, for ordered waits."""

    def __init__(self, key: bytes | None = None) -> None:
        self.conn = open_link("udpin:127.0.0.1:0", 255, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.port = self.conn.port.getsockname()[1]
        # a test may not read for seconds while telemetry streams in: a full receive
        # buffer drops what arrives next (the very ACK a command waits for)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, link_id=7)
        self.inbox: list[Any] = []

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def pump(self, timeout: float = 0.05) -> None:
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            if m.get_type() != "BAD_DATA":
                self.inbox.append(m)
            m = self.conn.recv_match(blocking=False)

    def wait(self, kind: str, cond: Callable[[Any], bool] = lambda m: True,
             timeout: float = WAIT, keep: tuple[str, ...] = ()) -> Any:
        """The first ``kind`` matching ``cond``; what came before it is dropped, but the
        ``keep`` kinds (a command keeps the STATUSTEXT sent ahead of its ACK)."""
        deadline = time.monotonic() + timeout
        seen: Any = None
        while True:
            for i, m in enumerate(self.inbox):
                if m.get_type() == kind:
                    seen = m
                    if cond(m):
                        kept = [x for x in self.inbox[:i] if x.get_type() in keep]
                        self.inbox[: i + 1] = kept
                        return m
            if time.monotonic() > deadline:
                raise AssertionError(f"no {kind} matching within {timeout} s"
                                     f" (last {kind} seen: {seen})")
            self.pump()

    def clear(self) -> None:
        self.pump(0.0)
        self.inbox.clear()

    def command(self, cmd: int, *p: float, confirmation: int = 0, pad: float = 0.0) -> int:
        """Send COMMAND_LONG, the unused params ``pad`` (MAVSDK pads with NaN, MAVProxy
        with 0); the ACK's result."""
        args = list(p) + [pad] * (7 - len(p))
        self.pump(0.0)  # empty the socket first so the answer has room
        self.mav.command_long_send(1, 1, cmd, confirmation, *args)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, keep=("STATUSTEXT",)).result

    def text(self, contains: str, timeout: float = WAIT) -> str:
        return self.wait("STATUSTEXT", lambda m: contains in text_of(m), timeout).text

    def heartbeat(self, cond: Callable[[Any], bool] = lambda m: True) -> Any:
        return self.wait("HEARTBEAT", cond)

    def close(self) -> None:
        self.conn.close()


def until(cond: Callable[[], Any], timeout: float, step: float = 0.05) -> bool:
    """Poll ``cond`` until it holds (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return False


def first_heartbeat(c: Client, proc: Any, timeout: float = 240.0) -> bool:
    """Wait for a daemon subprocess ``proc`` (a ``Popen``) to talk: it warms up (JIT,
    world) first. False if it exited or stayed silent for ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            c.heartbeat()
            return True
        except AssertionError:
            continue
    return False


def arm_when_armable(c: Client) -> int:
    """Arm as a ground station does: once SYS_STATUS says the pre-arm checks pass (on a
    loaded machine a late world or loop makes the pose stale for a moment, and the
    estimate must settle again before arming); the ACK's result."""
    result = mav.MAV_RESULT_DENIED
    for _ in range(3):  # an operator retries a refusal whose reason has passed
        c.clear()
        c.wait("SYS_STATUS",
               lambda m: m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK,
               timeout=15.0)
        result = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result != mav.MAV_RESULT_DENIED:
            break
    return result


def text_of(m: Any) -> str:
    t = m.text
    return t.decode("ascii", "replace") if isinstance(t, bytes) else str(t)


def long_text(c: Client, starts: str, timeout: float = WAIT) -> tuple[int, str]:
    """(severity, text) of the STATUSTEXT beginning with ``starts``, reassembled from
    its MAVLink 2 chunks (id / chunk_seq) when it is longer than one message."""
    first = c.wait("STATUSTEXT", lambda m: text_of(m).startswith(starts), timeout)
    parts = [text_of(first)]
    seq = 1
    while first.id != 0 and len(parts[-1]) == 50:
        try:
            m = c.wait("STATUSTEXT", lambda m, s=seq: m.id == first.id and m.chunk_seq == s, 1.0)
        except AssertionError:
            break
        parts.append(text_of(m))
        seq += 1
    return int(first.severity), "".join(parts)


def state_of(m: Any) -> State:
    return State(m.custom_mode & 0xFF)


def upload_mission(c: Client, items: list[tuple[float, float, float, float]],
            frame: int = mav.MAV_FRAME_LOCAL_NED, skip_first: int = 0) -> Any:
    """Upload (x, y, z, hold) NED waypoints the way a ground station does; the MISSION_ACK.

    ``skip_first`` requests go unanswered to exercise the daemon's retries.
    """
    c.clear()
    c.mav.mission_count_send(1, 1, len(items), mav.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 2 * WAIT
    skipped = 0
    while time.monotonic() < deadline:
        c.pump()
        for i, m in enumerate(c.inbox):
            if m.get_type() == "MISSION_ACK":
                del c.inbox[: i + 1]
                return m
            if m.get_type() == "MISSION_REQUEST_INT":
                del c.inbox[: i + 1]
                if skipped < skip_first:
                    skipped += 1
                    break
                x, y, z, hold = items[m.seq]
                c.mav.mission_item_int_send(
                    1, 1, m.seq, frame, mav.MAV_CMD_NAV_WAYPOINT, int(m.seq == 0), 1,
                    hold, 0, 0, 0, round(x * INT_SCALE), round(y * INT_SCALE), z,
                    mav.MAV_MISSION_TYPE_MISSION)
                break
    raise AssertionError("no MISSION_ACK")


# traj_1s's waypoints in NED (x = N, y = -E, z = -D), short hovers
MISSION = [(0.0, 0.0, -0.10, 0.3), (0.06, -0.08, -0.12, 0.0), (0.12, 0.0, -0.10, 0.3)]


def px4_mode(m: Any) -> tuple[int, int]:
    """PX4's (main, sub) mode from a HEARTBEAT, decoded as MAVSDK does."""
    return (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF


# PX4 modes as (main, sub) and DO_SET_MODE's base mode as MAVSDK sends it
AUTO_READY, AUTO_TAKEOFF, AUTO_LOITER = (4, 1), (4, 2), (4, 3)
AUTO_MISSION, AUTO_LAND = (4, 4), (4, 6)
CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for a client to listen on)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port

"""MAVLink 2 endpoint of the ``hil-run`` daemon (pymavlink), in its own thread.

Why MAVLink: lab ground stations (MAVProxy, QGroundControl, MAVSDK, pymavlink scripts)
already speak it, so they connect to the rig unmodified. Why a thread of its own that
talks only to a :class:`~hil.daemon.vehicle.Vehicle`: nothing a ground station sends —
a burst of parameter reads, a mission upload, garbage — may delay the 10 kHz loop;
the endpoint never holds a lock the loop needs and never calls into it except through
the Vehicle's non-blocking calls.

Link. Default ``udpout:127.0.0.1:14550`` as in PX4/ArduPilot SITL: the daemon sends to
where ground stations listen and they answer to the port it sends from. Any pymavlink
connection string works (``udpin:0.0.0.0:14550``, ``tcpin:...``, a serial device). The
parser is always MAVLink 2 (common dialect), whatever the process environment says.

What it sends
  HEARTBEAT 1 Hz   and at once on every state or mode change; type
                   MAV_TYPE_FLAPPING_WING, autopilot MAV_AUTOPILOT_GENERIC, base_mode /
                   custom_mode / system_status from :mod:`hil.daemon.state`: custom_mode
                   = PX4 main mode << 16 | sub mode << 24 (AUTO.READY, TAKEOFF, LOITER,
                   MISSION, LAND), the low 16 bits state | cut-off cause << 8
  SYS_STATUS 1 Hz  sensors present / enabled / healthy that tell the truth (SENSORS:
                   mocap, attitude estimate, drive, geofence, pre-arm check); load =
                   loop TET/period; errors_comm = garbage + refused packets
  EXTENDED_SYS_STATE 1 Hz and at once on change: landed_state ON_GROUND, TAKEOFF,
                   IN_AIR, LANDING
  MISSION_CURRENT 1 Hz and at once on change (seq, total, mission_state); and
  MISSION_ITEM_REACHED once per waypoint as the flight passes it
  HOME_POSITION    when it changes (at arm) and on request
  AUTOPILOT_VERSION on request (CAPABILITIES: what the endpoint does)
  ATTITUDE, LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED (the reference) at
                   ``telemetry_hz`` (default 20; SET_MESSAGE_INTERVAL changes it)
  STATUSTEXT       cut-offs (CRITICAL), refusals (WARNING, ahead of their COMMAND_ACK,
                   every time), transitions (INFO); texts longer than 50 chars are
                   chunked with id/chunk_seq (MAVLink 2)

Frames. Our world is z up (x forward, y left); MAVLink local is NED:
N = x, E = −y, D = −z (velocities alike). Attitude: body (x fwd, y left, z up) →
FRD, so roll_NED = roll, pitch_NED = −pitch, yaw_NED = −yaw (ZYX Euler); body rates
p, −q, −r.

Commands (COMMAND_LONG, also COMMAND_INT), each answered with COMMAND_ACK
  MAV_CMD_COMPONENT_ARM_DISARM  param1=1 arm (refused unless the pre-arm checks pass);
                                param1=0 disarm — or, in CUTOFF, the explicit reset
                                of the latch (TEMPORARILY_REJECTED while the cause
                                persists); param2=21196 (force) = kill
  MAV_CMD_NAV_TAKEOFF           param7 = altitude above the floor, m
  MAV_CMD_NAV_LAND, MAV_CMD_DO_LAND_START (what MAVProxy's ``land`` sends)
  MAV_CMD_MISSION_START         fly the uploaded mission
  MAV_CMD_DO_SET_MODE           PX4's: param1 with CUSTOM_MODE_ENABLED, param2 main
                                mode AUTO (4), param3 sub mode LOITER (3) = hold,
                                MISSION (4, or 0) = fly the mission, LAND (6); or
                                param2 a whole PX4 custom_mode (>= 2^16; MAVProxy's
                                ``mode auto`` with :mod:`hil.daemon.mode_map`)
  SET_MODE (message #11)        custom_mode a whole PX4 custom_mode, as DO_SET_MODE
  MAV_CMD_DO_FLIGHTTERMINATION  param1 > 0.5 = kill
  MAV_CMD_PREFLIGHT_STORAGE     param1: 0 read params file, 1 write it, 2 reset defaults
  MAV_CMD_SET_MESSAGE_INTERVAL / MAV_CMD_REQUEST_MESSAGE for the messages above;
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, MAV_CMD_GET_HOME_POSITION (legacy requests)
  anything else                 UNSUPPORTED
Result codes: ACCEPTED; DENIED (refused: illegal in this state, a pre-arm check, bad
parameter, unsigned); TEMPORARILY_REJECTED (busy with a mission transfer, or a reset
while the cause persists); UNSUPPORTED.

Missions: vehicle side of the mission protocol — MISSION_COUNT → MISSION_REQUEST_INT
per item (``mission_timeout_s`` each, ``mission_retries`` retries) → MISSION_ITEM_INT
(legacy MISSION_ITEM accepted too) → MISSION_ACK; download (MISSION_REQUEST_LIST) and
MISSION_CLEAR_ALL too. Items become a Flight by :mod:`hil.daemon.missions`; a refused
mission gets a MISSION_ACK error plus STATUSTEXT naming the limit.

Parameters: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET → PARAM_VALUE
(REAL32), table and ranges in :mod:`hil.daemon.params`. A refused PARAM_SET is answered
with the unchanged value plus a STATUSTEXT saying why.

Garbage: bytes that do not parse are dropped and counted (``stats()``); for datagram
links the parser is resynchronised at every datagram boundary, so a torn or random
datagram cannot swallow the next good one.
"""

from __future__ import annotations

import collections
import hashlib
import importlib.metadata
import ipaddress
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from hil.core.config import require, shipped, shipped_if_none
from hil.daemon import params as P
from hil.daemon import signing
from hil.daemon.commands import RigCommands
from hil.daemon.missions import (
    INT_SCALE,
    MissionError,
    MissionItem,
    build_flight,
    local_xy_scale,
    zup_to_ned,
)
from hil.daemon.state import (
    PX4_MAIN_AUTO,
    PX4_MAIN_NAMES,
    Lifecycle,
    Mode,
    State,
    inside_fence,
    prearm_failures,
)
from hil.daemon.vehicle import Vehicle
from hil.runtime.flight import Flight, FlightLimits

log = logging.getLogger(__name__)

FORCE_DISARM_MAGIC = 21196
MAX_MISSION_ITEMS = 256
STATUSTEXT_LEN = 50

# messages a ground station needs to keep the link, and the longest interval allowed
# (MAVLink's heartbeat is at least 1 Hz; QGroundControl and MAVProxy time a link out on it)
LINK_KEEPING_S = {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

# what MAV_CMD_REQUEST_MESSAGE answers (and SET_MESSAGE_INTERVAL streams, but
# AUTOPILOT_VERSION: a one-off)
_TELEMETRY_MSGS = (
    mav.MAVLINK_MSG_ID_ATTITUDE,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    mav.MAVLINK_MSG_ID_SYS_STATUS,
    mav.MAVLINK_MSG_ID_HEARTBEAT,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mav.MAVLINK_MSG_ID_HOME_POSITION,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT,
    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
)
# AUTOPILOT_VERSION capabilities: only what the endpoint does (no FTP, no offboard
# setpoints, no fence or rally missions, no terrain)
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
# a vehicle's notices (Vehicle.notices) as STATUSTEXT severities
NOTICE_SEVERITY = {"info": mav.MAV_SEVERITY_INFO, "warning": mav.MAV_SEVERITY_WARNING,
                   "error": mav.MAV_SEVERITY_ERROR}

# SYS_STATUS: the rig's one sensor is the mocap (position and attitude: VISION_POSITION,
# the attitude estimate from it: AHRS), the drive (MOTOR_OUTPUTS), the geofence the
# cut-off enforces, and the pre-arm checks. No IMU, magnetometer, GPS or RC: not claimed.
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_AHRS
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_GEOFENCE
           | mav.MAV_SYS_STATUS_PREARM_CHECK)
# the flight recorder (a vehicle that reports ``log_ok``): healthy unless this flight's
# log failed to be written (a full disk); back with the next flight's file
LOGGING = mav.MAV_SYS_STATUS_LOGGING
# the simulated world (hil-run --world loopback): the robot's propulsion and physics run in
# the world process; healthy while it keeps up with the wall clock
SIMULATED_WORLD = mav.MAV_SYS_STATUS_SENSOR_PROPULSION
# a signing refusal's STATUSTEXT is sent with every refused command; this caps a flood
UNSIGNED_TEXTS_PER_S = 20
# Commands a peer without a valid signature may not send while signing is on; any
# packet is refused, but these get a COMMAND_ACK DENIED so the operator sees why.
_COMMAND_MSGS = {mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT}


# --------------------------------------------------------------------------- frames
def position_to_ned(v: Sequence[float]) -> tuple[float, float, float]:
    """z-up world vector (x fwd, y left, z up) → NED (N = x, E = −y, D = −z)."""
    return zup_to_ned(v[0], v[1], v[2])


def attitude_to_ned(euler: Sequence[float]) -> tuple[float, float, float]:
    """z-up ZYX Euler (roll, pitch, yaw) of body FLU → NED/FRD: (roll, −pitch, −yaw).

    R_NED = T R T with T = diag(1, −1, −1) on both sides (world and body); conjugating
    a rotation about y or z by T reverses its angle, one about x keeps it.
    """
    return float(euler[0]), -float(euler[1]), -float(euler[2])


def rates_to_frd(rates: Sequence[float]) -> tuple[float, float, float]:
    """Body rates FLU (p, q, r) → FRD (p, −q, −r)."""
    return float(rates[0]), -float(rates[1]), -float(rates[2])


class BadUrl(ValueError):
    """A MAVLink connection string refused before anything is opened (one line)."""


NETWORK_KINDS = ("udpout", "udpin", "udp", "tcp", "tcpin")
LISTEN_KINDS = ("udpin", "udp", "tcpin")
URL_FORMS = "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial device"


def check_url(url: str) -> str:
    """Refuse, before the daemon builds anything, a connection string pymavlink would
    take and then fail on: an unknown form, a port outside 1..65535 (a listener may
    also take 0, any free port; ``udpout:127.0.0.1:99999`` logged a traceback 65 times
    a second), a host that does not resolve, a serial device that is absent or without
    pyserial. Returns ``url``."""
    if not isinstance(url, str) or not 1 <= len(url) <= 256 or any(
            ord(ch) < 33 for ch in url):
        raise BadUrl(f"{url!r:.80} is not a connection string ({URL_FORMS})")
    kind, sep, rest = url.partition(":")
    if sep and kind in NETWORK_KINDS:
        host, sep2, port_s = rest.rpartition(":")
        if not sep2 or not host or not port_s:
            raise BadUrl(f"{url!r}: expected {kind}:HOST:PORT")
        lo = 0 if kind in LISTEN_KINDS else 1  # a listener may take any free port (0)
        if not port_s.isdigit() or not lo <= int(port_s) <= 65535:
            raise BadUrl(f"{url!r}: port must be {lo}..65535, got {port_s!r:.20}")
        try:
            socket.getaddrinfo(host, int(port_s), socket.AF_INET, socket.SOCK_DGRAM)
        except (OSError, UnicodeError):
            raise BadUrl(f"{url!r}: cannot resolve host {host!r:.80}") from None
        return url
    if sep and kind.isalpha() and not kind.startswith("COM"):
        raise BadUrl(f"{url!r:.80}: unknown link kind {kind!r:.20} ({URL_FORMS})")
    device = url.split(",", 1)[0]  # a serial device, maybe DEVICE,BAUD
    if not device.startswith("/") and not device.upper().startswith("COM"):
        raise BadUrl(f"{url!r:.80} is not a connection string ({URL_FORMS})")
    import importlib.util

    if importlib.util.find_spec("serial") is None:
        raise BadUrl(f"{url!r:.80}: a serial link needs pyserial (pip install pyserial)")
    if not Path(device).exists():
        raise BadUrl(f"{url!r:.80}: no such serial device")
    return url


def open_link(url: str, sysid: int, compid: int) -> Any:
    """A pymavlink connection for ``url`` whose parser/encoder is MAVLink 2, common dialect.

    mavutil picks v1 or v2 from the MAVLINK20 environment variable at import; replacing
    ``conn.mav`` pins v2 (signing needs it) without touching global state. The string
    is checked first (:func:`check_url`, :class:`BadUrl`).
    """
    check_url(url)
    conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
    _bind_udpout_to_loopback(url, conn)
    conn.mav = mav.MAVLink(conn, srcSystem=sysid, srcComponent=compid, use_native=False)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False  # no auto-switch of protocol on the first byte
    return conn


def _bind_udpout_to_loopback(url: str, conn: Any) -> None:
    """A ``udpout:`` to a loopback ground station answers from 127.0.0.1 only.

    Left alone, the socket binds to 0.0.0.0 at its first send and takes commands from
    every interface; a station on another host is an explicit address and keeps the
    default route.
    """
    if not url.startswith("udpout:"):
        return
    host = url[len("udpout:"):].rsplit(":", 1)[0]
    try:
        loopback = ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return
    if loopback:
        conn.port.bind(("127.0.0.1", 0))


class Throttle:
    """At most one log line per ``period_s`` for one kind of failure, saying how many it
    held back: a link that fails on every send must not write 65 tracebacks a second."""

    def __init__(self, period_s: float = 10.0) -> None:
        self.period_s = period_s
        self._next = -math.inf
        self.held = 0
        self.seen = 0

    def due(self, now: float) -> int | None:
        """None while quiet; else how many were held back since the last line."""
        self.seen += 1
        if now < self._next:
            self.held += 1
            return None
        self._next = now + self.period_s
        held, self.held = self.held, 0
        return held


def _sw_version() -> int:
    """This package's version as AUTOPILOT_VERSION's flight_sw_version (major, minor,
    patch, FIRMWARE_VERSION_TYPE_DEV)."""
    try:
        parts = importlib.metadata.version("robobee-hil").split(".")
        nums = [int("".join(ch for ch in x if ch.isdigit()) or 0) for x in parts[:3]]
    except importlib.metadata.PackageNotFoundError:
        nums = [0, 0, 0]
    nums += [0] * (3 - len(nums))
    return ((nums[0] & 0xFF) << 24) | ((nums[1] & 0xFF) << 16) | ((nums[2] & 0xFF) << 8) | (
        mav.FIRMWARE_VERSION_TYPE_DEV)


def _to_bytes(text: str) -> bytes:
    return text.encode("ascii", "replace")


@dataclass
class _Progress:
    """A mission in flight: the waypoints' item numbers and when the flight passes them."""

    flight_name: str
    seqs: list[int]  # mission item seq of each waypoint, in order
    times: list[float]  # flight time at which each waypoint is reached, s
    reached: int = 0  # waypoints reported reached (MISSION_ITEM_REACHED sent)

    @classmethod
    def of(cls, flight: Flight, items: Sequence[MissionItem]) -> _Progress:
        """The first waypoint is where the flight starts (reached at t = 0), waypoint i at
        its knot (the minimum-snap plan passes through it then)."""
        seqs = [it.seq for it in items if it.command == mav.MAV_CMD_NAV_WAYPOINT]
        times = [0.0] + [float(k) for k in flight.knots[1:len(seqs)]]
        return cls(flight.name, seqs, times)


@dataclass
class _Upload:
    """A mission upload in progress (we are the requesting side)."""

    count: int
    peer: tuple[int, int]
    mission_type: int
    items: list[MissionItem] = field(default_factory=list)
    deadline: float = 0.0
    retries_left: int = 0


# MAVFTP (FILE_TRANSFER_PROTOCOL payload): a 12-byte header, then data
FTP_HEADER = 12
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7


class BadParam(ValueError):
    """A COMMAND_LONG/COMMAND_INT parameter the command cannot take (refused: DENIED)."""


def param(p: tuple[float, ...], n: int, what: str, *, default: float | None = None,
          integer: bool = False, lo: float = -math.inf, hi: float = math.inf) -> Any:
    """Parameter ``n`` (1-based, as the MAVLink spec numbers them), validated.

    NaN means "unused" (MAVSDK fills unused parameters with NaN): ``default`` then, or
    refused if the command needs the value. Infinite, out of [lo, hi], or fractional
    where an integer is meant: refused with a reason the operator sees.
    """
    v = float(p[n - 1])
    if math.isnan(v):
        if default is None:
            raise BadParam(f"{what}: param{n} is required, got NaN (unused)")
        return default
    if not math.isfinite(v) or not lo <= v <= hi:
        raise BadParam(f"{what}: param{n} must be in [{lo:g}, {hi:g}], got {v:g}")
    if integer:
        if v != round(v):
            raise BadParam(f"{what}: param{n} must be a whole number, got {v:g}")
        return int(v)
    return v


class MavlinkEndpoint:
    """The daemon's MAVLink 2 endpoint; see the module docstring for the protocol.

    ``start()`` opens nothing new and returns at once; the thread serves until
    ``stop()``. Thread-safe from outside: :meth:`statustext`, :meth:`call`,
    :meth:`stats`, :attr:`state`.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        url: str | None = None,
        *,
        limits: FlightLimits | None = None,
        cfg: Mapping[str, Any] | None = None,
        sysid: int | None = None,
        compid: int | None = None,
        telemetry_hz: float | None = None,
        heartbeat_hz: float | None = None,
        signing_key: bytes | None = None,
        allow_unsigned: Sequence[int] = tuple(signing.DEFAULT_ALLOW_UNSIGNED),
        params_file: str | Path | None = None,
        mission_timeout_s: float | None = None,
        mission_retries: int | None = None,
        lifecycle: Lifecycle | None = None,
        auto_boot: bool = True,
        poll_s: float = 0.01,
    ) -> None:
        # left out (None): the shipped [mavlink] values (configs/default.toml)
        url = shipped_if_none(url, "mavlink.url")
        sysid = shipped_if_none(sysid, "mavlink.sysid")
        compid = shipped_if_none(compid, "mavlink.compid")
        telemetry_hz = shipped_if_none(telemetry_hz, "mavlink.telemetry_hz")
        heartbeat_hz = shipped_if_none(heartbeat_hz, "mavlink.heartbeat_hz")
        mission_timeout_s = shipped_if_none(mission_timeout_s, "mavlink.mission_timeout_s")
        mission_retries = shipped_if_none(mission_retries, "mavlink.mission_retries")
        self.vehicle = vehicle
        self.url = url
        self.sysid, self.compid = int(sysid), int(compid)
        self.limits = limits if limits is not None else (
            FlightLimits.from_config(cfg) if cfg is not None else FlightLimits.shipped())
        self.cfg = cfg
        self.params_file = Path(params_file) if params_file is not None else None
        self.mission_timeout_s = float(mission_timeout_s)
        self.mission_retries = int(mission_retries)
        self.poll_s = float(poll_s)
        self.lifecycle = lifecycle if lifecycle is not None else Lifecycle(
            vehicle, None if cfg is None else cfg["mavlink"]["prearm_tilt_deg"])
        self._auto_boot = auto_boot
        self.mission: Flight | None = None
        self.mission_items: list[MissionItem] = []
        self._upload: _Upload | None = None
        self._intervals: dict[int, float] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0 / heartbeat_hz,
            mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            mav.MAVLINK_MSG_ID_ATTITUDE: 1.0 / telemetry_hz,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / telemetry_hz,
            mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.0 / telemetry_hz,
            # as PX4 streams them; each is also sent at once when it changes
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
            mav.MAVLINK_MSG_ID_HOME_POSITION: 0.0,  # on change and on request
        }
        self._default_intervals = dict(self._intervals)
        self._progress: _Progress | None = None  # the mission being flown
        self._mission_done = False  # the uploaded mission was flown to its end
        self._paused_seq: int | None = None  # left before its end, at this waypoint
        self._landed_sent: int | None = None  # EXTENDED_SYS_STATE last sent
        self._current_sent: tuple[int, int, int] | None = None  # MISSION_CURRENT last sent
        self._home_ned: tuple[float, float, float] | None = None
        self._unsigned_texts: collections.deque[float] = collections.deque()
        self._after_ack: list[int] = []  # messages a request asked for, sent after its ACK
        self._next_send: dict[int, float] = {}
        self._param_queue: collections.deque[int] = collections.deque()
        # the commands and parameters, shared with every other front end (the scope)
        self.commands = RigCommands(self.lifecycle)
        self.commands.param_listeners.append(self._announce_param)
        self._text_queue: collections.deque[tuple[int, str]] = collections.deque(maxlen=64)
        self._calls: collections.deque[tuple[Callable[[Lifecycle], Any], Future]] = (
            collections.deque())
        self._last_cmd: tuple[tuple[Any, ...], float, int, str | None] | None = None
        self._text_id = 0
        self._stats: dict[str, int] = collections.defaultdict(int)
        self._stats_lock = threading.Lock()
        self._tx_throttle = Throttle()
        self._loop_throttle = Throttle()
        self.signing_stats = signing.SigningStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t_start = time.monotonic()
        self._hb_sent: tuple[int, int, int] | None = None  # what the last HEARTBEAT said
        self._state_snapshot = self.lifecycle.state
        self.conn = open_link(url, self.sysid, self.compid)
        self._datagram = isinstance(self.conn, mavutil.mavudp)
        self._plain = mav.MAVLink(None, use_native=False)  # decodes refused packets
        self._plain.robust_parsing = True
        self.signed = signing_key is not None
        if signing_key is not None:
            signing.enable(self.conn.mav, signing_key, link_id=0, allow_unsigned=allow_unsigned)
        self._defaults = P.initial_values(cfg)
        self._last_upload: tuple[tuple[int, int], int, int] | None = None  # peer, count, result
        self._warm_planner()

    def _warm_planner(self) -> None:
        """Plan a trivial mission once now: the planner's first call compiles (0.4-1 s),
        which, in the first upload, outlasted MAVSDK's wait for the MISSION_ACK."""
        item = MissionItem(0, mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0,
                           0.0, 0.0, -0.1)
        try:
            build_flight([item], self._param_or_default, self.limits, name="warm-up")
        except MissionError:
            pass  # limits that refuse even a hover: the real upload will say why

    # ------------------------------------------------------------------ public
    def start(self) -> MavlinkEndpoint:
        """Start serving in a daemon thread; returns immediately."""
        if self._thread is not None:
            raise RuntimeError("endpoint already started")
        self._thread = threading.Thread(target=self._run, name="mavlink-endpoint", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread (bounded wait) and close the link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        try:
            self.conn.close()
        except OSError:
            pass

    def __enter__(self) -> MavlinkEndpoint:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def state(self) -> State:
        """Lifecycle state as of the endpoint's last loop iteration."""
        return self._state_snapshot

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """Queue a STATUSTEXT from any thread (sent by the endpoint thread)."""
        self._text_queue.append((severity, text))

    def call(self, fn: Callable[[Lifecycle], Any]) -> Future:
        """Run ``fn(lifecycle)`` in the endpoint thread (the lifecycle's only thread).

        The daemon uses it for transitions it originates itself, e.g.
        ``endpoint.call(lambda lc: lc.boot())`` after JIT warm-up, or a kill on SIGTERM.
        """
        fut: Future = Future()
        self._calls.append((fn, fut))
        return fut

    def stats(self) -> dict[str, int]:
        """Counters: rx/tx packets, garbage packets/bytes, signing refusals, ..."""
        with self._stats_lock:
            out = dict(self._stats)
        out["signing_refused_unsigned"] = self.signing_stats.refused_unsigned
        out["signing_refused_bad_signature"] = self.signing_stats.refused_bad_signature
        out["signing_refused_commands"] = self.signing_stats.refused_commands
        return out

    # ------------------------------------------------------------------ loop
    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    def _run(self) -> None:
        if self._auto_boot and self.lifecycle.state == State.INIT:
            self.lifecycle.boot()
        self._state_snapshot = self.lifecycle.state
        next_poll = 0.0
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                self._run_calls()
                if now >= next_poll:
                    next_poll = now + self.poll_s
                    self._poll_lifecycle()
                self._heartbeat_on_change(now)
                self._periodic(now)
                self._service_upload(now)
                self._drain_params()
                self._drain_texts()
                self._state_snapshot = self.lifecycle.state
                self._receive(self._wait_s(now, next_poll))
            except Exception as exc:  # never let one bad packet or handler kill the link
                self._count("internal_errors")
                held = self._loop_throttle.due(time.monotonic())
                if held == 0 and self._loop_throttle.seen == 1:
                    log.exception("mavlink endpoint iteration failed")  # the first: in full
                elif held is not None:
                    log.error("mavlink endpoint iteration failed: %s: %s (%d more since the "
                              "last report)", type(exc).__name__, exc, held)
                self._stop.wait(0.01)

    def _wait_s(self, now: float, next_poll: float) -> float:
        nxt = min([next_poll, *self._next_send.values()] or [now + 0.02])
        if self._upload is not None:
            nxt = min(nxt, self._upload.deadline)
        if self._param_queue or self._text_queue or self._calls:
            return 0.0
        return min(0.02, max(0.0, nxt - time.monotonic()))

    def _receive(self, timeout: float) -> None:
        fd = getattr(self.conn, "fd", None)
        if fd is not None:
            r, _, _ = select.select([fd], [], [], timeout)
            if not r:
                return
        elif timeout > 0:
            self._stop.wait(timeout)
        for _ in range(64):  # bounded burst per iteration so periodic sends keep time
            data = self.conn.recv()
            if not data:
                return
            if isinstance(data, str):
                data = data.encode("latin-1")
            self._count("rx_bytes", len(data))
            self._feed(bytes(data))
            if not self._datagram:
                return

    def _feed(self, data: bytes) -> None:
        mv = self.conn.mav
        try:
            msgs = mv.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; count, resync
            msgs = []
            self._count("rx_garbage_packets")
            self._count("rx_garbage_bytes", len(data))
            self._resync()
        if self._datagram and mv.buf_len() > 0:
            # A datagram is a frame boundary: leftovers are a torn or fake header.
            self._count("rx_garbage_bytes", mv.buf_len())
            self._count("rx_garbage_packets")
            self._resync()
        for m in msgs:
            self._dispatch(m)

    def _resync(self) -> None:
        mv = self.conn.mav
        mv.buf = bytearray()
        mv.buf_index = 0
        mv.expected_length = mav.HEADER_LEN_V1 + 2
        mv.have_prefix_error = False

    # ------------------------------------------------------------------ dispatch
    def _dispatch(self, m: Any) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            self._bad_data(m)
            return
        if kind == "UNKNOWN" or kind.startswith("UNKNOWN_"):
            self._count("rx_unknown")
            return
        self._count("rx_packets")
        src = (m.get_srcSystem(), m.get_srcComponent())
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            handler(self, m, src)

    def _bad_data(self, m: Any) -> None:
        reason = str(getattr(m, "reason", ""))
        raw = bytes(getattr(m, "data", b""))
        if "signature" in reason.lower():
            msgid, was_signed = signing.classify_rejected(raw)
            st = self.signing_stats
            if was_signed:
                st.refused_bad_signature += 1
            else:
                st.refused_unsigned += 1
            if msgid is not None:
                st.refused_by_msgid[msgid] = st.refused_by_msgid.get(msgid, 0) + 1
            if msgid in _COMMAND_MSGS:
                st.refused_commands += 1
                self._refuse_unsigned_command(raw, was_signed)
            return
        self._count("rx_garbage_packets")
        self._count("rx_garbage_bytes", len(raw))

    def _refuse_unsigned_command(self, raw: bytes, was_signed: bool) -> None:
        try:
            cmd = self._plain.decode(bytearray(raw))
        except Exception:
            return
        what = "badly signed" if was_signed else "unsigned"
        # the reason with every refusal (a client's periodic unsigned polls must not take
        # the operator's): only a flood beyond UNSIGNED_TEXTS_PER_S goes without it
        now = time.monotonic()
        sent = self._unsigned_texts
        while sent and now - sent[0] > 1.0:
            sent.popleft()
        if len(sent) < UNSIGNED_TEXTS_PER_S:
            sent.append(now)
            self._send_text(mav.MAV_SEVERITY_WARNING,
                            f"{what} command {cmd.command} refused: signing required")
        else:
            self._count("unsigned_texts_dropped")
        self._ack(cmd.command, mav.MAV_RESULT_DENIED,
                  (cmd.get_srcSystem(), cmd.get_srcComponent()))

    def _for_us(self, m: Any) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    # ------------------------------------------------------------------ sending
    def _send(self, fn: Callable[..., None], *args: Any, **kw: Any) -> None:
        try:
            fn(*args, **kw)
            self._count("tx_packets")
        except (OSError, ValueError, OverflowError) as exc:  # a link that cannot send
            self._count("tx_errors")
            held = self._tx_throttle.due(time.monotonic())
            if held is not None:
                more = f" ({held} more since the last report)" if held else ""
                log.warning("MAVLink send to %s failed: %s: %s%s", self.url,
                            type(exc).__name__, exc, more)

    def _send_text(self, severity: int, text: str) -> None:
        log.info("STATUSTEXT %d %s", severity, text)
        data = _to_bytes(text)
        if len(data) <= STATUSTEXT_LEN:
            self._send(self.conn.mav.statustext_send, severity, data)
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        for seq, chunk in enumerate(chunks[:255]):
            self._send(self.conn.mav.statustext_send, severity, chunk, self._text_id, seq)

    def _drain_texts(self) -> None:
        for _ in range(16):
            if not self._text_queue:
                return
            sev, text = self._text_queue.popleft()
            self._send_text(sev, text)

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        self._send(self.conn.mav.command_ack_send, command, result, 0, 0, src[0], src[1])

    def _time_ms(self, tm: Mapping[str, Any] | None = None) -> int:
        t = float(tm["t"]) if tm is not None else time.monotonic() - self._t_start
        return int(t * 1000) & 0xFFFFFFFF

    def _periodic(self, now: float) -> None:
        tm: dict[str, Any] | None = None
        for msgid, interval in self._intervals.items():
            if interval <= 0:
                continue
            due = self._next_send.get(msgid, 0.0)
            if now < due:
                continue
            # keep the phase, but never try to catch up a burst after a stall
            self._next_send[msgid] = max(due + interval, now)
            if msgid != mav.MAVLINK_MSG_ID_HEARTBEAT and tm is None:
                tm = self.vehicle.telemetry()
            self._send_message(msgid, tm)

    def _heartbeat_on_change(self, now: float) -> None:
        """A HEARTBEAT at once when the state (armed flag, mode, cut-off cause) changes,
        so a ground station never shows "armed" up to a period late; the 1 Hz phase
        restarts from it."""
        hb = mav.MAVLINK_MSG_ID_HEARTBEAT
        interval = self._intervals.get(hb, 0.0)
        if interval <= 0 or self._hb_sent is None or self.lifecycle.mavlink() == self._hb_sent:
            return
        self._send_message(hb, None)
        self._next_send[hb] = now + interval

    def _send_message(self, msgid: int, tm: Mapping[str, Any] | None) -> None:
        c = self.conn.mav
        if msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base, custom, status = self.lifecycle.mavlink()
            self._hb_sent = (base, custom, status)
            self._send(c.heartbeat_send, mav.MAV_TYPE_FLAPPING_WING, mav.MAV_AUTOPILOT_GENERIC,
                       base, custom, status, 3)
            return
        if tm is None:
            tm = self.vehicle.telemetry()
        ms = self._time_ms(tm)
        if msgid == mav.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = attitude_to_ned(tm["euler"])
            wr, wp, wy = rates_to_frd(tm["rates"])
            self._send(c.attitude_send, ms, r, p, y, wr, wp, wy)
        elif msgid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            x, y, z = position_to_ned(tm["pos"])
            vx, vy, vz = position_to_ned(tm["vel"])
            self._send(c.local_position_ned_send, ms, x, y, z, vx, vy, vz)
        elif msgid == mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            x, y, z = position_to_ned(tm["ref"])
            mask = (mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
                    | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
            self._send(c.position_target_local_ned_send, ms, mav.MAV_FRAME_LOCAL_NED, mask,
                       x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            present, enabled, health = self._sensor_bits(tm)
            st = self.stats()
            garbage = st.get("rx_garbage_packets", 0)
            refused = self.signing_stats.refused
            load = int(max(0.0, min(1.0, float(tm.get("load", 0.0)))) * 1000)
            self._send(c.sys_status_send, present, enabled, health, load, 65535, -1, -1, 0,
                       min(65535, garbage + refused), min(65535, garbage), min(65535, refused),
                       0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._landed_sent = self.lifecycle.landed_state(tm)
            self._send(c.extended_sys_state_send, mav.MAV_VTOL_STATE_UNDEFINED, self._landed_sent)
        elif msgid == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            self._current_sent = self._mission_current()
            self._send(c.mission_current_send, *self._current_sent)
        elif msgid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            if self._home_ned is None:
                self._home_ned = position_to_ned(tm["pos"])
            x, y, z = self._home_ned
            # the rig's local frame has no geographic origin: latitude, longitude and
            # altitude are 0; x, y, z are where the robot was armed (NED, m)
            self._send(c.home_position_send, 0, 0, 0, x, y, z, [1.0, 0.0, 0.0, 0.0], 0, 0, 0,
                       int(float(tm["t"]) * 1e6))
        elif msgid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(c.autopilot_version_send, CAPABILITIES, _sw_version(), 0, 0, 0,
                       [0] * 8, [0] * 8, [0] * 8, 0, 0, self._uid())

    def _sensor_bits(self, tm: Mapping[str, Any]) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health): each bit the truth of one check, as of
        ``tm``. A simulated world (``world_keeps_up`` not None) is the robot's propulsion
        and physics: PROPULSION is present, enabled, and healthy while the world keeps
        up with the wall clock (hil.rig.world_watch)."""
        lc = self.lifecycle
        present = SENSORS
        keeps_up = tm.get("world_keeps_up")
        if keeps_up is not None:
            present |= SIMULATED_WORLD
        log_ok = tm.get("log_ok")
        if log_ok is not None:
            present |= LOGGING
        enabled = present if tm.get("armed") else present & ~mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        failures = prearm_failures(self.vehicle, tm, lc.prearm_tilt_deg)
        health = 0
        if tm.get("pose_fresh"):
            health |= mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if tm.get("pose_fresh") and not any(f.startswith("estimator") for f in failures):
            health |= mav.MAV_SYS_STATUS_AHRS
        if lc.state != State.CUTOFF and self.vehicle.cutoff() is None:
            health |= mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        if "pos" not in tm or inside_fence(self.vehicle, tm["pos"]):
            health |= mav.MAV_SYS_STATUS_GEOFENCE
        if not failures and lc.state != State.CUTOFF:
            health |= mav.MAV_SYS_STATUS_PREARM_CHECK
        if keeps_up:
            health |= SIMULATED_WORLD
        if log_ok:
            health |= LOGGING
        return present, enabled, health

    def _uid(self) -> int:
        """AUTOPILOT_VERSION uid: stable per robot (a hash of its name), never 0."""
        name = str(require(self.cfg if self.cfg is not None else shipped(), "robot.name"))
        return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little") | 1

    # ------------------------------------------------------------------ lifecycle
    def _run_calls(self) -> None:
        while self._calls:
            fn, fut = self._calls.popleft()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                res = fn(self.lifecycle)
            except Exception as e:  # handed back to the caller
                fut.set_exception(e)
            else:
                fut.set_result(res)
                if isinstance(res, tuple) and len(res) == 2 and isinstance(res[0], bool):
                    self._report(res, mav.MAV_SEVERITY_INFO)

    def _poll_lifecycle(self) -> None:
        lc = self.lifecycle
        for level, text in self.vehicle.notices():  # what the vehicle found out by itself
            self._send_text(NOTICE_SEVERITY.get(level, mav.MAV_SEVERITY_INFO), text)
        tm = self.vehicle.telemetry()
        if self._home_ned is None and lc.state != State.INIT:
            self._set_home(tm)
        self._track_mission(tm)  # before poll(): a completed mission reports every item
        for ok, why in lc.poll():
            if ok and lc.state == State.CUTOFF:
                self._report_cutoff()
            elif ok:
                if why.startswith("mission complete"):
                    self._track_mission(self.vehicle.telemetry(), finished=True)
                self._send_text(mav.MAV_SEVERITY_INFO, why)
        if self._progress is not None and lc.mode != Mode.MISSION:
            # held, landing or cut off before its end: paused at the waypoint flown to
            prog, self._progress = self._progress, None
            self._paused_seq = prog.seqs[min(prog.reached, len(prog.seqs) - 1)]
        if lc.landed_state(tm) != self._landed_sent:
            self._send_message(mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, tm)
        if self._mission_current() != self._current_sent:
            self._send_message(mav.MAVLINK_MSG_ID_MISSION_CURRENT, tm)

    def _set_home(self, tm: Mapping[str, Any]) -> None:
        """Home is where the robot is armed (as PX4 sets it), at boot until then; a
        change is sent at once, as PX4 does."""
        home = position_to_ned(tm["pos"])
        if home != self._home_ned:
            self._home_ned = home
            self._send_message(mav.MAVLINK_MSG_ID_HOME_POSITION, tm)

    # ------------------------------------------------------------------ mission progress
    def _track_mission(self, tm: Mapping[str, Any], finished: bool = False) -> None:
        """MISSION_ITEM_REACHED for every waypoint the flight has passed (in order, once
        each); ``finished``: the vehicle says the flight ended, so all of them."""
        prog = self._progress
        if prog is None:
            return
        if tm.get("flight") != prog.flight_name and not finished:
            return
        t = float(tm.get("flight_t", 0.0))
        while prog.reached < len(prog.seqs) and (finished or t >= prog.times[prog.reached]):
            self._send(self.conn.mav.mission_item_reached_send, prog.seqs[prog.reached])
            prog.reached += 1
        if prog.reached == len(prog.seqs):
            self._progress = None
            self._mission_done = True

    def _mission_current(self) -> tuple[int, int, int, int]:
        """MISSION_CURRENT (seq, total, mission_state, mission_mode): seq is the waypoint
        flown to (the last one once all are reached, as PX4 reports it)."""
        total = len(self.mission_items)
        mode = 1 if self.lifecycle.mode == Mode.MISSION else 2
        if self.mission is None:
            return 0, 0, mav.MISSION_STATE_NO_MISSION, mode
        seqs = [it.seq for it in self.mission_items if it.command == mav.MAV_CMD_NAV_WAYPOINT]
        if self._mission_done:
            return seqs[-1], total, mav.MISSION_STATE_COMPLETE, mode
        prog = self._progress
        if prog is None and self._paused_seq is not None:
            return self._paused_seq, total, mav.MISSION_STATE_PAUSED, mode
        if prog is None:
            return seqs[0], total, mav.MISSION_STATE_NOT_STARTED, mode
        return seqs[min(prog.reached, len(seqs) - 1)], total, mav.MISSION_STATE_ACTIVE, mode

    def _start_mission(self) -> tuple[int, str]:
        """Fly the uploaded mission (MAV_CMD_MISSION_START, DO_SET_MODE AUTO.MISSION)."""
        lc = self.lifecycle
        if self._upload is not None:
            return mav.MAV_RESULT_TEMPORARILY_REJECTED, "mission start refused: upload in progress"
        if self.mission is None:
            return mav.MAV_RESULT_DENIED, "mission start refused: no mission uploaded"
        if lc.state == State.FLYING and lc.mode == Mode.MISSION and self._progress is not None:
            return mav.MAV_RESULT_ACCEPTED, "flying the mission"
        ok, why = lc.start_flight(self.mission)
        if not ok:
            return mav.MAV_RESULT_DENIED, why
        self._progress = _Progress.of(self.mission, self.mission_items)
        self._mission_done = False
        self._paused_seq = None
        return mav.MAV_RESULT_ACCEPTED, why

    def _set_mode(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        """MAV_CMD_DO_SET_MODE in PX4's convention: param1 base mode with
        CUSTOM_MODE_ENABLED, param2 main mode, param3 sub mode (what MAVSDK sends for
        hold() and start_mission(); AUTO with sub mode 0 PX4 takes as MISSION).

        Or param2 a whole PX4 custom_mode (>= 2^16: main mode in bits 16-23, sub mode in
        24-31, as the HEARTBEAT carries it; the low 16 bits, the rig's own state, are
        ignored): what pymavlink sends for a mode name from :mod:`hil.daemon.mode_map`
        (MAVProxy's ``mode auto``), and what a SET_MODE message carries. A main mode is
        at most 255, so the two never overlap."""
        ACC, DEN = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        base = param(p, 1, "set mode (base mode)", integer=True, lo=0, hi=255)
        main = param(p, 2, "set mode (main mode, or a whole PX4 custom_mode)", integer=True,
                     lo=0, hi=0xFFFFFFFF)
        if main >= 1 << 16:
            main, sub = (main >> 16) & 0xFF, (main >> 24) & 0xFF
        elif main > 255:
            return DEN, (f"set mode: param2 {main} is neither a main mode (0-255) nor a "
                         "whole PX4 custom_mode (main mode in bits 16-23)")
        else:
            sub = param(p, 3, "set mode (sub mode)", default=0, integer=True, lo=0, hi=255)
        if not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DEN, ("set mode: only custom modes (base mode with CUSTOM_MODE_ENABLED, "
                         "PX4's main/sub modes)")
        lc = self.lifecycle
        if main != PX4_MAIN_AUTO:
            name = PX4_MAIN_NAMES.get(main, str(main))
            return DEN, f"mode {name} unsupported: AUTO.LOITER, AUTO.MISSION, AUTO.LAND only"
        if sub in (0, Mode.MISSION):
            return self._start_mission()
        if sub == Mode.LOITER:
            ok, why = lc.hold()
            return (ACC if ok else DEN), why
        if sub == Mode.LAND:
            ok, why = lc.land()
            return (ACC if ok else DEN), why
        if sub == Mode.READY and lc.state in (State.STANDBY, State.ARMED):
            return ACC, None  # where it is already
        names = {1: "READY", 2: "TAKEOFF", 5: "RTL", 7: "RTGS", 8: "FOLLOW_TARGET",
                 9: "PRECLAND"}
        what = names.get(sub, str(sub))
        hint = " (use MAV_CMD_NAV_TAKEOFF)" if sub == 2 else ""
        return DEN, f"mode AUTO.{what} unsupported in {lc.state.name}{hint}"

    def _report_cutoff(self) -> None:
        lc = self.lifecycle
        if lc.cutoff_pending:
            return  # told by poll() with the latched tick's time, once the vehicle has it
        t = f" at t={lc.cause_t:.3f}s" if lc.cause_t is not None else ""
        figures = self.vehicle.cutoff_figures()
        self._send_text(mav.MAV_SEVERITY_CRITICAL,
                        f"CUT-OFF: {lc.cause}{t}" + (f" ({figures})" if figures else ""))

    def _report(self, res: tuple[bool, str], severity_ok: int) -> None:
        ok, why = res
        if ok and self.lifecycle.state == State.CUTOFF and why.startswith("cut-off"):
            self._report_cutoff()
        elif ok:
            self._send_text(severity_ok, why)
        else:
            self._send_text(mav.MAV_SEVERITY_WARNING, why)

    # ------------------------------------------------------------------ commands
    def _on_set_mode(self, m: Any, src: tuple[int, int]) -> None:
        """SET_MODE (#11, deprecated by DO_SET_MODE, still sent by older pymavlink
        scripts): custom_mode is a whole PX4 custom_mode; answered as PX4 does, with the
        COMMAND_ACK of MAV_CMD_DO_SET_MODE."""
        if not self._for_us(m):
            return
        custom = int(m.custom_mode)
        if custom < 1 << 16:  # not PX4's layout (e.g. an ArduPilot mode number): refused
            self._send_text(mav.MAV_SEVERITY_WARNING, (
                f"set mode: custom_mode {custom} is not a PX4 custom_mode (main mode in "
                "bits 16-23)"))
            self._ack(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED, src)
            return
        self._command(mav.MAV_CMD_DO_SET_MODE, (float(m.base_mode), float(custom), 0.0, 0.0,
                                                0.0, 0.0, 0.0), src, 0)

    def _on_command_long(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(m.command, p, src, getattr(m, "confirmation", 0))

    def _on_command_int(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._command(m.command, p, src, 0)

    def _command(self, command: int, p: tuple[float, ...], src: tuple[int, int],
                 confirmation: int) -> None:
        # NaN never equals itself: key it by name so a retransmission is still recognised
        key = (command, tuple("nan" if math.isnan(x) else x for x in p), src)
        now = time.monotonic()
        if (confirmation > 0 and self._last_cmd is not None and self._last_cmd[0] == key
                and now - self._last_cmd[1] < 2.0):
            # a retransmission of a command we already executed: repeat its answer, not
            # the action (the refusal's reason too: the first may have been lost with it)
            result, text = self._last_cmd[2], self._last_cmd[3]
            if text is not None and result != mav.MAV_RESULT_ACCEPTED:
                self._send_text(mav.MAV_SEVERITY_WARNING, text)
            self._ack(command, result, src)
            return
        self._after_ack.clear()
        try:
            result, text = self._execute(command, p)
        except BadParam as exc:  # a parameter the command cannot take: refused, with why
            result, text = mav.MAV_RESULT_DENIED, str(exc)
        except Exception as exc:  # never leave a command unanswered
            log.exception("command %d failed", command)
            self._count("internal_errors")
            result, text = mav.MAV_RESULT_FAILED, f"command {command} failed: {exc}"
        self._last_cmd = (key, now, result, text)
        # a refusal's reason goes out before its ACK, so a client that stops listening
        # at the ACK has it; every time, never rate-limited
        if text is not None and result != mav.MAV_RESULT_ACCEPTED:
            self._send_text(mav.MAV_SEVERITY_WARNING, text)
        self._ack(command, result, src)
        while self._after_ack:
            self._send_message(self._after_ack.pop(0), None)
        if text is not None and result == mav.MAV_RESULT_ACCEPTED:
            self._report((True, text), mav.MAV_SEVERITY_INFO)
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM and result == mav.MAV_RESULT_ACCEPTED \
                and self.lifecycle.state == State.ARMED:
            self._set_home(self.vehicle.telemetry())

    def _execute(self, command: int, p: tuple[float, ...]) -> tuple[int, str | None]:
        lc = self.lifecycle
        ACC, DEN, TMP = (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED,
                         mav.MAV_RESULT_TEMPORARILY_REJECTED)

        def res(r: tuple[bool, str], refused: int = DEN) -> tuple[int, str]:
            return (ACC if r[0] else refused), r[1]

        cmds = self.commands  # the checks and the actions; here only MAVLink's encoding
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = param(p, 1, "arm/disarm", integer=True, lo=0, hi=1)
            if arm == 1:
                return res(cmds.arm())
            if param(p, 2, "arm/disarm (force)", default=0, integer=True) == FORCE_DISARM_MAGIC:
                return res(cmds.kill())
            if lc.state == State.CUTOFF:
                return res(cmds.reset(), TMP)
            return res(cmds.disarm())
        if command == mav.MAV_CMD_DO_FLIGHTTERMINATION:
            if param(p, 1, "flight termination", lo=0, hi=1) > 0.5:
                return res(cmds.kill())
            return DEN, "flight termination: param1 must be 1"
        if command == mav.MAV_CMD_NAV_TAKEOFF:
            return res(cmds.takeoff(param(p, 7, "takeoff (altitude, m)")))
        if command in (mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_DO_LAND_START):
            # DO_LAND_START is what MAVProxy's `land` sends (ArduPilot: "start landing")
            return res(cmds.land())
        if command == mav.MAV_CMD_MISSION_START:
            return self._start_mission()
        if command == mav.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p)
        if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:  # legacy request
            if param(p, 1, "autopilot capabilities", default=1, lo=0, hi=1) < 0.5:
                return ACC, None
            self._after_ack.append(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return ACC, None
        if command == mav.MAV_CMD_GET_HOME_POSITION:  # legacy request
            self._after_ack.append(mav.MAVLINK_MSG_ID_HOME_POSITION)
            return ACC, None
        if command == mav.MAV_CMD_PREFLIGHT_STORAGE:
            return self._storage(param(p, 1, "storage", integer=True, lo=0, hi=2))
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msgid = param(p, 1, "message interval (message id)", integer=True, lo=0,
                          hi=0xFFFFFF)
            us = param(p, 2, "message interval (us)", lo=-1)
            if msgid not in self._intervals:
                return DEN, f"message {msgid} not streamed"
            keep = LINK_KEEPING_S.get(msgid)
            if keep is not None and (us < 0 or us * 1e-6 > keep):
                # a ground station declares the link lost without it: no command may
                # silence it, signed or not
                return DEN, (f"message {msgid} keeps the link: it cannot be stopped or "
                             f"slowed past {keep:g} s")
            if us == 0:
                self._intervals[msgid] = self._default_intervals[msgid]
            elif us < 0:
                self._intervals[msgid] = 0.0
            elif us < 5000:
                return DEN, "interval below 5 ms refused"
            else:
                self._intervals[msgid] = us * 1e-6
            self._next_send[msgid] = 0.0
            return ACC, None
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            msgid = param(p, 1, "request message (message id)", integer=True, lo=0,
                          hi=0xFFFFFF)
            if msgid not in _TELEMETRY_MSGS:
                return mav.MAV_RESULT_UNSUPPORTED, None
            self._after_ack.append(msgid)  # the ACK first, then the message (the spec's order)
            return ACC, None
        return mav.MAV_RESULT_UNSUPPORTED, None

    def _storage(self, action: int) -> tuple[int, str]:
        ACC, DEN = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        if action == 1:
            if self.params_file is None:
                return DEN, "params: no params file configured"
            values = {s.name: v for s in self.vehicle.param_table()
                      if (v := self.vehicle.get_param(s.name)) is not None}
            P.save(self.params_file, values, self.cfg)
            return ACC, f"params saved to {self.params_file}"
        if action in (0, 2):
            if action == 0:
                if self.params_file is None or not self.params_file.is_file():
                    return DEN, "params: no saved params file"
                try:
                    values = P.load_file(self.params_file)
                except P.ParamsFileError as exc:  # refused whole: nothing applied
                    log.warning("%s", exc)  # the whole line, path included
                    # STATUSTEXT holds 50 characters: the key first, the path in the log
                    return DEN, f"params file: {exc.key or 'file'}: {exc.detail}"
            else:
                values = dict(self._defaults)
            bad = []
            for name, v in values.items():
                ok, why = self.commands.set_param(name, v)
                if not ok:
                    bad.append(why)
            self._param_queue.extend(range(len(self.vehicle.param_table())))  # resync all
            if bad:
                return DEN, "params: " + "; ".join(bad)
            return ACC, "params loaded" if action == 0 else "params reset to defaults"
        return DEN, f"storage: param1 {action} unsupported (0 read, 1 write, 2 defaults)"

    # ------------------------------------------------------------------ parameters
    def _param_value(self, index: int) -> None:
        table = self.vehicle.param_table()
        spec = table[index]
        v = self.vehicle.get_param(spec.name)
        if v is None:
            return
        self._send(self.conn.mav.param_value_send, _to_bytes(spec.name), float(v),
                   mav.MAV_PARAM_TYPE_REAL32, len(table), index)

    def _drain_params(self) -> None:
        for _ in range(10):  # spread a full list over loop iterations
            if not self._param_queue:
                return
            self._param_value(self._param_queue.popleft())

    def _index_of(self, name: str) -> int | None:
        for i, s in enumerate(self.vehicle.param_table()):
            if s.name == name:
                return i
        return None

    def _on_param_request_list(self, m: Any, src: tuple[int, int]) -> None:
        if self._for_us(m):
            self._param_queue.extend(range(len(self.vehicle.param_table())))

    def _on_param_request_read(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        n = len(self.vehicle.param_table())
        if 0 <= m.param_index < n:
            self._param_value(m.param_index)
            return
        name = P.normalize_name(m.param_id)
        i = self._index_of(name)
        if i is None:
            self._send_text(mav.MAV_SEVERITY_WARNING, f"unknown parameter {name}")
            return
        self._param_value(i)

    def _on_param_set(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        name = P.normalize_name(m.param_id)
        i = self._index_of(name)
        if i is None:
            self._send_text(mav.MAV_SEVERITY_WARNING, f"unknown parameter {name}")
            return
        ok, why = self.commands.set_param(name, float(m.param_value))
        if not ok:
            self._send_text(mav.MAV_SEVERITY_WARNING, f"param set refused: {why}")
            self._param_value(i)  # the value in effect, unchanged (a set: the listener)

    def _announce_param(self, name: str) -> None:
        """A set from any front end: PARAM_VALUE to every ground station, as the protocol
        wants after a change."""
        i = self._index_of(name)
        if i is not None:
            self._param_queue.append(i)

    # ------------------------------------------------------------------ missions
    def _mission_ack(self, src: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self._send(self.conn.mav.mission_ack_send, src[0], src[1], result, mission_type)

    def _request_item(self, up: _Upload) -> None:
        seq = len(up.items)
        self._send(self.conn.mav.mission_request_int_send, up.peer[0], up.peer[1], seq,
                   up.mission_type)
        up.deadline = time.monotonic() + self.mission_timeout_s

    def _on_mission_count(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        if mtype != mav.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(src, mav.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if self._upload is not None and self._upload.peer != src:
            self._mission_ack(src, mav.MAV_MISSION_DENIED, mtype)
            self._send_text(mav.MAV_SEVERITY_WARNING, "mission upload refused: another in progress")
            return
        if m.count == 0:
            self._upload = None
            self._set_mission(None, [])
            self._mission_ack(src, mav.MAV_MISSION_ACCEPTED, mtype)
            return
        if m.count > MAX_MISSION_ITEMS:
            self._mission_ack(src, mav.MAV_MISSION_NO_SPACE, mtype)
            self._send_text(mav.MAV_SEVERITY_WARNING,
                            f"mission refused: {m.count} items > {MAX_MISSION_ITEMS}")
            return
        self._upload = _Upload(m.count, src, mtype, retries_left=self.mission_retries)
        self._request_item(self._upload)

    def _on_mission_item(self, m: Any, src: tuple[int, int], legacy: bool) -> None:
        up = self._upload
        if up is None and self._last_upload is not None and self._for_us(m):
            peer, count, result = self._last_upload
            if src == peer and m.seq == count - 1:  # our ACK was lost: the client resends
                self._mission_ack(src, result)
            return
        if up is None or src != up.peer or not self._for_us(m):
            return
        if getattr(m, "mission_type", 0) != up.mission_type:
            return
        if m.seq != len(up.items):
            self._count("mission_out_of_sequence")
            self._request_item(up)  # ask again for the one we need
            return
        up.items.append(MissionItem.from_float(m) if legacy else MissionItem.from_int(m))
        up.retries_left = self.mission_retries
        if len(up.items) < up.count:
            self._request_item(up)
            return
        self._upload = None
        self._last_upload = None
        scale = local_xy_scale(up.items, self.limits.volume_m)
        if scale != INT_SCALE:
            up.items = [it.rescaled(scale) for it in up.items]
            self._send_text(mav.MAV_SEVERITY_INFO,
                            "mission: local x/y read as metres x 1e7 (MAVProxy's wp), "
                            "not the spec's x 1e4")
        try:
            flight = build_flight(up.items, self._param_or_default, self.limits)
        except MissionError as e:
            self._last_upload = (src, up.count, e.result)
            self._mission_ack(src, e.result)
            self._send_text(mav.MAV_SEVERITY_WARNING, f"mission refused: {e}")
            return
        self._set_mission(flight, list(up.items))
        self._last_upload = (src, up.count, mav.MAV_MISSION_ACCEPTED)
        self._mission_ack(src, mav.MAV_MISSION_ACCEPTED)
        self._send_text(mav.MAV_SEVERITY_INFO,
                        f"mission: {len(flight.waypoints)} waypoints, {flight.duration_s:.2f} s")

    def _set_mission(self, flight: Flight | None, items: list[MissionItem]) -> None:
        """A new (or no) mission: its progress starts over (a flight of the old one in
        the air goes on, but is no longer reported as the mission)."""
        self.mission, self.mission_items = flight, items
        self._progress, self._mission_done, self._paused_seq = None, False, None

    def _on_mission_item_int(self, m: Any, src: tuple[int, int]) -> None:
        self._on_mission_item(m, src, legacy=False)

    def _on_mission_item_float(self, m: Any, src: tuple[int, int]) -> None:
        self._on_mission_item(m, src, legacy=True)

    def _param_or_default(self, name: str) -> float:
        v = self.vehicle.get_param(name)
        return float(v) if v is not None else self._defaults[name]

    def _service_upload(self, now: float) -> None:
        up = self._upload
        if up is None or now < up.deadline:
            return
        if up.retries_left > 0:
            up.retries_left -= 1
            self._count("mission_retries")
            self._request_item(up)
            return
        self._upload = None
        self._mission_ack(up.peer, mav.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
        self._send_text(mav.MAV_SEVERITY_WARNING,
                        f"mission upload timed out waiting for item {len(up.items)}")

    def _on_mission_request_list(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        mtype = getattr(m, "mission_type", 0)
        n = len(self.mission_items) if mtype == mav.MAV_MISSION_TYPE_MISSION else 0
        self._send(self.conn.mav.mission_count_send, src[0], src[1], n, mtype)

    def _send_item(self, seq: int, src: tuple[int, int], legacy: bool) -> None:
        if not 0 <= seq < len(self.mission_items):
            self._mission_ack(src, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.mission_items[seq]
        c = self.conn.mav
        if legacy:
            self._send(c.mission_item_send, src[0], src[1], seq, it.frame, it.command, 0,
                       it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                       it.x, it.y, it.z, 0)
        else:
            xi, yi, zf = it.int_fields()
            self._send(c.mission_item_int_send, src[0], src[1], seq, it.frame, it.command, 0,
                       it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                       xi, yi, zf, 0)

    def _on_mission_request_int(self, m: Any, src: tuple[int, int]) -> None:
        if self._for_us(m):
            self._send_item(m.seq, src, legacy=False)

    def _on_mission_request(self, m: Any, src: tuple[int, int]) -> None:
        if self._for_us(m):
            self._send_item(m.seq, src, legacy=True)

    def _on_mission_clear_all(self, m: Any, src: tuple[int, int]) -> None:
        if not self._for_us(m):
            return
        self._upload = None
        self._set_mission(None, [])
        self._mission_ack(src, mav.MAV_MISSION_ACCEPTED, getattr(m, "mission_type", 0))

    def _on_file_transfer(self, m: Any, src: tuple[int, int]) -> None:
        """MAVFTP is not served: NAK every request at once (UnknownCommand), so a ground
        station that tries it first (MAVProxy fetches parameters by FTP) falls back to
        the parameter protocol instead of waiting out its retries (12-13 s)."""
        if m.target_system not in (0, self.sysid) or m.target_component not in (
                0, self.compid):
            return
        req = bytes(m.payload)
        if len(req) < FTP_HEADER:
            return  # too short to be a request: nothing to answer
        seq = int.from_bytes(req[0:2], "little")
        nak = bytearray(251)
        nak[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        nak[2] = req[2]  # session
        nak[3] = FTP_OP_NAK
        nak[4] = 1  # size: one error byte
        nak[5] = req[3]  # the request's opcode
        nak[FTP_HEADER] = FTP_ERR_UNKNOWN_COMMAND
        self._count("ftp_refused")
        self._send(self.conn.mav.file_transfer_protocol_send, 0, src[0], src[1], list(nak))

    _HANDLERS: dict[str, Callable[[MavlinkEndpoint, Any, tuple[int, int]], None]] = {
        "COMMAND_LONG": _on_command_long,
        "SET_MODE": _on_set_mode,
        "COMMAND_INT": _on_command_int,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_ITEM": _on_mission_item_float,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "FILE_TRANSFER_PROTOCOL": _on_file_transfer,
    }


def telemetry_ned(tm: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The NED values the endpoint would send for a telemetry snapshot (for tools/tests)."""
    return {
        "pos": np.array(position_to_ned(tm["pos"])),
        "vel": np.array(position_to_ned(tm["vel"])),
        "ref": np.array(position_to_ned(tm["ref"])),
        "attitude": np.array(attitude_to_ned(tm["euler"])),
        "rates": np.array(rates_to_frd(tm["rates"])),
    }

"""Mission items (MAVLink mission protocol) → a planned minimum-snap
:class:`~hil.runtime.flight.Flight`.

Why waypoints and not a trajectory upload: every ground station can draw and upload a
waypoint list; the daemon then plans the same minimum-snap reference a flight file
gives (:func:`hil.runtime.flight.flight_from_dict`) and runs the same feasibility check
(:func:`hil.runtime.flight.check_feasible`), so what flies from a ground station is held to the
same limits as what flies from ``configs/flights``.

Accepted items
  * ``MAV_CMD_NAV_WAYPOINT`` in ``MAV_FRAME_LOCAL_NED`` (metres from the mocap origin):
    param1 = hold time, s. The first waypoint's hold is the hover before the manoeuvre,
    the last one's the hover after (0 → parameter MIS_HOVER_S); intermediate holds must
    be 0 (a minimum-snap flight passes through them; split the mission to stop).
  * ``MAV_CMD_DO_CHANGE_SPEED``: param2 = speed, m/s, for the following legs.

Coordinates. MISSION_ITEM_INT carries local x and y as int32 = metres × 1e4 (0.1 mm
steps; the MAVLink spec for local frames) and z as float metres; legacy MISSION_ITEM
carries all three as float metres. NED → our z-up frame: x = N, y = −E, z = −D (so a
waypoint 10 cm above the floor has z field −0.10).

MAVProxy's ``wp load`` scales every located item's x, y by 1e7 whatever the frame (its
targets, PX4 and ArduPilot, take missions in global frames only: both answer
MAV_MISSION_UNSUPPORTED_FRAME to MAV_FRAME_LOCAL_NED, and pass MISSION_ITEM_INT x, y
through as degrees × 1e7), so a 5 cm waypoint arrives as 500000: 50 m by the spec.
:func:`local_xy_scale` reads the spec's 1e4 unless a waypoint would then lie more than
``SPEC_ABSURD_M`` (10 m) from the origin, far outside any tracking volume, while at 1e7
every waypoint lies inside the volume: then 1e7. A spec mission just outside the volume
(20 cm) is read by the spec and refused, never shrunk a thousandfold; a MAVProxy
mission is recognised once a waypoint is 1 cm or more from the origin (smaller ones
read by the spec land 15 cm to 10 m out and are refused, and all-zero x, y read the
same either way). A mission read at 1e7 is said so in a STATUSTEXT and downloads at
1e7 again.

Segment time for each leg = max(MIS_SEG_MIN_S, distance / speed), speed = MIS_SPEED
unless changed by DO_CHANGE_SPEED.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mav

from hil.core.config import ConfigError
from hil.runtime.flight import (
    Flight,
    FlightLimits,
    InfeasibleFlight,
    check_feasible,
    flight_from_dict,
)

INT_SCALE = 1e4  # MISSION_ITEM_INT local x, y: metres * 1e4
MAVPROXY_INT_SCALE = 1e7  # what MAVProxy's wp sends for them (degrees * 1e7)
SPEC_ABSURD_M = 10.0  # a spec-read local x, y this far out is no lab's waypoint


@dataclass(frozen=True)
class MissionItem:
    """One item as received, coordinates already in metres (still NED)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float  # N, m
    y: float  # E, m
    z: float  # D, m
    autocontinue: int = 1
    raw_xy: tuple[int, int] | None = None  # x, y as MISSION_ITEM_INT carried them
    xy_scale: float = INT_SCALE  # ... and the scale they were read with

    @classmethod
    def from_int(cls, m: object, scale: float = INT_SCALE) -> MissionItem:
        """From a MISSION_ITEM_INT message (x, y scaled by ``scale``, the spec's 1e4)."""
        g = m.__getattribute__
        return cls(g("seq"), g("frame"), g("command"), g("param1"), g("param2"), g("param3"),
                   g("param4"), g("x") / scale, g("y") / scale, float(g("z")),
                   g("autocontinue"), (int(g("x")), int(g("y"))), scale)

    def rescaled(self, scale: float) -> MissionItem:
        """The same item with its integer x, y read at ``scale``."""
        if self.raw_xy is None:
            return self
        return replace(self, x=self.raw_xy[0] / scale, y=self.raw_xy[1] / scale,
                       xy_scale=scale)

    @classmethod
    def from_float(cls, m: object) -> MissionItem:
        """From a legacy MISSION_ITEM message (float metres)."""
        g = m.__getattribute__
        return cls(g("seq"), g("frame"), g("command"), g("param1"), g("param2"), g("param3"),
                   g("param4"), float(g("x")), float(g("y")), float(g("z")), g("autocontinue"))

    def int_fields(self) -> tuple[int, int, float]:
        """(x, y, z) as MISSION_ITEM_INT carries them, at the scale they came with."""
        return round(self.x * self.xy_scale), round(self.y * self.xy_scale), float(self.z)


def local_xy_scale(items: Sequence[MissionItem], volume: Sequence[tuple[float, float]]
                   ) -> float:
    """The scale to read the mission's integer local x, y with: the spec's 1e4, or
    MAVProxy's 1e7 when the spec reading is absurd and 1e7 puts every waypoint in
    ``volume`` (z up, per axis (lo, hi)); see the module docstring."""
    located = [it for it in items if it.raw_xy is not None and it.frame == mav.MAV_FRAME_LOCAL_NED
               and it.command == mav.MAV_CMD_NAV_WAYPOINT]

    def fits(scale: float) -> bool:
        for it in located:
            x, y = it.raw_xy[0] / scale, -it.raw_xy[1] / scale  # type: ignore[index]
            if not (volume[0][0] <= x <= volume[0][1] and volume[1][0] <= y <= volume[1][1]):
                return False
        return True

    absurd = any(max(abs(it.raw_xy[0]), abs(it.raw_xy[1])) / INT_SCALE > SPEC_ABSURD_M  # type: ignore[index]
                 for it in located)
    return MAVPROXY_INT_SCALE if absurd and fits(MAVPROXY_INT_SCALE) else INT_SCALE


class MissionError(ValueError):
    """A mission refused; ``result`` is the MAV_MISSION_RESULT for MISSION_ACK."""

    def __init__(self, result: int, message: str) -> None:
        super().__init__(message)
        self.result = result


def ned_to_zup(n: float, e: float, d: float) -> list[float]:
    """MAVLink local NED → our world frame (x forward = N, y left = −E, z up = −D)."""
    return [float(n), -float(e), -float(d)]


def zup_to_ned(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Our world frame (z up) → MAVLink local NED; inverse of :func:`ned_to_zup`."""
    return float(x), -float(y), -float(z)


def flight_table(items: Sequence[MissionItem], param: Callable[[str], float]) -> dict:
    """The flight-file table (``waypoints_m``, ``segment_times_s``, hovers) for ``items``."""
    speed = param("MIS_SPEED")
    seg_min = param("MIS_SEG_MIN_S")
    hover = param("MIS_HOVER_S")
    wps: list[list[float]] = []
    holds: list[tuple[int, float]] = []
    times: list[float] = []
    for it in items:
        if it.command == mav.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(it.param2) and it.param2 > 0):
                raise MissionError(mav.MAV_MISSION_INVALID_PARAM2,
                                   f"item {it.seq}: speed must be > 0, got {it.param2:g}")
            speed = it.param2
            continue
        if it.command != mav.MAV_CMD_NAV_WAYPOINT:
            raise MissionError(mav.MAV_MISSION_UNSUPPORTED,
                               f"item {it.seq}: command {it.command} unsupported "
                               f"(NAV_WAYPOINT, DO_CHANGE_SPEED only)")
        if it.frame != mav.MAV_FRAME_LOCAL_NED:
            raise MissionError(mav.MAV_MISSION_UNSUPPORTED_FRAME,
                               f"item {it.seq}: frame {it.frame} unsupported (LOCAL_NED only)")
        if not all(math.isfinite(v) for v in (it.x, it.y, it.z, it.param1)):
            raise MissionError(mav.MAV_MISSION_INVALID, f"item {it.seq}: non-finite value")
        if it.param1 < 0:
            raise MissionError(mav.MAV_MISSION_INVALID_PARAM1,
                               f"item {it.seq}: hold must be >= 0 s")
        p = ned_to_zup(it.x, it.y, it.z)
        if wps:
            dist = math.dist(wps[-1], p)
            times.append(max(seg_min, dist / speed))
        wps.append(p)
        holds.append((it.seq, float(it.param1)))
    if not wps:
        raise MissionError(mav.MAV_MISSION_INVALID, "mission has no NAV_WAYPOINT")
    for seq, h in holds[1:-1]:
        if h != 0:
            raise MissionError(mav.MAV_MISSION_INVALID_PARAM1,
                               f"item {seq}: hold at an intermediate waypoint unsupported")
    before = holds[0][1] or hover
    after = (holds[-1][1] if len(holds) > 1 else 0.0) or hover
    if len(holds) == 1 and holds[0][1] > 0:
        after = 0.0  # a single waypoint: its hold is the whole flight
    return {"waypoints_m": wps, "segment_times_s": times,
            "hover_before_s": before, "hover_after_s": after}


def build_flight(items: Sequence[MissionItem], param: Callable[[str], float],
                 limits: FlightLimits, name: str = "mission") -> Flight:
    """Plan and check ``items``; :class:`MissionError` with the MISSION_ACK result if refused."""
    table = flight_table(items, param)
    try:
        flight = flight_from_dict(table, name)
    except ConfigError as e:
        raise MissionError(mav.MAV_MISSION_INVALID, str(e)) from e
    try:
        check_feasible(flight, limits)
    except InfeasibleFlight as e:
        raise MissionError(mav.MAV_MISSION_INVALID, str(e)) from e
    return flight

"""The scope's 3-D view: the arena (the geofence), the robot's true and estimated
position, its thrust axis, the reference and the flight's waypoints, as Foxglove
``SceneUpdate`` and ``FrameTransform`` messages built from one flight-log row.

The log holds the body z-axis, not the full attitude, so the robot frame's rotation is
the one that tilts world z onto it (yaw is not shown).
"""

from __future__ import annotations

import math

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    FrameTransform,
    LinePrimitive,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from hil.runtime import flightlog as FL

WORLD, ROBOT = "world", "robot"
ROBOT_DIAMETER_M = 0.015  # about a RoboBee's wingspan: a dot you can see in a 0.3 m box


def tilt_quaternion(z_axis: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the shortest rotation taking world z onto ``z_axis``."""
    z = np.asarray(z_axis, float)
    n = float(np.linalg.norm(z))
    if not (math.isfinite(n) and n > 0):
        return (0.0, 0.0, 0.0, 1.0)
    z = z / n
    c = float(np.clip(z[2], -1.0, 1.0))
    axis = np.array([-z[1], z[0], 0.0])  # e_z x z
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return (0.0, 0.0, 0.0, 1.0) if c > 0 else (1.0, 0.0, 0.0, 0.0)
    half = 0.5 * math.atan2(s, c)
    ax = axis / s * math.sin(half)
    return (float(ax[0]), float(ax[1]), float(ax[2]), math.cos(half))


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _pose(p: np.ndarray, q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> Pose:
    finite = [float(v) if math.isfinite(v) else 0.0 for v in p]
    return Pose(position=Vector3(x=finite[0], y=finite[1], z=finite[2]),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _sphere(eid: str, t: Timestamp, p: np.ndarray, d: float, rgba) -> SceneEntity:
    return SceneEntity(timestamp=t, frame_id=WORLD, id=eid, spheres=[SpherePrimitive(
        pose=_pose(p), size=Vector3(x=d, y=d, z=d), color=Color(r=rgba[0], g=rgba[1],
                                                                 b=rgba[2], a=rgba[3]))])


def arena(t_ns: int, vmin: np.ndarray, vmax: np.ndarray, waypoints: np.ndarray
          ) -> SceneUpdate:
    """The still part: the geofence box and the waypoints' path."""
    t = _stamp(t_ns)
    lo, hi = np.asarray(vmin, float), np.asarray(vmax, float)
    size = hi - lo
    box = SceneEntity(timestamp=t, frame_id=WORLD, id="arena", cubes=[CubePrimitive(
        pose=_pose(0.5 * (lo + hi)), size=Vector3(x=size[0], y=size[1], z=size[2]),
        color=Color(r=0.6, g=0.6, b=0.7, a=0.08))])
    path = SceneEntity(timestamp=t, frame_id=WORLD, id="waypoints", lines=[LinePrimitive(
        thickness=0.001, points=[Point3(x=float(w[0]), y=float(w[1]), z=float(w[2]))
                                 for w in np.asarray(waypoints, float)],
        color=Color(r=0.2, g=0.6, b=1.0, a=0.8))])
    return SceneUpdate(entities=[box, path])


def robot(t_ns: int, row: np.ndarray) -> tuple[SceneUpdate, FrameTransform]:
    """The moving part at one row: true and estimated position, thrust axis, reference."""
    t = _stamp(t_ns)
    pos, est = row[FL.L_POS:FL.L_POS + 3], row[FL.L_POS_EST:FL.L_POS_EST + 3]
    ref, zax = row[FL.L_REF:FL.L_REF + 3], row[FL.L_ZAXIS:FL.L_ZAXIS + 3]
    q = tilt_quaternion(zax)
    # an arrow points along its pose's +x: turn +x onto the thrust axis (+z, then tilt)
    up = _quat_mul(q, (0.0, -math.sqrt(0.5), 0.0, math.sqrt(0.5)))
    thrust = SceneEntity(timestamp=t, frame_id=WORLD, id="thrust_axis", arrows=[
        ArrowPrimitive(pose=_pose(pos, up), shaft_length=0.02, shaft_diameter=0.001,
                       head_length=0.005, head_diameter=0.003,
                       color=Color(r=1.0, g=0.5, b=0.0, a=1.0))])
    scene = SceneUpdate(entities=[
        _sphere("robot_true", t, pos, ROBOT_DIAMETER_M, (1.0, 0.5, 0.0, 0.9)),
        _sphere("robot_estimated", t, est, 0.6 * ROBOT_DIAMETER_M, (0.2, 0.9, 0.3, 0.8)),
        _sphere("reference", t, ref, 0.4 * ROBOT_DIAMETER_M, (0.2, 0.6, 1.0, 0.9)),
        thrust])
    x, y, z = (float(v) if math.isfinite(v) else 0.0 for v in pos)
    tf = FrameTransform(timestamp=t, parent_frame_id=WORLD, child_frame_id=ROBOT,
                        translation=Vector3(x=x, y=y, z=z),
                        rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
    return scene, tf


def _quat_mul(a, b) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)

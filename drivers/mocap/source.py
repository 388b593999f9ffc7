"""Motion-capture source interface, shaped like libmotioncapture's.

``connect(kind, config)`` -> ``wait_for_next_frame(timeout)`` -> ``rigid_bodies`` /
``rigid_body(name)``, plus the capability flags ``has_latency`` and ``has_timestamps``,
so that a second motion-capture system (OptiTrack, Qualisys, VRPN, ...) is a new
backend registered here, not a new runtime. This is the Python-facing side for tools,
setup and the real-time executive; the compiled tick reads the backend's arrays.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RigidBody:
    """One tracked body in one frame: position (m, world) and orientation."""

    name: str
    position: np.ndarray  # (3,) metres
    rotation: np.ndarray  # (3, 3) body -> world
    quaternion: np.ndarray  # (4,) (w, x, y, z), w >= 0
    occluded: bool = False  # True: the pose is not fresh (repeated last pose)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 for rotation matrix ``R`` (Shepperd)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    out = np.asarray(q, dtype=float)
    out /= np.linalg.norm(out)
    return -out if out[0] < 0 else out


class MotionCaptureSource(ABC):
    """A connected motion-capture system delivering frames of named rigid bodies."""

    #: the system reports its own processing latency per frame (``latency_s``)
    has_latency: bool = False
    #: frames carry a timestamp (``timestamp_ns``; see the backend for its clock)
    has_timestamps: bool = False

    @abstractmethod
    def wait_for_next_frame(self, timeout: float | None = None) -> bool:
        """Block until the next valid frame (True) or until ``timeout`` seconds (False)."""

    @property
    @abstractmethod
    def rigid_bodies(self) -> Mapping[str, RigidBody]:
        """Bodies present in the current frame, by name (occluded ones are absent)."""

    def rigid_body(self, name: str) -> RigidBody | None:
        """The named body in the current frame, or None if it is not in it."""
        return self.rigid_bodies.get(name)

    @property
    @abstractmethod
    def frame_number(self) -> int:
        """The system's number of the current frame (-1 before the first)."""

    @property
    def timestamp_ns(self) -> int | None:
        """Timestamp of the current frame, when ``has_timestamps``."""
        return None

    @property
    def latency_s(self) -> float | None:
        """System-reported latency of the current frame, when ``has_latency``."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook, not abstract
        """Release the connection (idempotent)."""

    def __enter__(self) -> MotionCaptureSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


Factory = Callable[[Mapping[str, Any]], MotionCaptureSource]
_BACKENDS: dict[str, Factory] = {}


def register_backend(kind: str, factory: Factory) -> None:
    """Make ``connect(kind, config)`` build a source with ``factory(config)``."""
    if not kind or not kind.isidentifier():
        raise ValueError(f"backend name must be an identifier, got {kind!r}")
    _BACKENDS[kind] = factory


def available_backends() -> tuple[str, ...]:
    """Registered backend names (built-ins register on import of this package's modules)."""
    _load_builtins()
    return tuple(sorted(_BACKENDS))


def connect(kind: str, config: Mapping[str, Any] | None = None) -> MotionCaptureSource:
    """Open a motion-capture source of type ``kind`` (e.g. ``"vicon_udp"``)."""
    _load_builtins()
    try:
        factory = _BACKENDS[kind]
    except KeyError:
        names = ", ".join(sorted(_BACKENDS)) or "none"
        raise ValueError(f"unknown motion-capture backend {kind!r}; available: {names}") from None
    return factory(dict(config or {}))


# The built-in backends by module, imported (and so registered) on first use, as
# python-can's interface table and drivers.dac.registry name theirs: this interface
# module never imports a backend, so a backend may import it without a circle.
BUILTIN_BACKEND_MODULES = ("drivers.mocap.vicon_udp",)


def _load_builtins() -> None:
    for module in BUILTIN_BACKEND_MODULES:
        importlib.import_module(module)

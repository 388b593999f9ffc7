"""Vicon Tracker UDP object stream backend: socket, allowlist, timestamps, compiled parse.

Receives into one preallocated buffer (``recvmsg_into``), asks the kernel for a receive
timestamp (``SO_TIMESTAMPNS``, CLOCK_REALTIME) and falls back to reading
CLOCK_MONOTONIC right after the receive when the OS gives none (``timestamp_kind`` says
which). Every datagram, accepted or not, goes through the compiled validator, so the
per-reason reject counters cover everything that reached the port. Binds 127.0.0.1:51001
and accepts only loopback sources unless configured otherwise.
"""

from __future__ import annotations

import ipaddress
import platform
import socket
import struct
import sys
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from drivers.mocap import vicon_wire as wire
from drivers.mocap.source import (
    MotionCaptureSource,
    RigidBody,
    matrix_to_quaternion,
    register_backend,
)
from hil.core.config import shipped, shipped_if_none

TS_KERNEL = "kernel_realtime"  # SO_TIMESTAMPNS: CLOCK_REALTIME at packet arrival
TS_MONOTONIC = "monotonic_fallback"  # CLOCK_MONOTONIC read after recv returned


def _so_timestampns() -> int | None:
    """SO_TIMESTAMPNS, which Python's socket module does not export (Linux: 35 on the
    generic ABI, 64-bit timespec in the control message); None where unsure."""
    value = getattr(socket, "SO_TIMESTAMPNS", None)
    if value is not None:
        return value
    generic = platform.machine() in ("x86_64", "aarch64", "riscv64", "ppc64le", "s390x")
    if sys.platform.startswith("linux") and generic and struct.calcsize("P") == 8:
        return 35
    return None


_SO_TIMESTAMPNS = _so_timestampns()
# Keys of a [vicon] config section that configure the emulator, not the receiver.
EMULATOR_KEYS = frozenset({
    "rate_hz", "block_size", "pos_noise_m", "pos_bias_m", "rot_noise_rad", "loss",
    "duplication", "reorder", "reorder_hold_s", "occlusion", "occlusion_frames",
    "occlusion_repeat", "latency_s", "jitter_s", "n_slots", "first_frame",
})  # fmt: skip
_ANC_SIZE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 0


class SourceAllowlist:
    """Source addresses allowed to feed us: exact IPs and CIDR networks."""

    def __init__(self, entries: Iterable[str]) -> None:
        self._nets = []
        for e in entries:
            try:
                self._nets.append(ipaddress.ip_network(e.strip(), strict=False))
            except ValueError:
                raise ValueError(f"allowlist entry {e!r} is not an IP address or network") from None
        self._cache: dict[str, bool] = {}

    def __contains__(self, ip: str) -> bool:
        hit = self._cache.get(ip)
        if hit is None:
            try:
                addr = ipaddress.ip_address(ip)
                hit = any(addr in n for n in self._nets)
            except ValueError:
                hit = False
            if len(self._cache) < 1024:  # bounded: a flood of spoofed sources can't grow it
                self._cache[ip] = hit
        return hit


class ViconUDPSource(MotionCaptureSource):
    """Vicon Tracker UDP object stream receiver (a ``MotionCaptureSource`` backend).

    ``objects``: names to report (empty: every object in the frame). Tracker's UDP
    stream carries no latency figure, so ``has_latency`` is False; ``timestamp_ns`` is
    the receive time (kernel timestamp where available).
    """

    has_latency = False
    has_timestamps = True

    def __init__(
        self,
        *,
        bind: str | None = None,
        port: int | None = None,
        allowlist: Iterable[str] | None = None,
        objects: Iterable[str] = (),
        pos_bound_m: float | None = None,
        buffer_size: int | None = None,
        max_objects: int = 32,
        kernel_timestamps: bool | None = None,
        frame_window: int | None = None,
        repeat_is_stale: bool | None = None,
    ) -> None:
        """Arguments left out (None) take the shipped ``[vicon]`` values (configs/default.toml:
        loopback, port 51001, only 127.0.0.1 allowed)."""
        bind = shipped_if_none(bind, "vicon.bind")
        port = shipped_if_none(port, "vicon.port")
        if allowlist is None:
            allowlist = [e for e in shipped("vicon.allowlist").split(",") if e.strip()]
        pos_bound_m = shipped_if_none(pos_bound_m, "vicon.pos_bound_m")
        buffer_size = shipped_if_none(buffer_size, "vicon.buffer_size")
        kernel_timestamps = shipped_if_none(kernel_timestamps, "vicon.kernel_timestamps")
        frame_window = shipped_if_none(frame_window, "vicon.frame_window")
        repeat_is_stale = shipped_if_none(repeat_is_stale, "vicon.repeat_is_stale")
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {port}")
        if not pos_bound_m > 0:
            raise ValueError(f"pos_bound_m must be > 0, got {pos_bound_m}")
        if buffer_size < wire.HEADER_SIZE:
            raise ValueError(f"buffer_size must be >= {wire.HEADER_SIZE}, got {buffer_size}")
        self.allowlist = SourceAllowlist(allowlist)
        self.objects = tuple(objects)
        for name in self.objects:
            wire.name_bytes(name)  # validates
        self.pos_bound_m = float(pos_bound_m)
        self.repeat_is_stale = repeat_is_stale
        self.state = wire.new_state(frame_window)
        self.counters = wire.new_counters()
        self.truncated = 0  # datagrams longer than the buffer (then validated as cut)
        self.buf = np.zeros(buffer_size, dtype=np.uint8)
        self._view = memoryview(self.buf)
        self._names = np.zeros((max_objects, wire.NAME_SIZE), dtype=np.uint8)
        self._poses = np.zeros((max_objects, wire.OUT_SIZE))
        # the parser compiled (or loaded) before the socket exists: compiling on the
        # first datagram lost the first 60-110 of a 500 Hz stream
        wire.parse_datagram_all(np.zeros(wire.HEADER_SIZE, np.uint8), 0, False,
                                wire.new_state(frame_window), self.pos_bound_m,
                                wire.new_counters(), self._names.copy(), self._poses.copy())
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((bind, int(port)))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot bind UDP {bind}:{port}: {exc.strerror or exc}") from None
        self.timestamp_kind = TS_MONOTONIC
        if kernel_timestamps and _SO_TIMESTAMPNS is not None and _ANC_SIZE:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.timestamp_kind = TS_KERNEL
            except OSError:
                pass
        self._bodies: dict[str, RigidBody] = {}
        self._prev: dict[str, np.ndarray] = {}
        self._frame = -1
        self._ts_ns: int | None = None
        self.last_source: tuple[str, int] | None = None
        self.last_nbytes = 0
        self.last_ts_kind = self.timestamp_kind
        self.last_recv_monotonic_ns = 0

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> ViconUDPSource:
        """Build from a mapping: keyword names, or a whole ``[vicon]`` config section.

        In a section, ``object`` names the one object and ``allowlist`` may be a
        comma-separated string; the emulator's keys (``EMULATOR_KEYS``) are ignored.
        """
        known = {
            "bind", "port", "allowlist", "objects", "pos_bound_m", "buffer_size",
            "max_objects", "kernel_timestamps", "frame_window", "repeat_is_stale",
        }  # fmt: skip
        cfg = {k: v for k, v in config.items() if k not in EMULATOR_KEYS}
        if "object" in cfg:
            cfg["objects"] = [cfg.pop("object")]
        if isinstance(cfg.get("allowlist"), str):
            cfg["allowlist"] = [e for e in cfg["allowlist"].split(",") if e.strip()]
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"unknown vicon_udp option(s): {', '.join(unknown)}")
        return cls(**cfg)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port); useful with port 0."""
        return self.sock.getsockname()

    # ---- one datagram ------------------------------------------------------------------
    def receive(self, timeout: float | None) -> int | None:
        """Receive and validate one datagram; its status, or None on timeout.

        Status >= 0 is the number of objects in a valid frame; negative is ``-REJ_*``.
        """
        self.sock.settimeout(timeout)
        try:
            nbytes, anc, flags, addr = self.sock.recvmsg_into([self._view], _ANC_SIZE)
        except (TimeoutError, BlockingIOError):
            return None
        mono = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        self.last_recv_monotonic_ns = mono
        ts, kind = mono, TS_MONOTONIC
        for level, ctype, data in anc:
            if level == socket.SOL_SOCKET and ctype == _SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = struct.unpack("qq", data[:16])
                ts, kind = sec * 1_000_000_000 + nsec, TS_KERNEL
        if flags & getattr(socket, "MSG_TRUNC", 0):
            self.truncated += 1
        self.last_source = addr
        self.last_nbytes = nbytes
        ok = addr[0] in self.allowlist
        k = wire.parse_datagram_all(
            self.buf, nbytes, ok, self.state, self.pos_bound_m, self.counters,
            self._names, self._poses,
        )  # fmt: skip
        if k >= 0:
            self._publish(k)
            self._ts_ns = ts
            self.last_ts_kind = kind
        return int(k)

    def _publish(self, k: int) -> None:
        bodies: dict[str, RigidBody] = {}
        for i in range(k):
            name = wire.decode_name(self._names[i])
            if (self.objects and name not in self.objects) or name in bodies:
                continue
            pose = self._poses[i].copy()
            stale = False
            if self.repeat_is_stale:
                prev = self._prev.get(name)
                stale = prev is not None and bool(np.array_equal(prev, pose))
                self._prev[name] = pose
            R = pose[3:12].reshape(3, 3)
            bodies[name] = RigidBody(name, pose[0:3], R, matrix_to_quaternion(R), stale)
        self._bodies = bodies
        self._frame = int(self.state[wire.VS_LAST_FRAME])

    # ---- MotionCaptureSource --------------------------------------------------------------
    def wait_for_next_frame(self, timeout: float | None = None) -> bool:
        """Receive until a valid frame arrives (True) or ``timeout`` s pass (False)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if remaining == 0.0:
                return False
            status = self.receive(remaining)
            if status is None:
                return False
            if status >= 0:
                return True

    @property
    def rigid_bodies(self) -> Mapping[str, RigidBody]:
        return self._bodies

    @property
    def frame_number(self) -> int:
        return self._frame

    @property
    def timestamp_ns(self) -> int | None:
        """Receive time of the current frame (clock: ``last_ts_kind``)."""
        return self._ts_ns

    def reject_counts(self) -> dict[str, int]:
        """Rejects by reason since start."""
        return wire.reject_counts(self.counters)

    def counter_summary(self) -> dict[str, int]:
        """All counters by name, including accepted/absent and truncated datagrams."""
        out = wire.counter_summary(self.counters)
        out["truncated"] = self.truncated
        return out

    def reset(self) -> None:
        """Forget the frame-number history (after a Tracker restart)."""
        wire.reset_state(self.state)
        self._prev.clear()

    def close(self) -> None:
        self.sock.close()


register_backend("vicon_udp", ViconUDPSource.from_config)

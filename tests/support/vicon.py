"""Vicon datagrams and loopback ports for the receiver's and hil-vicon's tests."""

from __future__ import annotations

import socket

import numpy as np

from drivers.mocap import vicon_wire as w


def encode(frame: int, poses: dict[str, tuple], block: int = 256) -> bytes:
    names = np.stack([w.name_bytes(n) for n in poses])
    arr = np.array([poses[n] for n in poses], dtype=float)
    buf = np.zeros(2048, dtype=np.uint8)
    n = w.encode_datagram(buf, frame, names, arr, np.ones(len(poses), dtype=np.bool_), block)
    return buf[:n].tobytes()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

"""Seeded random streams for compiled code.

The world's randomness (per-robot unknowns, mocap noise, loss, jitter) must be
bit-identical for the same seed and independent between streams, inside and
outside numba. numba's ``np.random`` is one global state per thread, so we keep
each stream's state explicitly in a ``uint64[4]`` array (xoshiro256**).
"""

from __future__ import annotations

import numpy as np
from numba import njit, uint64

_MASK = 0xFFFFFFFFFFFFFFFF


def new_stream(seed: int, stream: int = 0) -> np.ndarray:
    """State array for stream ``stream`` of ``seed`` (splitmix64 expansion)."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(stream) * 0xD1B54A32D192ED03 + 1) & _MASK
    out = np.empty(4, dtype=np.uint64)
    for i in range(4):
        x = (x + 0x9E3779B97F4A7C15) & _MASK
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        out[i] = z ^ (z >> 31)
    return out


@njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << uint64(k)) | (x >> uint64(64 - k))


@njit(cache=True)
def next_u64(s: np.ndarray) -> np.uint64:
    """Next 64-bit output of xoshiro256** (advances ``s`` in place)."""
    result = _rotl(s[1] * uint64(5), 7) * uint64(9)
    t = s[1] << uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@njit(cache=True)
def uniform(s: np.ndarray) -> float:
    """Uniform double in [0, 1)."""
    return float(next_u64(s) >> uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def normal(s: np.ndarray) -> float:
    """Standard normal (Box-Muller; one draw per call, deterministic)."""
    u1 = uniform(s)
    u2 = uniform(s)
    if u1 < 1e-300:
        u1 = 1e-300
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)

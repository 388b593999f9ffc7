"""Lockstep motion-capture sampling: the camera's view of the plant.

Every camera frame (``rate_hz``, 500 Hz) the true pose is captured with seeded
position and orientation noise and queued; it is released to the runtime after a
fixed transport latency, or lost with ``loss_prob``. Pure compiled state
machine over arrays, so it runs inside the lockstep kernel.

Sample layout (float64[MS_N]): frame number, position (m), R row-major.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from firmware_sim.plant import PX_POS, PX_R
from firmware_sim.rng import normal, uniform

MS_FRAME = 0
MS_POS = 1
MS_R = 4
MS_N = 13

# parameters
MP_CAM_TICKS = 0      # ticks between camera frames
MP_LAT_TICKS = 1      # release delay in ticks
MP_POS_NOISE = 2
MP_ROT_NOISE = 3
MP_LOSS = 4
MP_N = 5

# state: [0] next frame number, [1] queue head, [2] queue count
QUEUE_CAP = 256


def sampler_params(cfg: dict, dt: float) -> np.ndarray:
    """Pack ``[mocap]`` for compiled code (rate and latency rounded to whole ticks)."""
    m = cfg["mocap"]
    p = np.zeros(MP_N)
    p[MP_CAM_TICKS] = max(1, round(1.0 / (m["rate_hz"] * dt)))
    p[MP_LAT_TICKS] = round(m["latency_s"] / dt)
    p[MP_POS_NOISE] = m["pos_noise_m"]
    p[MP_ROT_NOISE] = m["rot_noise_rad"]
    p[MP_LOSS] = m["loss_prob"]
    return p


def sampler_state() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(counters int64[3], queue float64[QUEUE_CAP, MS_N], release ticks int64[QUEUE_CAP])."""
    return (np.zeros(3, np.int64), np.zeros((QUEUE_CAP, MS_N)), np.zeros(QUEUE_CAP, np.int64))


@njit(cache=True)
def _noisy_rotation(x: np.ndarray, sigma: float, rng: np.ndarray, out: np.ndarray) -> None:
    """R_meas = R exp([d]x) with d ~ N(0, sigma^2 I), first order plus re-orthonormalisation."""
    dx = sigma * normal(rng)
    dy = sigma * normal(rng)
    dz = sigma * normal(rng)
    # E = I + [d]x + 0.5 [d]x^2 (second order; exact enough for mrad noise)
    e00 = 1.0 - 0.5 * (dy * dy + dz * dz)
    e11 = 1.0 - 0.5 * (dx * dx + dz * dz)
    e22 = 1.0 - 0.5 * (dx * dx + dy * dy)
    e01 = -dz + 0.5 * dx * dy
    e10 = dz + 0.5 * dx * dy
    e02 = dy + 0.5 * dx * dz
    e20 = -dy + 0.5 * dx * dz
    e12 = -dx + 0.5 * dy * dz
    e21 = dx + 0.5 * dy * dz
    for i in range(3):
        a = x[PX_R + 3 * i]
        b = x[PX_R + 3 * i + 1]
        c = x[PX_R + 3 * i + 2]
        out[MS_R + 3 * i] = a * e00 + b * e10 + c * e20
        out[MS_R + 3 * i + 1] = a * e01 + b * e11 + c * e21
        out[MS_R + 3 * i + 2] = a * e02 + b * e12 + c * e22


@njit(cache=True)
def sampler_capture(p: np.ndarray, counters: np.ndarray, queue: np.ndarray,
                    release: np.ndarray, k: int, x: np.ndarray, rng: np.ndarray) -> None:
    """At a camera tick, capture the plant pose into the latency queue."""
    cam = int(p[MP_CAM_TICKS])
    if k % cam != 0:
        return
    frame = counters[0]
    counters[0] += 1
    lost = p[MP_LOSS] > 0.0 and uniform(rng) < p[MP_LOSS]
    if lost or counters[2] >= QUEUE_CAP:
        return
    slot = (counters[1] + counters[2]) % QUEUE_CAP
    row = queue[slot]
    row[MS_FRAME] = frame
    for i in range(3):
        row[MS_POS + i] = x[PX_POS + i] + p[MP_POS_NOISE] * normal(rng)
    _noisy_rotation(x, p[MP_ROT_NOISE], rng, row)
    release[slot] = k + int(p[MP_LAT_TICKS])
    counters[2] += 1


@njit(cache=True)
def sampler_release(counters: np.ndarray, queue: np.ndarray, release: np.ndarray, k: int,
                    out: np.ndarray) -> bool:
    """Pop every sample due by tick ``k``; the newest lands in ``out``. True if any."""
    got = False
    while counters[2] > 0 and release[counters[1]] <= k:
        row = queue[counters[1]]
        for i in range(MS_N):
            out[i] = row[i]
        counters[1] = (counters[1] + 1) % QUEUE_CAP
        counters[2] -= 1
        got = True
    return got

"""State estimation from motion capture: filtered derivatives at the tick rate.

As in the paper (section V-A), velocity, acceleration and angular velocity come
from filtered derivatives of the 500 Hz pose. Each channel (3 of position, 9 of
the rotation matrix) runs through a 3rd-order Butterworth state-variable filter
at 10 kHz, fed the latest pose (held between frames). Its states are the
filtered value and its first two derivatives, so acceleration is proper (no
numeric differentiation of noise) and the same code serves r, r', r'' and
R, R', R''. The filter is discretised exactly (zero-order hold) at set-up.

From R and R': omega_x = z.y', omega_y = x.z', omega_z = y.x' (docs/controller.md),
and omega_z' = y'.x' + y.x''.

Estimate layout (float64[ES_N]): r, r', r'', R (row-major, orthonormalised),
omega, omega' (only z is reliable), pose age in ticks.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.core.config import RigConfig
from hil.core.fields import Layout
from hil.core.rotation import orthonormal_frame

ESTIMATOR_STATE = Layout("ES_", (
    ("pos", 3),
    ("vel", 3),
    ("acc", 3),
    ("r", 9),
    ("omega", 3),
    ("omega_dot", 3),
))
ES_POS = ESTIMATOR_STATE.POS
ES_VEL = ESTIMATOR_STATE.VEL
ES_ACC = ESTIMATOR_STATE.ACC
ES_R = ESTIMATOR_STATE.R
ES_OMEGA = ESTIMATOR_STATE.OMEGA
ES_OMEGA_DOT = ESTIMATOR_STATE.OMEGA_DOT
ES_N = ESTIMATOR_STATE.size

N_FILTER_CH = 12  # 3 position + 9 rotation channels


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (set-up only)."""
    norm = np.abs(a).sum(axis=1).max()
    s = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0 else 0
    b = a / (2.0**s)
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for i in range(1, 20):
        term = term @ b / i
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def butterworth3_discrete(cutoff_hz: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of y''' = w^3 (u - y) - 2 w^2 y' - 2 w y''."""
    w = 2.0 * np.pi * cutoff_hz
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-w**3, -2 * w**2, -2 * w]])
    b = np.array([0.0, 0.0, w**3])
    m = np.zeros((4, 4))
    m[:3, :3] = a * dt
    m[:3, 3] = b * dt
    e = _expm(m)
    return np.ascontiguousarray(e[:3, :3]), np.ascontiguousarray(e[:3, 3])


def estimator_params(cfg: RigConfig, dt: float) -> np.ndarray:
    """Filter matrices packed as float64[2, 12]: row 0 position, row 1 rotation (Ad | Bd)."""
    e = cfg["estimator"]
    out = np.zeros((2, 12))
    for row, key in enumerate(("pos_cutoff_hz", "rot_cutoff_hz")):
        ad, bd = butterworth3_discrete(e[key], dt)
        out[row, :9] = ad.ravel()
        out[row, 9:] = bd
    return out


def estimator_state() -> np.ndarray:
    """Filter states float64[N_FILTER_CH, 3] (value, first, second derivative)."""
    return np.zeros((N_FILTER_CH, 3))


@njit(cache=True)
def estimator_reset(fs: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> None:
    """Start the filters at rest on a pose (no start-up transient)."""
    for c in range(N_FILTER_CH):
        v = pos[c] if c < 3 else rot[c - 3]
        fs[c, 0] = v
        fs[c, 1] = 0.0
        fs[c, 2] = 0.0


@njit(cache=True)
def _filter_step(fp: np.ndarray, row: int, s: np.ndarray, u: float) -> None:
    y0 = fp[row, 0] * s[0] + fp[row, 1] * s[1] + fp[row, 2] * s[2] + fp[row, 9] * u
    y1 = fp[row, 3] * s[0] + fp[row, 4] * s[1] + fp[row, 5] * s[2] + fp[row, 10] * u
    y2 = fp[row, 6] * s[0] + fp[row, 7] * s[1] + fp[row, 8] * s[2] + fp[row, 11] * u
    s[0] = y0
    s[1] = y1
    s[2] = y2


@njit(cache=True)
def estimator_update(fp: np.ndarray, fs: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                     est: np.ndarray) -> None:
    """One tick: filter the held pose and derive the estimate (writes ``est``)."""
    for c in range(N_FILTER_CH):
        u = pos[c] if c < 3 else rot[c - 3]
        _filter_step(fp, 0 if c < 3 else 1, fs[c], u)
    for i in range(3):
        est[ES_POS + i] = fs[i, 0]
        est[ES_VEL + i] = fs[i, 1]
        est[ES_ACC + i] = fs[i, 2]
    # filtered R: orthonormalise (z first, then x) for use as the attitude
    xx, xy, xz, yx, yy, yz, zx, zy, zz = orthonormal_frame(
        fs[3 + 2, 0], fs[3 + 5, 0], fs[3 + 8, 0], fs[3 + 0, 0], fs[3 + 3, 0], fs[3 + 6, 0])
    est[ES_R + 0], est[ES_R + 1], est[ES_R + 2] = xx, yx, zx
    est[ES_R + 3], est[ES_R + 4], est[ES_R + 5] = xy, yy, zy
    est[ES_R + 6], est[ES_R + 7], est[ES_R + 8] = xz, yz, zz
    # derivatives of the columns x, y, z from the filters (channel 3 + 3*i + j is R_ij)
    dxx, dxy, dxz = fs[3 + 0, 1], fs[3 + 3, 1], fs[3 + 6, 1]
    dyx, dyy, dyz = fs[3 + 1, 1], fs[3 + 4, 1], fs[3 + 7, 1]
    dzx, dzy, dzz = fs[3 + 2, 1], fs[3 + 5, 1], fs[3 + 8, 1]
    ddxx, ddxy, ddxz = fs[3 + 0, 2], fs[3 + 3, 2], fs[3 + 6, 2]
    est[ES_OMEGA] = zx * dyx + zy * dyy + zz * dyz
    est[ES_OMEGA + 1] = xx * dzx + xy * dzy + xz * dzz
    est[ES_OMEGA + 2] = yx * dxx + yy * dxy + yz * dxz
    est[ES_OMEGA_DOT] = 0.0
    est[ES_OMEGA_DOT + 1] = 0.0
    est[ES_OMEGA_DOT + 2] = (dyx * dxx + dyy * dxy + dyz * dxz) + (yx * ddxx + yy * ddxy
                                                                     + yz * ddxz)

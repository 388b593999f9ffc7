"""Rotation-matrix helpers shared by the plant and the estimator."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def orthonormal_frame(zx: float, zy: float, zz: float, xx: float, xy: float, xz: float):
    """Gram-Schmidt with z-hat first (the thrust axis keeps its direction), x-hat next,
    y-hat = z x x. Returns the columns (x, y, z) as nine floats: xx, xy, xz, yx, ..."""
    n = np.sqrt(zx * zx + zy * zy + zz * zz)
    zx, zy, zz = zx / n, zy / n, zz / n
    d = xx * zx + xy * zy + xz * zz
    xx, xy, xz = xx - d * zx, xy - d * zy, xz - d * zz
    n = np.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / n, xy / n, xz / n
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    return xx, xy, xz, yx, yy, yz, zx, zy, zz


@njit(cache=True)
def rotate_body(rot: np.ndarray, tx: float, ty: float, tz: float, out: np.ndarray) -> None:
    """``out`` = R exp([theta]x): R (row-major) turned by the body-frame rotation vector
    ``theta = (tx, ty, tz)`` (Rodrigues), re-orthonormalised. Scalars only: it runs in
    the tick."""
    a = math.sqrt(tx ** 2 + ty ** 2 + tz ** 2)
    if a < 1e-12:
        for i in range(9):
            out[i] = rot[i]
        return
    kx, ky, kz = tx / a, ty / a, tz / a
    s, c = math.sin(a), math.cos(a)
    v = 1.0 - c
    # columns 0 and 2 of E = exp([theta]x); the second follows (orthonormal_frame)
    e0, e2 = c + kx * kx * v, kx * kz * v + ky * s
    e3, e5 = ky * kx * v + kz * s, ky * kz * v - kx * s
    e6, e8 = kz * kx * v - ky * s, c + kz * kz * v
    # columns x and z of R E (row i: rot[3i:3i+3] times E's columns 0 and 2)
    m0 = rot[0] * e0 + rot[1] * e3 + rot[2] * e6
    m3 = rot[3] * e0 + rot[4] * e3 + rot[5] * e6
    m6 = rot[6] * e0 + rot[7] * e3 + rot[8] * e6
    m2 = rot[0] * e2 + rot[1] * e5 + rot[2] * e8
    m5 = rot[3] * e2 + rot[4] * e5 + rot[5] * e8
    m8 = rot[6] * e2 + rot[7] * e5 + rot[8] * e8
    xx, xy, xz, yx, yy, yz, zx, zy, zz = orthonormal_frame(m2, m5, m8, m0, m3, m6)
    out[0], out[1], out[2] = xx, yx, zx
    out[3], out[4], out[5] = xy, yy, zy
    out[6], out[7], out[8] = xz, yz, zz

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
def rotate_body(rot: np.ndarray, th: np.ndarray, out: np.ndarray) -> None:
    """``out`` = R exp([theta]x): R (row-major) turned by the body-frame rotation vector
    ``theta`` (Rodrigues), re-orthonormalised."""
    a = math.sqrt(th[0] ** 2 + th[1] ** 2 + th[2] ** 2)
    if a < 1e-12:
        for i in range(9):
            out[i] = rot[i]
        return
    kx, ky, kz = th[0] / a, th[1] / a, th[2] / a
    s, c = math.sin(a), math.cos(a)
    v = 1.0 - c
    e = np.empty(9)
    e[0], e[1], e[2] = c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s
    e[3], e[4], e[5] = ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s
    e[6], e[7], e[8] = kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v
    m = np.empty(9)
    for i in range(3):
        for j in range(3):
            m[3 * i + j] = (rot[3 * i] * e[j] + rot[3 * i + 1] * e[3 + j]
                            + rot[3 * i + 2] * e[6 + j])
    xx, xy, xz, yx, yy, yz, zx, zy, zz = orthonormal_frame(m[2], m[5], m[8], m[0], m[3], m[6])
    out[0], out[1], out[2] = xx, yx, zx
    out[3], out[4], out[5] = xy, yy, zy
    out[6], out[7], out[8] = xz, yz, zz

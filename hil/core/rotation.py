"""Rotation-matrix helpers shared by the plant and the estimator."""

from __future__ import annotations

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

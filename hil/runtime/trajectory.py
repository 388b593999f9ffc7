"""Reference trajectories as piecewise polynomials, evaluated in compiled code.

Layout shared by the planner and the tick: ``coef[seg, axis, i]`` is the
coefficient of ``tau**i`` (ascending powers, ``tau`` = time since the segment's
start knot), ``knots[seg]``..``knots[seg+1]`` the segment's absolute time span.
Before the first knot and after the last, the reference holds the end position
with zero derivatives (hover before/after the manoeuvre).
"""

from __future__ import annotations

import numpy as np
from numba import njit

N_DERIV = 5  # r, r', r'', r''', r''''
MAX_COEF = 16

# falling factorials i!/(i-d)! for the derivative Horner sums (a compile-time constant)
_FALLING = np.array([[float(np.prod(np.arange(i - d + 1, i + 1))) if i >= d else 0.0
                      for i in range(MAX_COEF)] for d in range(N_DERIV)])


@njit(cache=True)
def eval_reference(coef: np.ndarray, knots: np.ndarray, t: float, out: np.ndarray) -> None:
    """Write r_d .. r_d^(4) at time ``t`` into ``out[5, 3]`` (no allocation)."""
    nseg = coef.shape[0]
    ncoef = coef.shape[2]
    if t <= knots[0]:
        seg = 0
        tau = 0.0
        clamp = True
    elif t >= knots[nseg]:
        seg = nseg - 1
        tau = knots[nseg] - knots[nseg - 1]
        clamp = True
    else:
        seg = 0
        while seg < nseg - 1 and t >= knots[seg + 1]:
            seg += 1
        tau = t - knots[seg]
        clamp = False
    for a in range(3):
        for d in range(N_DERIV):
            if clamp and d > 0:
                out[d, a] = 0.0
                continue
            acc = 0.0
            # Horner on the d-th derivative: sum_i c_i * i!/(i-d)! * tau^(i-d)
            for i in range(ncoef - 1, d - 1, -1):
                acc = acc * tau + coef[seg, a, i] * _FALLING[d, i]
            out[d, a] = acc


@njit(cache=True)
def eval_reference_many(
    coef: np.ndarray, knots: np.ndarray, t: np.ndarray, out: np.ndarray
) -> None:
    """``out[k] = eval_reference(t[k])`` for a whole time grid (``out`` shape (N, 5, 3)).

    For plots, feasibility checks and logs: one compiled call instead of N.
    """
    for k in range(t.shape[0]):
        eval_reference(coef, knots, t[k], out[k])


def sample_reference(coef: np.ndarray, knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """r_d .. r_d^(4) on a time grid, shape (N, 5, 3) (allocates; not for the tick)."""
    tt = np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1))
    out = np.zeros((tt.shape[0], N_DERIV, 3))
    eval_reference_many(coef, knots, tt, out)
    return out


def constant_reference(
    position: np.ndarray, t0: float = 0.0, t1: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """A hover reference: one segment holding ``position``."""
    coef = np.zeros((1, 3, 10))
    coef[0, :, 0] = np.asarray(position, dtype=np.float64)
    return coef, np.array([t0, t1], dtype=np.float64)

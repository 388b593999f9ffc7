"""The benchmark's kernel loop: ``runtime_tick`` over recorded inputs, nothing else.

``hil.tools.bench`` times it (``hil-bench``'s kernel row) and compares it with the same
source interpreted; it is one of the rig's compiled loops, so it lives with them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.runtime.tick import RT_FRAME, Runtime, runtime_tick


@njit(cache=False)
def kernel_loop(poses: np.ndarray, pose_new: np.ndarray, frames: np.ndarray, R: Runtime,
                coef: np.ndarray, knots: np.ndarray, px_log: np.ndarray, rows: np.ndarray,
                codes_out: np.ndarray, causes: np.ndarray) -> int:
    """Run ``runtime_tick`` over recorded inputs; one row, code triple and cause per tick.

    Why a loop of its own: it is exactly the work the real-time loop does between the
    parser and the end of the tick, with nothing else (no socket, no clock, no
    histogram) so its time per tick is the kernel's cost. ``rt[RT_FRAME]`` is set as
    the parser would have set it, so the log rows equal the lockstep flight's.

    Not cached on purpose: numba's cache is invalidated by changes to *this* file
    only, and the compiled loop embeds ``runtime_tick``; a cached copy could measure
    (and compare) a kernel older than the source. Compiling it costs ~1.5 s per run.
    """
    n = poses.shape[0]
    for k in range(n):
        new = pose_new[k]
        if new:
            R.rt[RT_FRAME] = frames[k]
        R.pose[:] = poses[k]
        causes[k] = runtime_tick(R, k, new, coef, knots, 0, px_log, rows[k])
        for i in range(R.codes.shape[0]):
            codes_out[k, i] = R.codes[i]
    return n

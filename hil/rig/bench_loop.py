"""The benchmark's kernel loop: ``runtime_tick`` over recorded inputs, nothing else.

``hil.tools.bench`` times it (``hil-bench``'s kernel row) and compares it with the same
source interpreted; it is one of the rig's compiled loops, so it lives with them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hil.runtime.tick import RT_FRAME, runtime_tick


@njit(cache=False)
def kernel_loop(poses: np.ndarray, pose_new: np.ndarray, frames: np.ndarray, dt: float,
                rt: np.ndarray, fp: np.ndarray, fs: np.ndarray, est: np.ndarray,
                coef: np.ndarray, knots: np.ndarray, ref: np.ndarray, cp: np.ndarray,
                cs: np.ndarray, cwork: np.ndarray, wrench: np.ndarray, diag: np.ndarray,
                sp: np.ndarray, ss: np.ndarray, si: np.ndarray, mode: int, dp: np.ndarray,
                dstate: np.ndarray, volts: np.ndarray, codes: np.ndarray, ring: np.ndarray,
                px_log: np.ndarray, rows: np.ndarray, codes_out: np.ndarray,
                causes: np.ndarray) -> int:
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
            rt[RT_FRAME] = frames[k]
        causes[k] = runtime_tick(k, dt, new, poses[k], rt, fp, fs, est, coef, knots, ref, cp,
                                 cs, cwork, wrench, diag, sp, ss, si, 0, mode, dp, dstate,
                                 volts, codes, ring, px_log, rows[k])
        for i in range(codes.shape[0]):
            codes_out[k, i] = codes[i]
    return n

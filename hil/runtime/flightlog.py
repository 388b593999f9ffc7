"""The per-tick flight log: one row per executed tick, readable with one numpy call.

The kernel writes a float64[n, LOG_N] buffer; on disk it is a structured
``.npy`` (``np.load(path)`` gives named fields, e.g. ``log["pos"][:, 0]``).
The ``digest`` is the sha256 of the rows' bytes, so two runs with the same
inputs can be compared without diffing files.

Fields (SI units, world frame z up, body rates in the body frame):
  t              s, tick time k*dt
  pos            true position (plant), m
  pos_est        estimated position, m
  ref            reference position r_d, m
  vel_est        estimated velocity, m/s
  omega_est      estimated body rates, rad/s
  zaxis          true body z-axis (thrust direction) in the world frame
  wrench         commanded (T_c m/s^2, tau_x, tau_y, tau_z N m) as sent to the actuators
  a_hat          estimates (T_o m/s^2, eps_x rad, eps_y rad)
  tau_hat        torque-offset estimates, N m
  s_gamma        altitude sliding variable
  s_tau          lateral sliding variable (3)
  gamma          measured normalized thrust, m/s^2
  sat            saturation flags (1 thrust, 2 torque)
  adapting       1 when the estimates were updated this tick
  pose_new       1 when a new mocap frame reached the estimator this tick
  frame          mocap frame number of the latest accepted pose (-1 before the first)
  cutoff         safety cut-off cause code (0 none; see hil.runtime.safety.CAUSE_NAMES)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from numba import njit

from hil.core import recorder
from hil.core.fields import Layout

LOG = Layout("L_", (
    ("t", 1), ("pos", 3), ("pos_est", 3), ("ref", 3), ("vel_est", 3), ("omega_est", 3),
    ("zaxis", 3), ("wrench", 4), ("a_hat", 3), ("tau_hat", 3), ("s_gamma", 1), ("s_tau", 3),
    ("gamma", 1), ("sat", 1), ("adapting", 1), ("pose_new", 1), ("frame", 1), ("cutoff", 1),
))
LOG_N = LOG.size

L_T = LOG.T
L_POS = LOG.POS
L_POS_EST = LOG.POS_EST
L_REF = LOG.REF
L_VEL_EST = LOG.VEL_EST
L_OMEGA_EST = LOG.OMEGA_EST
L_ZAXIS = LOG.ZAXIS
L_WRENCH = LOG.WRENCH
L_A_HAT = LOG.A_HAT
L_TAU_HAT = LOG.TAU_HAT
L_S_GAMMA = LOG.S_GAMMA
L_S_TAU = LOG.S_TAU
L_GAMMA = LOG.GAMMA
L_SAT = LOG.SAT
L_ADAPTING = LOG.ADAPTING
L_POSE_NEW = LOG.POSE_NEW
L_FRAME = LOG.FRAME
L_CUTOFF = LOG.CUTOFF

LOG_DTYPE = LOG.dtype(np.float64)
assert LOG_DTYPE.itemsize == 8 * LOG_N


def column_name(col: int) -> str:
    """The field a flat log column belongs to (e.g. 7 -> 'pos_est')."""
    return LOG.column_name(col)


def as_records(rows: np.ndarray) -> np.ndarray:
    """View a float64[n, LOG_N] buffer as the structured log (no copy)."""
    return np.ascontiguousarray(rows).view(LOG_DTYPE).reshape(rows.shape[0])


def digest(rows: np.ndarray) -> str:
    """sha256 of the log rows' bytes (hashed in place: a 5 s log is 20 MB)."""
    return hashlib.sha256(memoryview(np.ascontiguousarray(rows)).cast("B")).hexdigest()


_FNV_OFFSET = np.uint64(0xCBF29CE484222325)
_FNV_PRIME = np.uint64(0x100000001B3)


@njit(cache=True)
def _fnv1a64(words: np.ndarray) -> np.uint64:
    """Four interleaved FNV-1a lanes (word i feeds lane i % 4), folded at the end:
    the lanes' multiplies overlap, so it runs at ~0.4 ns per word instead of ~1.6."""
    h0 = _FNV_OFFSET
    h1 = _FNV_OFFSET ^ np.uint64(1)
    h2 = _FNV_OFFSET ^ np.uint64(2)
    h3 = _FNV_OFFSET ^ np.uint64(3)
    n = words.shape[0]
    m = n - n % 4
    for i in range(0, m, 4):
        h0 = (h0 ^ words[i]) * _FNV_PRIME
        h1 = (h1 ^ words[i + 1]) * _FNV_PRIME
        h2 = (h2 ^ words[i + 2]) * _FNV_PRIME
        h3 = (h3 ^ words[i + 3]) * _FNV_PRIME
    for i in range(m, n):
        h0 = (h0 ^ words[i]) * _FNV_PRIME
    h = _FNV_OFFSET
    for lane in (h0, h1, h2, h3, np.uint64(n)):
        h = (h ^ lane) * _FNV_PRIME
    return h


def log_hash64(rows: np.ndarray) -> str:
    """FNV-1a over the log's 64-bit words: 16 hex digits, ~20x cheaper than ``digest``.

    Why a second digest: a sweep flies thousands of flights, and hashing each 5 s log
    (20 MB) with sha256 costs a quarter of the flight. This is an identity for
    reproducibility (same outputs, same hash), not a defence against tampering; every
    summary carries both, so a sweep's row can be checked against ``hil-sim --json``.
    """
    words = np.ascontiguousarray(rows).reshape(-1).view(np.uint64)
    return f"{int(_fnv1a64(words)):016x}"


def save(path: str | Path, rows: np.ndarray) -> Path:
    """Write the structured log atomically, in the flight recorder's checksummed format
    (:func:`hil.core.recorder.write_array`), so ``hil-log`` verifies it like a daemon's."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return recorder.write_array(p, as_records(rows))


def load(path: str | Path) -> np.ndarray:
    """Read a saved log (structured array), its checksum checked first."""
    return recorder.load(path)

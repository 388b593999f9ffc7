"""Fly one run of a sweep and turn its summary into a result row; never raises.

Runs in a worker process (or a Dask worker): the flights it has planned and the
numba cache are kept per process, so a worker pays for them once, not per run.
"""

from __future__ import annotations

import functools
import math
import os
import time
import traceback
from typing import Any

from hil.core.config import RigConfig
from hil.tools.sweep.spec import Run


@functools.lru_cache(maxsize=64)
def _flight(name: str):
    from hil.runtime.flight import load_flight

    return load_flight(name)


def warm(cfg: RigConfig, flight: str) -> float:
    """Compile (or load from the cache) the lockstep loop in this process; seconds."""
    import numpy as np

    from hil.rig.lockstep import warm_up
    from hil.runtime.flightlog import LOG_N, log_hash64

    t0 = time.perf_counter()
    warm_up(cfg, _flight(flight))
    log_hash64(np.zeros((1, LOG_N)))  # the row's digest, compiled before the first run
    return time.perf_counter() - t0


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def run_one(run: Run) -> dict[str, Any]:
    """One lockstep flight; its result row (the error text if it raised)."""
    from hil.rig.lockstep import fly

    row: dict[str, Any] = {"run_id": run.run_id, "flight": run.flight,
                           "params": run.params, "pid": os.getpid()}
    t0 = time.perf_counter()
    try:
        s = fly(run.config, _flight(run.flight), None, duration_s=run.duration_s,
                sha256=False).summary
    except Exception as exc:  # recorded, and the sweep goes on
        row.update(error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=4), wall_s=time.perf_counter() - t0)
        return row
    cut = s.get("cutoff")
    row.update(
        error=None,
        seed=s.get("seed"), robot_seed=s.get("robot_seed"),  # as flown (seed_per_flight)
        rms_cm={ax: _num(s["rms_cm"].get(ax)) for ax in "xyz"},
        max_err_cm=_num(s.get("max_err_cm")),
        cutoff=None if cut is None else {"cause": cut.get("cause"), "t_s": cut.get("t_s")},
        estimates=s.get("estimates"), truth=s.get("truth"),
        # the log's FNV-1a hash (hil.runtime.flightlog.log_hash64): hil-sim --json
        # reports the same flight's as log_hash64
        sim_s=s.get("sim_s"), rtf=_num(s.get("rtf")), digest=s.get("log_hash64"),
        wall_s=time.perf_counter() - t0,
    )
    return row

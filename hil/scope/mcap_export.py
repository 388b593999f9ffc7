"""A flight log as MCAP: the live scope's topics, schemas and 3-D scene, written by
Foxglove's SDK, so a flight opens in Foxglove or PlotJuggler as it was seen live.

The checksummed flight log stays the source of truth; this is an export of it, written
whole or not at all (``atomic_output``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.core.config import RigConfig
from hil.core.files import atomic_output
from hil.runtime import flightlog as FL


class NotAFlightLog(ValueError):
    """A log without the flight log's fields (e.g. a daemon's recorder layout)."""


def rows_of(arr: np.ndarray) -> np.ndarray:
    """float64[n, LOG_N] rows of a structured flight log (``hil-sim/hil-run --log``)."""
    if arr.dtype != FL.LOG_DTYPE:
        names = set(arr.dtype.names or ())
        missing = [n for n in FL.LOG_DTYPE.names if n not in names]
        raise NotAFlightLog("not a flight log of hil-sim or hil-run --log (its fields lack "
                            f"{', '.join(missing[:4]) or 'the flight layout'})")
    return np.ascontiguousarray(arr).view(np.float64).reshape(len(arr), FL.LOG_N)


def export_mcap(rows: np.ndarray, cfg: RigConfig, waypoints: np.ndarray, out: str | Path,
                rate_hz: float | None = None) -> dict[str, Any]:
    """Write ``rows`` to ``out`` at ``rate_hz`` per topic (None: ``scope.rate_hz``; the
    tick rate: every row); the messages written per topic."""
    import foxglove

    from hil.scope.publisher import ScopePublisher

    ctx = foxglove.Context()
    with atomic_output(out) as fh:
        writer = foxglove.open_mcap(fh, context=ctx)
        try:
            pub = ScopePublisher(cfg, waypoints, ctx, t0_ns=0, rate_hz=rate_hz)
            pub.publish(rows, len(rows))
        finally:
            writer.close()
    return pub.counts()

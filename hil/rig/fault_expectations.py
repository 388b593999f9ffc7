"""The fault matrix's expectations: which condition is meant to catch each fault, the
cut-off cause expected, and the ticks from onset to cut-off expected under the
configuration (``expected_ticks``). ``detect_ticks``/``attribute`` turn a flight's
cut-off tick into the JSON ``cutoff.detect_ticks``.

A rig-level table: an expectation spans both sides (the runtime's supervisor catches
most faults; the world's amplifier watchdog catches a dead runtime).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core.config import RigConfig
from hil.core.faultspec import F_STALL, FS_DUR, injected


@dataclass(frozen=True)
class Detection:
    """One row of the fault matrix: how a fault is meant to be caught."""

    fault: str
    condition: str
    cause: str | None  # expected runtime cut-off cause (None: no cut-off expected)
    alt_causes: tuple[str, ...] = ()


DETECTION: tuple[Detection, ...] = (
    Detection("stale-pose", "no accepted frame for stale_pose_s: k - last_pose > stale_ticks",
              "stale-pose"),
    Detection("flood", "rejected by source (REJ_SOURCE counted); good frames keep the pose "
              "fresh", None),
    Detection("malformed", "each class rejected by the parser (REJ_* counted); good frames "
              "keep the pose fresh", None),
    Detection("teleport", "estimate leaves the tracking volume (volume_min_m..max_m)",
              "geofence", ("rate", "tilt")),
    Detection("nan", "non-finite frames rejected (REJ_NON_FINITE), so the pose goes stale",
              "stale-pose", ("non-finite",)),
    Detection("flyaway", "estimate leaves the tracking volume (or the robot tips over, or "
              "falls behind its reference, fighting the push first)", "geofence",
              ("tilt", "rate", "tracking-error")),
    Detection("tilt", "any body rate > rate_max_rad_s, or z-axis tilt > tilt_max_deg", "rate",
              ("tilt", "tracking-error")),
    Detection("stall", "executive overload policy CUTOFF when the loop resumes; a stall "
              ">= the amplifier's watchdog_timeout_s trips the amplifier first, whose "
              "fault line the resumed tick reads as driver-error (amp-tripped)",
              "overload", ("driver-error",)),
    Detection("sigterm", "handler sets the kill word; next tick's supervise_inputs", "kill"),
    Detection("sigint", "handler sets the kill word; next tick's supervise_inputs", "kill"),
    Detection("sigkill", "no runtime: the amplifier watchdog (no DAC update for "
              "watchdog_timeout_s) zeroes the outputs", None),
    Detection("driver-error", "ring[H_DRIVER_ERROR] != 0 at the tick's supervise_inputs",
              "driver-error"),
)
DETECTION_BY_FAULT = {d.fault: d for d in DETECTION}


def expected_ticks(fault: str, cfg: RigConfig, sched: np.ndarray | None = None
                   ) -> tuple[int, int] | None:
    """Expected (lo, hi) ticks from onset to cut-off under ``cfg``; None if not fixed.

    Closed forms for the faults whose detection is pure timing; flyaway/tilt/teleport
    depend on the flight's dynamics and the estimator's filter (measured, not predicted).
    """
    dt = cfg["sim"]["dt_s"]
    stale = round(cfg["safety"]["stale_pose_s"] / dt)
    v = cfg["vicon"]
    lat = math.ceil(v["latency_s"] / dt - 1e-9)
    jit = math.ceil(v["jitter_s"] / dt - 1e-9)
    per = math.ceil(1.0 / (v["rate_hz"] * dt) - 1e-9)
    if fault in ("stale-pose", "nan"):
        # last good frame captured in (onset - per, onset - 1], accepted lat (+jitter) later
        return (stale + 1 + max(0, lat - per), stale + lat + jit + 1)
    if fault in ("sigterm", "sigint", "driver-error"):
        return (0, 1)
    if fault == "stall":
        s = int(sched[FS_DUR + F_STALL]) if sched is not None else max(
            1, round(cfg["faults"]["stall_s"] / dt))
        return (s, s + 1)
    if fault == "sigkill":
        wd = math.ceil(cfg["amplifier"]["watchdog_timeout_s"] / dt - 1e-9)
        return (wd, wd + 1)
    return None


def detect_ticks(onset_tick: int | None, cut_tick: int | None) -> int | None:
    """Ticks from fault onset to cut-off (None if either is missing or the cut-off came first)."""
    if onset_tick is None or cut_tick is None or onset_tick < 0 or cut_tick < onset_tick:
        return None
    return int(cut_tick - onset_tick)


def attribute(sched: np.ndarray, cause: str | None, cut_tick: int | None
              ) -> dict[str, Any] | None:
    """Which injected fault a cut-off belongs to, and its ``detect_ticks``.

    Prefers the latest fault (onset <= cut) whose expected causes include ``cause``;
    otherwise the latest fault that began before the cut-off. None if nothing applies.
    """
    if cut_tick is None:
        return None
    cands = [(name, on) for name, on in injected(sched) if on <= cut_tick]
    if not cands:
        return None
    match = [c for c in cands if cause is not None and (
        DETECTION_BY_FAULT[c[0]].cause == cause or cause in DETECTION_BY_FAULT[c[0]].alt_causes)]
    name, on = (match or cands)[-1]
    return {"fault": name, "onset_tick": on, "detect_ticks": detect_ticks(on, cut_tick),
            "expected_cause": DETECTION_BY_FAULT[name].cause,
            "as_expected": DETECTION_BY_FAULT[name].cause == cause
            or cause in DETECTION_BY_FAULT[name].alt_causes}

"""The world's own verdict that the outputs went safe after a cut-off (or the runtime's
death): it watches what physically leaves the actuator stage, never the runtime's codes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from hil.core.config import RigConfig
from hil.core.fields import Layout

SAFE_MONITOR = Layout("MON_", (
    ("ref", 1, "reference tick (cut-off tick, or sigkill onset); -1 = none yet"),
    ("safe_tick", 1, "first tick >= ref with every output below threshold (-1 = never)"),
    ("max_after_safe", 1, "largest |output| seen after MON_SAFE_TICK (re-drive detector)"),
    ("max_after_ref", 1, "largest |output| seen from ref on"),
    ("ticks", 1, "ticks observed from ref on"),
), size=8)
MON_REF = SAFE_MONITOR.REF
MON_SAFE_TICK = SAFE_MONITOR.SAFE_TICK
MON_MAX_AFTER_SAFE = SAFE_MONITOR.MAX_AFTER_SAFE
MON_MAX_AFTER_REF = SAFE_MONITOR.MAX_AFTER_REF
MON_TICKS = SAFE_MONITOR.TICKS
MON_N = SAFE_MONITOR.size


def safe_monitor_new() -> np.ndarray:
    """World-side outputs-safe monitor state (float64[MON_N])."""
    m = np.zeros(MON_N)
    m[MON_REF] = -1.0
    m[MON_SAFE_TICK] = -1.0
    return m


@njit(cache=True)
def safe_monitor_update(mon: np.ndarray, k: int, ref_tick: int, outputs: np.ndarray,
                        threshold: float) -> None:
    """Watch what physically leaves the actuator stage, from ``ref_tick`` on.

    ``outputs`` is the world's own measurement: the amplifier's output volts (volts
    mode) or the wrench delivered to the plant (wrench mode) - never the runtime's
    codes - so a safe verdict cannot come from the runtime's belief.
    """
    if ref_tick < 0 or k < ref_tick:
        return
    if mon[MON_REF] < 0:
        mon[MON_REF] = ref_tick
    peak = 0.0
    for i in range(outputs.shape[0]):
        v = abs(outputs[i])
        if not v <= peak:  # NaN counts as driven
            peak = v if np.isfinite(v) else np.inf
    mon[MON_TICKS] += 1
    if peak > mon[MON_MAX_AFTER_REF]:
        mon[MON_MAX_AFTER_REF] = peak
    if mon[MON_SAFE_TICK] < 0:
        if peak <= threshold:
            mon[MON_SAFE_TICK] = k
    elif peak > mon[MON_MAX_AFTER_SAFE]:
        mon[MON_MAX_AFTER_SAFE] = peak


def outputs_safe(mon: np.ndarray, within_ticks: int, threshold: float) -> dict[str, Any]:
    """Verdict for the JSON: safe within ``within_ticks`` of ref and stayed safe after."""
    ref, safe_t = int(mon[MON_REF]), int(mon[MON_SAFE_TICK])
    ok = (ref >= 0 and safe_t >= 0 and safe_t - ref <= within_ticks
          and mon[MON_MAX_AFTER_SAFE] <= threshold)
    return {"outputs_safe": bool(ok),
            "safe_after_ticks": safe_t - ref if ref >= 0 and safe_t >= 0 else None,
            "max_after_safe": float(mon[MON_MAX_AFTER_SAFE]),
            "observed_ticks": int(mon[MON_TICKS])}


def safe_within_ticks(cfg: RigConfig, amp_tripped: bool = False, runtime_dead: bool = False) -> int:
    """How many ticks the outputs may take to go safe after the reference tick.

    A cut-off: the drive ramps them down within ``safety.outputs_safe_s``. If the
    amplifier had tripped (its fault line raised the cut-off) its own watchdog ramp does
    it instead; if the runtime died, the watchdog must first notice (its timeout) and
    then ramp."""
    dt = float(cfg["sim"]["dt_s"])
    amp = cfg["amplifier"]
    ramp = cfg["drive"]["bias_V"] / amp["watchdog_ramp_V_per_s"]
    within = int(round(cfg["safety"]["outputs_safe_s"] / dt))
    if runtime_dead:
        return int(round((amp["watchdog_timeout_s"] + ramp) / dt)) + 2
    if amp_tripped:
        return max(within, int(round(ramp / dt)) + 2)
    return within


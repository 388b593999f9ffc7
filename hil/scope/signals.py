"""The scope's channels: which flight-log columns each topic carries, its JSON schema,
and the min/max decimation that keeps a 10 kHz signal's peaks at a scope's rate.

Why one table: the live server and the MCAP export publish the same topics with the
same schemas from the same rows, so a flight opens in Foxglove or PlotJuggler as it
was seen live. A message covers a window of ticks: ``last`` is the row at ``tick``
(the window's last), ``min``/``max`` the envelope over the window, so a one-tick spike
survives a 50 Hz stream (a scope that hides a spike is worse than none).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np

from hil.runtime import flightlog as FL

XYZ = ("x", "y", "z")


class Signal(NamedTuple):
    """One topic: its log columns (``cols`` into a flight-log row), their element names,
    and what they are (unit), which the schema's description carries."""

    topic: str
    cols: tuple[int, ...]
    names: tuple[str, ...]
    what: str


def _vec(topic: str, start: int, what: str, names: tuple[str, ...] = XYZ) -> Signal:
    return Signal(topic, tuple(range(start, start + len(names))), names, what)


# the position error is true minus reference: what the RMS of Table I is computed from
ERROR_TOPIC = "/error"
SIGNALS: tuple[Signal, ...] = (
    _vec("/pose/true", FL.L_POS, "true position (the simulated robot's), m"),
    _vec("/pose/estimated", FL.L_POS_EST, "estimated position (the loop's filter), m"),
    _vec("/reference", FL.L_REF, "reference position r_d, m"),
    Signal(ERROR_TOPIC, (), XYZ, "position error, true minus reference, m"),
    _vec("/velocity/estimated", FL.L_VEL_EST, "estimated velocity, m/s"),
    _vec("/rates/estimated", FL.L_OMEGA_EST, "estimated body rates, rad/s"),
    _vec("/attitude/z_axis", FL.L_ZAXIS, "true body z-axis (thrust direction), world frame"),
    _vec("/command/wrench", FL.L_WRENCH, "commanded thrust (m/s^2) and torques (N m)",
         ("thrust", "tau_x", "tau_y", "tau_z")),
    _vec("/estimates/thrust_and_tilt", FL.L_A_HAT, "adaptive estimates T_o (m/s^2), "
         "eps_x, eps_y (rad)", ("thrust_offset", "eps_x", "eps_y")),
    _vec("/estimates/torque_offset", FL.L_TAU_HAT, "adaptive torque-offset estimates, N m"),
    Signal("/sliding", (FL.L_S_GAMMA, FL.L_S_TAU, FL.L_S_TAU + 1, FL.L_S_TAU + 2),
           ("s_gamma", "s_tau_x", "s_tau_y", "s_tau_z"), "sliding variables"),
    Signal("/thrust/measured", (FL.L_GAMMA,), ("gamma",),
           "measured normalized thrust, m/s^2"),
    Signal("/saturation", (FL.L_SAT,), ("flags",), "saturation flags (1 thrust, 2 torque)"),
    Signal("/adaptation", (FL.L_ADAPTING,), ("adapting",), "1 when the estimates moved"),
    Signal("/mocap", (FL.L_POSE_NEW, FL.L_FRAME), ("pose_new", "frame"),
           "a new mocap pose reached the estimator; the latest frame number"),
    Signal("/safety/cutoff", (FL.L_CUTOFF,), ("cause",),
           "safety cut-off cause code (0 none; hil.runtime.safety.CAUSE_NAMES)"),
)
TOPICS: tuple[str, ...] = tuple(s.topic for s in SIGNALS)
BY_TOPIC: dict[str, Signal] = {s.topic: s for s in SIGNALS}


def schema(sig: Signal) -> dict[str, Any]:
    """The JSON schema of a topic's messages (Foxglove shows it; the tests decode by it)."""
    values = {"type": "object", "additionalProperties": False, "required": list(sig.names),
              "properties": {n: {"type": ["number", "null"]} for n in sig.names}}
    return {
        "title": sig.topic.strip("/").replace("/", "."),
        "description": f"{sig.what}; last = the row at tick, min/max over the window",
        "type": "object", "additionalProperties": False,
        "required": ["tick", "t", "n", "last", "min", "max"],
        "properties": {
            "tick": {"type": "integer", "description": "the loop tick of last"},
            "t": {"type": "number", "description": "flight time of last, s"},
            "n": {"type": "integer", "description": "ticks in the window"},
            "last": values, "min": values, "max": values,
        },
    }


def values_of(sig: Signal, rows: np.ndarray) -> np.ndarray:
    """(len(rows), len(sig.names)) of a topic's values from flight-log rows."""
    if sig.topic == ERROR_TOPIC:
        return rows[:, FL.L_POS:FL.L_POS + 3] - rows[:, FL.L_REF:FL.L_REF + 3]
    return rows[:, list(sig.cols)]


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None  # JSON has no NaN: a gap is null


def windows(sig: Signal, log: np.ndarray, k0: int, k1: int, every: int, base: int = 0
            ) -> Iterator[dict[str, Any]]:
    """Messages for the whole windows of ``every`` ticks inside ticks ``[k0, k1)``, windows
    aligned to multiples of ``every`` from tick 0; ``k0`` must be such a multiple.
    ``log[i]`` is tick ``base + i`` (a stream's buffer holds its newest rows only)."""
    if every < 1 or k0 % every or k0 < base:
        raise ValueError(f"window of {every} ticks does not start at tick {k0}")
    m = (k1 - k0) // every
    if m <= 0:
        return
    rows = log[k0 - base:k0 - base + m * every]
    v = values_of(sig, rows).reshape(m, every, len(sig.names))
    if every > 1:
        with warnings.catch_warnings():  # a window of only gaps is null, not a warning
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, hi = np.nanmin(v, axis=1), np.nanmax(v, axis=1)
    else:
        lo = hi = v[:, 0]
    t = rows[every - 1::every, FL.L_T]
    for j in range(m):
        yield {"tick": k0 + (j + 1) * every - 1, "t": float(t[j]), "n": every,
               "last": {n: _num(x) for n, x in zip(sig.names, v[j, -1], strict=True)},
               "min": {n: _num(x) for n, x in zip(sig.names, lo[j], strict=True)},
               "max": {n: _num(x) for n, x in zip(sig.names, hi[j], strict=True)}}


def every_ticks(rate_hz: float, dt: float) -> int:
    """Ticks per message at ``rate_hz`` (1 at or above the loop's rate)."""
    return max(1, round(1.0 / (rate_hz * dt)))

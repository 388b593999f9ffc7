"""Adaptive estimates that persist per robot between flights.

The paper tuned its estimates over several flights; so do we. A JSON file maps
robot names to their last estimates. Writes are atomic (temp file + rename) so a
crash never leaves a half-written file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

_KEYS = {"thrust_offset_m_s2": 1, "eps_x_rad": 1, "eps_y_rad": 1, "torque_offset_N_m": 3}


def default_path() -> Path:
    """Per-user store: $HIL_STATE_DIR or ~/.local/state/robobee-hil/estimates.json."""
    base = os.environ.get("HIL_STATE_DIR")
    root = Path(base) if base else Path.home() / ".local" / "state" / "robobee-hil"
    return root / "estimates.json"


def _check(robot: str, est: dict) -> dict:
    for key, n in _KEYS.items():
        v = est.get(key)
        vals = v if isinstance(v, list) else [v]
        if len(vals) != n or not all(isinstance(x, (int, float)) and math.isfinite(x)
                                     for x in vals):
            raise ValueError(f"estimates for robot '{robot}': bad or missing '{key}'")
    return {k: est[k] for k in _KEYS}


def load(path: str | Path, robot: str) -> dict | None:
    """The stored estimates of ``robot``, or None if the file or the robot is absent."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"estimates file {p}: not valid JSON ({exc})") from None
    if robot not in data:
        return None
    return _check(robot, data[robot])


def save(path: str | Path, robot: str, estimates: dict) -> Path:
    """Store ``estimates`` for ``robot``, keeping the other robots' entries."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    data = {}
    if p.is_file():
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError:
            data = {}
    data[robot] = _check(robot, estimates)
    tmp = p.with_name(p.name + ".part")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(p)
    return p

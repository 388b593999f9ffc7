"""Adaptive estimates that persist per robot between flights.

The paper tuned its estimates over several flights; so do we. A JSON file maps
robot names to their last estimates. Writes are atomic (temp file + rename) so a
crash never leaves a half-written file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from hil.core.config import ConfigError, FileKeyError, check_key

# estimate -> (values, the config key whose rule bounds it: the same physical quantity)
_KEYS = {"thrust_offset_m_s2": (1, "robot.unknowns.thrust_offset_m_s2"),
         "eps_x_rad": (1, "robot.unknowns.eps_x_rad"),
         "eps_y_rad": (1, "robot.unknowns.eps_y_rad"),
         "torque_offset_N_m": (3, "robot.unknowns.torque_offset_N_m")}
MAX_BYTES = 1 << 20  # a few hundred bytes per robot
MAX_NAME = 64  # robot.name's own bound


class EstimatesFileError(FileKeyError):
    """A bad estimates file: one line naming the file and the key."""

    def __init__(self, path: str | Path, key: str, message: str) -> None:
        super().__init__("estimates file", path, key, message)


def default_path() -> Path:
    """Per-user store: $HIL_STATE_DIR or ~/.local/state/robobee-hil/estimates.json."""
    base = os.environ.get("HIL_STATE_DIR")
    root = Path(base) if base else Path.home() / ".local" / "state" / "robobee-hil"
    return root / "estimates.json"


def _check(robot: str, est: Any, path: str | Path = "(unsaved)") -> dict:
    """One robot's entry: a table of the four estimates, each of its length and within
    the range of the config key that holds the same quantity."""
    if not isinstance(est, dict):
        raise EstimatesFileError(path, robot, f"expected a table of estimates, got {est!r:.80}")
    for key in est:
        if key not in _KEYS:
            raise EstimatesFileError(path, f"{robot}.{key}", "unknown key (known: "
                                     f"{', '.join(_KEYS)})")
    out = {}
    for key, (n, rule_key) in _KEYS.items():
        if key not in est:
            raise EstimatesFileError(path, f"{robot}.{key}", "missing")
        v = est[key]
        if n > 1 and not (isinstance(v, list) and len(v) == n):
            raise EstimatesFileError(path, f"{robot}.{key}", f"expected a list of {n} numbers, "
                                     f"got {v!r:.80}")
        try:
            check_key(rule_key, v, name=f"{robot}.{key}")
        except ConfigError as exc:
            raise EstimatesFileError(path, exc.key, exc.detail) from None
        out[key] = [float(x) for x in v] if n > 1 else float(v)
    return out


def _read(p: Path) -> dict[str, Any]:
    """The whole store, every entry checked: a bad file is refused whole, before a flight."""
    try:
        size = p.stat().st_size
        if size > MAX_BYTES:
            raise EstimatesFileError(p, "", f"{size} bytes is not an estimates file "
                                     f"(at most {MAX_BYTES})")
        data = json.loads(p.read_bytes())  # NaN/Infinity parse, then fail the range check
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EstimatesFileError(p, "", f"not valid JSON ({exc})") from None
    except RecursionError:
        raise EstimatesFileError(p, "", "not valid JSON (nested too deeply)") from None
    except OSError as exc:
        raise EstimatesFileError(p, "", f"cannot be read ({exc.strerror or exc})"
                                 ) from None
    if not isinstance(data, dict):
        raise EstimatesFileError(p, "", "expected a JSON object of robot names")
    for robot, est in data.items():
        if not 1 <= len(robot) <= MAX_NAME:
            raise EstimatesFileError(p, robot[:MAX_NAME], f"a robot name is 1..{MAX_NAME} "
                                     "characters")
        _check(robot, est, p)
    return data


def load(path: str | Path, robot: str) -> dict | None:
    """The stored estimates of ``robot``, or None if the file or the robot is absent.
    Every entry of the file is checked (:class:`EstimatesFileError`, one line)."""
    p = Path(path)
    if p.exists() and not p.is_file():
        raise EstimatesFileError(p, "", "is not a regular file")
    if not p.is_file():
        return None
    data = _read(p)
    if robot not in data:
        return None
    return _check(robot, data[robot], p)


def save(path: str | Path, robot: str, estimates: dict) -> Path:
    """Store ``estimates`` for ``robot``, keeping the other robots' entries."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    data = {}
    if p.is_file():
        try:
            data = _read(p)
        except EstimatesFileError:
            data = {}  # unreadable: load() refused it before the flight; start it afresh
    data[robot] = _check(robot, estimates)
    tmp = p.with_name(p.name + ".part")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(p)
    return p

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

from hil.core.config import ConfigError, FileKeyError
from hil.core.files import FileRefused, read_bytes, write_atomic
from hil.runtime.control.layout import check_estimates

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
    """One robot's entry (:func:`hil.runtime.control.layout.check_estimates`), its
    error naming the file and ``robot.key``."""
    try:
        return check_estimates(est)
    except ConfigError as exc:
        key = robot if exc.key == "estimates" else f"{robot}.{exc.key}"
        raise EstimatesFileError(path, key, exc.detail) from None


def _read(p: Path) -> dict[str, Any]:
    """The whole store, every entry checked: a bad file is refused whole, before a flight."""
    try:
        # bounded, regular files only; NaN/Infinity parse, then fail the range check
        data = json.loads(read_bytes(p, "estimates", MAX_BYTES))
    except FileRefused as exc:
        raise EstimatesFileError(p, "", exc.reason) from None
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
    if not p.exists():
        return None
    data = _read(p)  # a directory, FIFO or device refused by name, unread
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
    write_atomic(p, json.dumps(data, indent=2, sort_keys=True) + "\n")
    return p

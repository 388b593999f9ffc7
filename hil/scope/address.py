"""``--scope [ADDR:PORT]`` checked before a flight starts, without importing the SDK:
the address by the config's own rules, the SDK present, the linger a sane time."""

from __future__ import annotations

import argparse
import importlib.util
import math
from typing import Any

from hil.core.config import ConfigError, RigConfig

MAX_LINGER_S = 3600.0
EXTRA_HINT = "the scope needs Foxglove's SDK: pip install -e '.[scope]'"


def add_scope_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--scope [ADDR:PORT]`` and ``--scope-linger S``, the same for every tool."""
    p.add_argument("--scope", nargs="?", const="", default=None, metavar="ADDR:PORT",
                   help=f"{what} on the Foxglove WebSocket protocol (needs the 'scope' "
                   "extra); default [scope] bind and port, 127.0.0.1:8765 (docs/scope.md)")
    p.add_argument("--scope-linger", type=float, default=0.0, metavar="S",
                   help="with --scope: keep serving S seconds after the flight (default 0)")


def is_mcap(path: str | None) -> bool:
    """``--log FILE.mcap``: the flight as the scope's topics (an export), not its own
    format; refused early without the SDK."""
    if path is None or not str(path).lower().endswith(".mcap"):
        return False
    if importlib.util.find_spec("foxglove") is None:
        raise ValueError(f"--log {str(path)[:60]}: {EXTRA_HINT}")
    return True


class ScopeUnavailable(RuntimeError):
    """The scope's server could not start (the port is taken, the address is not ours)."""


def scope_address(text: str | None, cfg: RigConfig, linger_s: float = 0.0) -> tuple[str, int]:
    """(host, port) of ``--scope`` (ADDR, :PORT or ADDR:PORT; empty: ``[scope]``'s bind
    and port), checked by the rules of ``scope.bind`` and ``scope.port``; a ValueError
    in one line when the address, the linger or the SDK is not right."""
    if not (math.isfinite(linger_s) and 0.0 <= linger_s <= MAX_LINGER_S):
        raise ValueError(f"--scope-linger must be in [0, {MAX_LINGER_S:g}] s, got {linger_s}")
    host, port = str(cfg["scope"]["bind"]), int(cfg["scope"]["port"])
    text = (text or "").strip()
    if text:
        h, sep, p = text.rpartition(":")
        if not sep:
            h, p = text, ""
        values: dict[str, Any] = {}
        if h:
            values["scope.bind"] = h
        if p:
            if not p.isdigit():
                raise ConfigError("scope.port", f"--scope's port must be a number, got "
                                  f"{p!r:.20}")
            values["scope.port"] = int(p)
        checked = cfg.replace(values)["scope"]
        host, port = str(checked["bind"]), int(checked["port"])
    if importlib.util.find_spec("foxglove") is None:
        raise ValueError(EXTRA_HINT)
    return host, port

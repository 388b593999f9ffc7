"""Shipped TOML defaults: robot, controller gains, safety limits, network, flights.

Kept as a package so an installed copy finds its defaults via ``configs.path()``.
"""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent


def path(*parts: str) -> Path:
    """Absolute path of a shipped config file."""
    return CONFIG_DIR.joinpath(*parts)

"""The configurations several test modules use, each defined once.

All are the shipped ``configs/default.toml`` (through ``hil.core.config.load_config``)
plus a few ``key=value`` overrides: checked, read-only RigConfigs (a variant is
``cfg.replace({...})``, or ``with_table`` below).
"""

from __future__ import annotations

from typing import Any

from hil.core.config import RigConfig, load_config

# (sim.seed, sim.robot_seed) of the five cold-start hovers of Table I, row 1
TABLE1_ROW1_SEEDS = [(1, 0), (2, 1), (3, 2), (4, 5), (5, 9)]

WINGBEAT = 'drive.update="wingbeat"'


def seeded_config(seed: int, robot_seed: int | None = None, *extra: str) -> RigConfig:
    """The shipped config with ``sim.seed`` (the noise) and, when given,
    ``sim.robot_seed`` (the robot's unknowns), then ``extra`` overrides."""
    robot = [] if robot_seed is None else [f"sim.robot_seed={robot_seed}"]
    return load_config(overrides=[f"sim.seed={seed}", *robot, *extra])


def wingbeat_config(*extra: str) -> RigConfig:
    """The shipped config with the drive latching its commands at wingbeat boundaries
    (``drive.update = "wingbeat"``; the shipped value is ``"smooth"``): the drive,
    amplifier and CAN board tests that count whole wingbeat periods."""
    return load_config(overrides=[WINGBEAT, *extra])


def cascaded_config() -> RigConfig:
    """The shipped config, its [controller.cascaded] gains (the Table I baseline)."""
    return load_config()


def with_table(cfg: RigConfig, table: str, **values: Any) -> RigConfig:
    """``cfg`` with keys of one table set (checked by their rules, as a ``--set`` is)."""
    return cfg.replace({f"{table}.{k}": v for k, v in values.items()})


def missing(cfg: RigConfig, dotted: str) -> RigConfig:
    """``cfg`` without the key (or table) ``dotted``, built past ``validate`` on purpose:
    no config the tools make can lack a key (the edge refuses it, naming it); this asks
    what a reader would say of one, so a key it stopped reading is seen."""
    data = cfg.plain()
    *path, leaf = dotted.split(".")
    cur = data
    for part in path:
        cur = cur[part]
    del cur[leaf]
    return RigConfig._of(data)

"""Fuzz of the config loader (issue #16, deliver 5): a seeded stream of damaged rig files
(configs/default.toml with hostile values, cut, duplicated and garbled lines) and
hostile ``--set`` values. Each is refused with one ConfigError line, or loads as a
config that holds every key with its shipped type and passes the schema again; never
any other exception. Bounded by count and time (tests/support/fuzz.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.core import config as C
from tests.support import fuzz

FILES = 600  # seeded; ~3 s here
OVERRIDES = 1500
SECONDS = 30.0


def _kind(v: Any) -> type:
    return bool if isinstance(v, bool) else int if isinstance(v, int) else type(v)


def _assert_valid(cfg: Any, shipped: dict[str, Any], where: str = "") -> None:
    """Every shipped key present with its shipped type (a float key may hold an int the
    overlay widened), and the schema passes on the result."""
    for k, v in shipped.items():
        assert k in cfg, f"{where}{k} missing"
        if isinstance(v, dict):
            _assert_valid(cfg[k], v, f"{where}{k}.")
        elif isinstance(v, float):
            assert _kind(cfg[k]) is float, f"{where}{k}: {cfg[k]!r}"
        elif isinstance(v, list) and v:
            assert isinstance(cfg[k], list), f"{where}{k}"
        else:
            assert _kind(cfg[k]) is _kind(v), f"{where}{k}: {cfg[k]!r}"
    if not where:  # the whole config, as plain data, passes the schema again
        assert isinstance(cfg, C.RigConfig)
        C.validate(cfg.plain())


def test_fuzzed_rig_files_are_refused_in_one_line_or_load_valid(tmp_path: Path) -> None:
    shipped = C.load_toml(C.DEFAULT_CONFIG)
    text = C.DEFAULT_CONFIG.read_text()
    rng = np.random.default_rng(16_1)
    p = tmp_path / "rig.toml"
    refused = loaded = 0
    for i in fuzz.cases(FILES, SECONDS):
        p.write_text(fuzz.mutate_text(rng, text))
        try:
            cfg = C.load_config([p])
        except C.ConfigError as e:
            assert str(e) and "\n" not in str(e), (i, str(e))
            refused += 1
            continue
        _assert_valid(cfg, shipped)
        loaded += 1
    assert refused > 50 and loaded > 10, (refused, loaded)  # both sides exercised


def test_fuzzed_overrides_are_refused_in_one_line_or_load_valid() -> None:
    shipped = C.load_toml(C.DEFAULT_CONFIG)
    keys = sorted(C.rules())
    rng = np.random.default_rng(16_2)
    refused = loaded = 0
    for _ in fuzz.cases(OVERRIDES, SECONDS):
        key = keys[int(rng.integers(len(keys)))]
        tok = fuzz.HOSTILE_TOKENS[int(rng.integers(len(fuzz.HOSTILE_TOKENS)))]
        try:
            cfg = C.load_config(overrides=[f"{key}={tok}"])
        except C.ConfigError as e:
            assert str(e) and "\n" not in str(e), (key, tok, str(e))
            refused += 1
            continue
        _assert_valid(cfg, shipped)
        loaded += 1
    assert refused > 100 and loaded > 10, (refused, loaded)

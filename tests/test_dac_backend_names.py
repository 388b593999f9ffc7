"""Backends declare what they can do; nothing past the registry branches on their names."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from drivers.dac import registry
from drivers.dac.base import BackendConfigError, DacDriver
from hil.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("hil", "drivers", "firmware_sim", "benchmarks")
ALLOWED = {Path("drivers/dac/registry.py")}
NAMES = set(registry.BUILTIN_BACKENDS)


def _names_in(node: ast.AST) -> set[str]:
    """Backend names a comparison operand spells out (a literal, or a tuple/list/set of them)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return {node.value} & NAMES
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return set().union(*(_names_in(e) for e in node.elts)) if node.elts else set()
    return set()


def _is_world_mode(node: ast.AST) -> bool:
    # ``--world loopback|none`` is the world's mode, a vocabulary of its own
    return (isinstance(node, ast.Name) and node.id == "world") or (
        isinstance(node, ast.Attribute) and node.attr == "world")


def name_branches(source: str) -> list[tuple[int, str]]:
    """(line, backend name) of every comparison against a backend's name in ``source``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            if any(_is_world_mode(o) for o in operands):
                continue
            for o in operands:
                out.extend((node.lineno, n) for n in sorted(_names_in(o)))
        elif isinstance(node, ast.match_case):
            for p in ast.walk(node.pattern):
                if isinstance(p, ast.MatchValue):
                    out.extend((p.lineno, n) for n in sorted(_names_in(p.value)))
    return out


def test_the_check_sees_a_name_branch():
    assert name_branches('if cfg["dac"]["backend"] == "can": pass') == [(1, "can")]
    assert name_branches('x = {"shared": True} if backend == "loopback" else {}')
    assert name_branches('ok = drv.name in ("null", "loopback")')
    assert name_branches('match b:\n    case "can":\n        pass')
    assert not name_branches('if world == "loopback": pass')  # the world's mode
    assert not name_branches('if self.world not in ("loopback", "none"): pass')
    assert not name_branches('if kind == "cascaded": pass')


def test_no_module_outside_the_registry_compares_a_backend_name():
    offences = []
    for pkg in SOURCES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if rel in ALLOWED:
                continue
            offences += [f"{rel}:{line}: == {name!r}"
                         for line, name in name_branches(path.read_text())]
    assert not offences, "ask the backend's declared capabilities instead:\n" + "\n".join(
        offences)


def test_backends_declare_their_capabilities():
    can = registry.driver_class("can")
    assert can.needs_voltage_path and can.sim_board is not None
    board = registry.sim_board_class("can")
    assert board.__name__ == "CanBoard" and board.__module__ == "firmware_sim.can_board"
    for name in ("loopback", "null"):
        cls = registry.driver_class(name)
        assert not cls.needs_voltage_path and cls.sim_board is None
        assert registry.sim_board_class(name) is None
        assert cls.param_buf is None and cls.describe({"driver": {}}) is None
        assert cls.sim_link({}) == {}
    assert DacDriver().poll() == 0 and DacDriver().counters() == {}


def test_bad_combinations_are_refused_with_the_key_to_change():
    cfg = load_config(overrides=['dac.backend="can"', 'sim.actuators="wrench"'])
    with pytest.raises(BackendConfigError, match=r"config key 'dac.backend': \"can\" drives "
                       r"the voltage path; needs sim.actuators = \"volts\""):
        registry.driver_class("can").check_config(cfg)
    cfg = load_config(overrides=['dac.backend="can"', 'can.interface="udp_multicast"'])
    with pytest.raises(BackendConfigError, match="config key 'can.interface': udp_multicast "
                       "is not supported"):
        registry.driver_class("can").check_config(cfg)
    registry.driver_class("loopback").check_config(
        load_config(overrides=['sim.actuators="wrench"']))  # fine: the world reads samples


def test_can_sim_link_is_one_channel_per_flight():
    cfg = load_config(overrides=['dac.backend="can"'])
    cls = registry.driver_class("can")
    a, b = cls.sim_link(cfg)["channel"], cls.sim_link(cfg)["channel"]
    assert a != b and a.startswith(cfg["can"]["channel"])
    real = load_config(overrides=['dac.backend="can"', 'can.interface="socketcan"',
                                  'can.channel="can0"'])
    assert cls.sim_link(real) == {"channel": "can0"}


def test_can_summary_line():
    cls = registry.driver_class("can")
    link = {"driver": {"sent": 3, "error": []},
            "board": {"state": "disarmed", "rx_ok": 3, "rejects": {"range": 1},
                      "watchdog_trips": 0}}
    assert cls.describe(link) == ("CAN        3 setpoints sent, board disarmed: 3 ok, "
                                  "1 rejected, 0 watchdog trips; errors none")
    assert np.isscalar(cls.describe({"driver": {"sent": 0, "error": ["bus-off"]}}))

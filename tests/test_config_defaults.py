"""One source of defaults: configs/default.toml, read through typed ``from_config``.

Two halves. A scan of every module under hil/, drivers/ and firmware_sim/ (ast, no
import) fails on a second copy of a shipped default: a module-level ``DEFAULTS`` table,
a module-level constant, dict entry, dataclass field or parameter default spelling out
a value the TOML holds under the same name, or a ``.get(key, fallback)`` on a config
key. And each typed constructor fails on a missing key with an error naming it.
"""

from __future__ import annotations

import ast
import dataclasses
import operator
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from hil.core import config as C
from tests.support.configs import missing

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "firmware_sim")
SHIPPED = tomllib.loads((ROOT / "configs" / "default.toml").read_text())

# What stays, each with its reason: (module path, name) -> why it is not a copy.
KNOWN: dict[tuple[str, str], str] = {
    ("drivers/mocap/vicon_wire.py", "DEFAULT_PORT"):
        "Tracker's factory UDP port, a wire-format fact (hil-vicon's flags use it)",
    ("drivers/mocap/vicon_wire.py", "repeat_is_stale"):
        "new_state: a wire-format primitive, option off unless asked; the runtime and "
        "ViconUDPSource pass [vicon]'s",
    ("drivers/dac/waveform.py", "n_slots"): "a parameter ring's size, not [vicon] n_slots",
    ("drivers/dac/null.py", "n_slots"): "a DAC ring's size, not [vicon] n_slots",
    ("firmware_sim/vicon_emulator.py", "bind"):
        "RealTimeSender: the sender's source address, not the receiver's [vicon] bind",
    ("hil/core/pacing_bench.py", "margin_us"):
        "the pacing benchmark's fixed method (hil-bench reports it), not [executive]",
    ("hil/tools/sweep/spec.py", "SWEEP_DEFAULTS"):
        "a sweep spec's [sweep] table (name, flights, metrics, ...), not config keys",
}


def _leaves(table: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, str, Any]]:
    for k, v in table.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield k, f"{prefix}{k}", v


LEAVES: dict[str, list[tuple[str, Any]]] = {}
for _name, _dotted, _value in _leaves(SHIPPED):
    LEAVES.setdefault(_name, []).append((_dotted, _value))
TABLES = {k for k, v in SHIPPED.items() if isinstance(v, dict)}

_OPS: dict[type, Callable[[Any, Any], Any]] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
    ast.Div: operator.truediv, ast.Pow: operator.pow, ast.LShift: operator.lshift,
}
_NOT_CONST = object()


def _const(node: ast.AST | None) -> Any:
    """The value of a literal or a constant expression (``1 << 16``), else _NOT_CONST."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.Tuple, ast.List)):
        items = [_const(e) for e in node.elts]
        return _NOT_CONST if any(i is _NOT_CONST for i in items) else items
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _const(node.operand)
        return -v if isinstance(v, (int, float)) and not isinstance(v, bool) else _NOT_CONST
    if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
        a, b = _const(node.left), _const(node.right)
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b)):
            return _OPS[type(node.op)](a, b)
    return _NOT_CONST


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    return isinstance(a, str) and a == b


def _copies(name: str, node: ast.AST | None) -> list[str]:
    """The shipped keys whose leaf is ``name`` and whose value ``node`` spells out."""
    v = _const(node)
    if v is _NOT_CONST:
        return []
    return [dotted for dotted, tv in LEAVES.get(name, []) if _same(v, tv)]


def _modules() -> Iterator[Path]:
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def _findings(path: Path) -> Iterator[tuple[int, str, str]]:
    """(line, name, what) for each copy of a shipped default in one module."""
    tree = ast.parse(path.read_text(), str(path))
    for node in tree.body:  # module level: tables and constants
        targets: list[tuple[ast.AST, ast.AST | None]] = []
        if isinstance(node, ast.Assign):
            targets = [(t, node.value) for t in node.targets]
        elif isinstance(node, ast.AnnAssign):
            targets = [(node.target, node.value)]
        for target, value in targets:
            if not isinstance(target, ast.Name):
                continue
            if "DEFAULTS" in target.id.upper():
                yield node.lineno, target.id, "a module-level defaults table"
            if target.id.upper().startswith("DEFAULT_"):
                leaf = target.id[len("DEFAULT_"):]
                for key in {k for k in LEAVES if k.upper() == leaf.upper()}:
                    for dotted in _copies(key, value):
                        yield node.lineno, target.id, f"a constant copying {dotted}"
            if isinstance(value, ast.Dict):
                for k, v in zip(value.keys, value.values, strict=True):
                    if isinstance(k, ast.Constant) and isinstance(k.value, str):
                        for dotted in _copies(k.value, v):
                            yield node.lineno, target.id, f"a table entry copying {dotted}"
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults, strict=True))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults, strict=True)
                      if d is not None]
            for arg, default in pairs:
                for dotted in _copies(arg.arg, default):
                    yield node.lineno, arg.arg, f"{node.name}()'s default copying {dotted}"
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                    for dotted in _copies(item.target.id, item.value):
                        yield item.lineno, item.target.id, (
                            f"{node.name}.{item.target.id}'s default copying {dotted}")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "get" and len(node.args) == 2
              and isinstance(node.args[0], ast.Constant)
              and (node.args[0].value in LEAVES or node.args[0].value in TABLES)):
            key = node.args[0].value
            yield node.lineno, key, f".get({key!r}, fallback): a silent default"


def test_no_module_duplicates_a_shipped_default() -> None:
    found, used = [], set()
    for path in _modules():
        rel = path.relative_to(ROOT).as_posix()
        for line, name, what in _findings(path):
            if (rel, name) in KNOWN:
                used.add((rel, name))
                continue
            found.append(f"{rel}:{line}: {name}: {what}")
    assert not found, ("defaults live in configs/default.toml only (read them with "
                       "hil.core.config.section/require, or hil.core.config.shipped without a "
                       "config):\n" + "\n".join(found))
    assert used == set(KNOWN), f"stale KNOWN entries: {sorted(set(KNOWN) - used)}"


def test_the_scan_catches_what_it_is_for(tmp_path: Path) -> None:
    """The scanner itself: each kind of copy is found (so a pass means something)."""
    src = '''
DEFAULTS = {"stall_s": 0.015}
DEFAULT_URL = "udpout:127.0.0.1:14550"
TABLE = {"rate_hz": 500.0}
RING = 1 << 16
class Amp:
    rail_V: float = 300.0
def f(dt, poll_s=2e-4, *, ring_rows=1 << 16):
    return cfg.get("stale_pose_s", 0.05), cfg.get("can", {})
'''
    p = tmp_path / "m.py"
    p.write_text(src)
    names = sorted({name for _, name, _ in _findings(p)})
    assert names == ["DEFAULTS", "DEFAULT_URL", "TABLE", "can", "poll_s", "rail_V",
                     "ring_rows", "stale_pose_s"]


# --------------------------------------------------------------------------- from_config


def _constructors() -> list[tuple[str, Callable[[dict], Any], str, set[str]]]:
    """(label, constructor, table, keys of that table it must read)."""
    from drivers.dac.can import CanConfig
    from drivers.dac.comedi import ComediConfig
    from drivers.dac.drive_signal import DriveParams
    from drivers.dac.nidaq import NidaqConfig
    from firmware_sim.actuation import ActuationConfig
    from firmware_sim.amplifier import AmplifierParams
    from hil.core.faultspec import FaultDefaults
    from hil.runtime.flight import FlightLimits
    from hil.runtime.safety import SafetyConfig

    every = lambda table: set(SHIPPED[table])  # noqa: E731
    return [
        ("DriveParams", DriveParams.from_config, "drive", every("drive")),
        ("DriveParams", DriveParams.from_config, "dac", {"range_V", "resolution_bits"}),
        ("AmplifierParams", AmplifierParams.from_config, "amplifier", every("amplifier")),
        ("ActuationConfig", ActuationConfig.from_config, "actuation", every("actuation")),
        ("FaultDefaults", FaultDefaults.from_config, "faults", every("faults")),
        ("SafetyConfig", SafetyConfig.from_config, "safety", every("safety") - {
            "outputs_safe_V", "outputs_safe_s", "post_cutoff_s"}),  # the world's checks
        ("CanConfig", CanConfig.from_config, "can", every("can")),
        ("ComediConfig", ComediConfig.from_config, "comedi", every("comedi")),
        ("NidaqConfig", NidaqConfig.from_config, "nidaq", every("nidaq")),
        ("FlightLimits", FlightLimits.from_config, "limits", every("limits")),
    ]


@pytest.mark.parametrize("label, make, table, keys", _constructors(),
                         ids=lambda x: x if isinstance(x, str) else "")
def test_from_config_names_each_missing_key(label, make, table, keys) -> None:
    """Remove one key at a time: the constructor fails naming exactly that key."""
    cfg = C.load_config()
    make(cfg)  # the shipped config is complete
    read = set()
    for key in SHIPPED[table]:
        try:
            make(missing(cfg, f"{table}.{key}"))
        except C.ConfigError as exc:
            assert exc.key == f"{table}.{key}", (label, str(exc))
            assert f"'{table}.{key}'" in str(exc) and "missing" in str(exc)
            assert "configs/default.toml" in str(exc)
            read.add(key)
    assert keys <= read, f"{label} does not read {sorted(keys - read)} of [{table}]"
    with pytest.raises(C.ConfigError, match=rf"'{table}'.*missing"):
        make(missing(cfg, table))
    with pytest.raises(TypeError, match="must be a RigConfig"):  # and never a raw dict
        make(cfg.plain())


def test_require_section_and_shipped() -> None:
    cfg = C.load_config()
    assert C.require(cfg, "can.rate_hz") == 1000.0
    with pytest.raises(C.ConfigError, match=r"'can\.nope'.*missing"):
        C.require(cfg, "can.nope")
    sub = C.section(cfg, "controller")["cascaded"]  # a subtable names its full path
    with pytest.raises(C.ConfigError, match=r"'controller\.cascaded\.nope'"):
        sub["nope"]
    with pytest.raises(C.ConfigError, match=r"'sim\.dt_s'.*expected a table"):
        C.section(cfg, "sim.dt_s")
    a = C.shipped("safety.volume_min_m")
    a[0] = 99.0  # a copy: the next caller still gets the TOML's value
    assert C.shipped("safety.volume_min_m") == SHIPPED["safety"]["volume_min_m"]
    assert C.shipped() == C.load_config()
    assert C.shipped_if_none(None, "vicon.port") == 51001 and C.shipped_if_none(0, "x") == 0


def test_constructors_without_a_config_take_the_shipped_values() -> None:
    """Tools and tests that build a component directly get the TOML's values."""
    from drivers.dac.base import DacCapabilities
    from drivers.dac.can import CanConfig
    from firmware_sim import vicon_emulator as ve
    from hil.daemon import params as P

    cfg = C.load_config()
    assert DacCapabilities() == DacCapabilities.from_section(cfg["dac"])
    assert CanConfig.shipped() == CanConfig.from_config(cfg)
    a = ve.make_emulator(["robobee"])
    b = ve.emulator_from_config(cfg["vicon"], int(cfg["sim"]["seed"]))
    for f in ("params", "ints", "bias"):
        assert (getattr(a, f) == getattr(b, f)).all(), f
    assert P.initial_values(None) == P.initial_values(cfg)
    assert dataclasses.is_dataclass(CanConfig) and CanConfig.__dataclass_params__.frozen

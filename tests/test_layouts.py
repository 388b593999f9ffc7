"""State layouts come from field tables (hil.core.fields.Layout), not hand-numbered offsets.

An *offset* is an index into a flat array (``cs[CS_TAU_HAT:CS_TAU_HAT + 3]``); a table
declares those, so the widths, the order and the size live in one place and cannot
drift. A *value* is what a word holds or a function returns: cause codes, modes, flags,
message ids, enum members (``MODE_IDLE = 0``, ``CAUSE_TILT = 3``). Values stay literal
constants. The scan below cannot tell the two apart by itself, so a run of more than
MAX_RUN consecutive module-level ``NAME = <int literal>`` assignments sharing a prefix
fails unless (module, prefix) is in VALUES with the reason it is a value, not an offset.

Also checked: every Layout a module holds is bound (each field's ``PREFIX_NAME``
constant exists with the table's offset), and no two modules declare a layout with the
same prefix.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from hil.core.fields import Layout

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "firmware_sim")
MAX_RUN = 3

# (module, prefix): why these literal runs are values, not offsets
VALUES: dict[tuple[str, str], str] = {
    ("drivers.dac.can", "CAN_"): "SocketCAN error-frame class bits (linux/can/error.h)",
    ("drivers.dac.can_protocol", "ID_"): "CAN arbitration ids on the wire",
    ("drivers.dac.can_protocol", "CMD_"): "COMMAND frame opcodes",
    ("drivers.dac.can_protocol", "ST_"): "board states reported in STATUS frames",
    ("drivers.dac.can_protocol", "BF_"): "board fault codes reported in STATUS frames",
    ("drivers.dac.comedi", "AREF_"): "comedi.h's analog references, comedi_data_write's aref",
    ("drivers.dac.device_io", "IO_"): "device-stage kinds stored in DIO_KIND (which call the "
                                      "loop makes)",
    ("firmware_sim.faults", "MAL_"): "malformed-datagram kinds (which corruption to build)",
    ("hil.core.faultspec", "F_"): "fault kinds; a kind selects its word inside the FS_ONSET "
                                  "and FS_DUR blocks, whose widths are N_FAULTS",
    ("hil.core.overload", "LIMIT_"): "which overload limit cut off, stored in OV_CAUSE",
    ("hil.runtime.safety", "CAUSE_"): "cut-off cause codes stored in SS_CAUSE (CAUSE_NAMES)",
    ("hil.runtime.safety", "KILL_"): "who asked for a kill, stored in SI_KILL (KILL_NAMES)",
    ("hil.runtime.safety", "NF_"): "non-finite detail codes stored in SS_DETAIL (NF_NAMES)",
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> list[tuple[str, Path]]:
    return [(module_name(p), p) for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]


def _int_literal(node: ast.AST) -> bool:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        node = node.operand
    return isinstance(node, ast.Constant) and type(node.value) is int


def _prefix(name: str) -> str:
    head, sep, _ = name.partition("_")
    return head + sep if sep else name


def literal_runs(source: str) -> list[tuple[str, int, list[str]]]:
    """(prefix, first line, names) of each run of consecutive module-level
    ``NAME = <int literal>`` statements that share a prefix."""
    runs: list[tuple[str, int, list[str]]] = []
    cur: tuple[str, int, list[str]] | None = None
    for node in ast.parse(source).body:
        name = None
        if (isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name) and _int_literal(node.value)):
            name = node.targets[0].id
        elif (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
              and node.value is not None and _int_literal(node.value)):
            name = node.target.id
        if name is None or not name.isupper():
            cur = None
            continue
        p = _prefix(name)
        if cur is not None and cur[0] == p:
            cur[2].append(name)
        else:
            cur = (p, node.lineno, [name])
            runs.append(cur)
    return runs


def long_runs() -> list[str]:
    bad = []
    for mod, path in modules():
        for prefix, line, names in literal_runs(path.read_text()):
            if len(names) > MAX_RUN and (mod, prefix) not in VALUES:
                bad.append(f"{mod}:{line}: {len(names)} literal {prefix}* constants "
                           f"({names[0]} .. {names[-1]})")
    return bad


def test_no_hand_numbered_offsets():
    bad = long_runs()
    assert not bad, ("hand-numbered runs (declare a hil.core.fields.Layout, or add the "
                     "prefix to VALUES with the reason it is a value):\n  "
                     + "\n  ".join(bad))


def test_value_allow_list_is_current():
    """Every VALUES entry still names a run (a stale entry would hide a new one)."""
    found = {(mod, prefix) for mod, path in modules()
             for prefix, _line, names in literal_runs(path.read_text()) if len(names) > MAX_RUN}
    stale = sorted(set(VALUES) - found)
    assert not stale, f"VALUES entries without a run: {stale}"


def layouts() -> list[tuple[str, str, Layout]]:
    out = []
    for mod, _path in modules():
        m = importlib.import_module(mod)
        for attr, v in vars(m).items():
            if isinstance(v, Layout) and getattr(m, "__name__", "") == mod:
                out.append((mod, attr, v))
    return out


def test_layouts_are_bound():
    bad = []
    for mod, attr, lay in layouts():
        m = importlib.import_module(mod)
        owner = [a for a, v in vars(m).items() if v is lay]
        for problem in lay.unbound(vars(m)):
            bad.append(f"{mod}.{attr}: {problem} ({owner})")
    assert not bad, "\n  ".join(bad)


def test_one_layout_per_prefix():
    seen: dict[str, str] = {}
    bad = []
    for mod, attr, lay in layouts():
        where = f"{mod}.{attr}"
        if lay.prefix in seen and seen[lay.prefix] != where:
            # the same object re-exported by an importer is fine
            other_mod, other_attr = seen[lay.prefix].rsplit(".", 1)
            if getattr(importlib.import_module(other_mod), other_attr) is not lay:
                bad.append(f"{lay.prefix}: {seen[lay.prefix]} and {where}")
        seen.setdefault(lay.prefix, where)
    assert not bad, "two layouts share a prefix:\n  " + "\n  ".join(bad)


def test_one_meaning_per_prefix():
    """A prefix names one thing: one module's values, or one layout's offsets. The
    same prefix for the safety's cut-off causes and the overload rule's limits (or
    the fault kinds and the CAN board's fault codes) read alike and mean different
    words."""
    owners: dict[str, set[str]] = {}
    for mod, prefix in VALUES:
        owners.setdefault(prefix, set()).add(mod)
    for mod, _attr, lay in layouts():
        owners.setdefault(lay.prefix, set()).add(mod)
    shared = {p: sorted(m) for p, m in owners.items() if len(m) > 1}
    # a layout re-exported by an importer is the same table, not a second meaning
    for prefix, mods in list(shared.items()):
        tables = {id(v) for mod in mods for v in vars(importlib.import_module(mod)).values()
                  if isinstance(v, Layout) and v.prefix == prefix}
        if len(tables) == 1 and not any((mod, prefix) in VALUES for mod in mods):
            del shared[prefix]
    assert not shared, f"prefixes with two meanings: {shared}"


# ---- the scan itself ----------------------------------------------------------------
def test_scan_finds_runs():
    src = ("A_X = 0\nA_Y = 1  # 3\nA_Z = 4\nA_N = 5\nB_ON = 1\nB_OFF = 0\n"
           "def f():\n    pass\nC_A = 0\nC_B = -1\nC_C = 2\nC_D = 3\nX = 1.5\n")
    got = [(p, len(n)) for p, _l, n in literal_runs(src)]
    assert got == [("A_", 4), ("B_", 2), ("C_", 4)]


@pytest.mark.parametrize("src", [
    "A_X = 0\nA_Y = 1\nA_Z = 2\n",                       # short enough
    "A_X = 0\nA_Y = 1\nfoo()\nA_Z = 2\nA_W = 3\n",       # broken by a statement
    "A_X = 0\nA_Y = 1.0\nA_Z = 2\nA_W = 3\n",            # a float is not an index
    "A_X = 0\nA_Y = FIELDS.Y\nA_Z = FIELDS.Z\nA_W = FIELDS.W\n",  # bound from a table
])
def test_scan_passes(src):
    assert all(len(n) <= MAX_RUN for _p, _l, n in literal_runs(src))

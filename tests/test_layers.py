"""The dependency rule: imports point down the layers only, and packages that share a
layer never import each other.

    layer 0  core      hil (the package's __init__: the numba cache), hil.core
    layer 1  drivers   drivers (wire formats, rings, protocols, DAC/mocap backends)
    layer 2  runtime   hil.runtime  (what the target computer runs)   } side by side,
             world     firmware_sim (the simulated robot and its rig)  } never each other
    layer 3  rig       hil.rig      (the only place that composes runtime and world)
             scope     hil.scope    (the live scope and MCAP: flight-log rows out; beside
                                     the rig, never importing it)
    layer 4  daemon    hil.daemon   } side by side: the daemon never imports a tool
             tools     hil.tools    } and a tool never imports the daemon
    layer 5  cli       hil.cli      (the console scripts; may start the daemon or a tool)

A module may import its own group (any depth, e.g. hil.runtime.control -> hil.runtime.
estimator) and any group on a lower layer; anything else fails, one line per import.
The CLI sits on a layer of its own above the daemon and the tools because
``hil-run`` without ``--flight`` *is* the daemon and ``hil-sim`` runs the tools.

What counts as an import: every ``import``/``from ... import`` statement anywhere in
the file (module level, inside functions, under ``if TYPE_CHECKING:``). Type-only
imports are *not* exempt: a type named in a lower layer's signature is still a name
the lower layer has to know, so the annotation would document exactly the upward
coupling the rule forbids (there are none today; pass the object, or name a protocol
in the lower layer). Relative imports are resolved against the importing module.

Also checked: no module is left without a layer (a new top-level ``hil/foo.py`` must
be placed in the table first: ``LAYERS`` in tests/support/layers.py, which
tests/test_test_layout.py also holds the test tree to), and no private name (``_x``)
is imported from another group: what crosses a layer boundary is public (e.g. the
Vicon emulator's ``EPS_T``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.support.layers import LAYERS, PACKAGES, layer_of, ours

ROOT = Path(__file__).resolve().parents[1]

def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_modules(root: Path = ROOT) -> dict[str, tuple[str, bool]]:
    """{module name: (source, is_package)} of every .py file of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            out[module_name(p, root)] = (p.read_text(), p.name == "__init__.py")
    return out


def imports(module: str, source: str, is_package: bool, known: set[str]
            ) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, names) for every import statement in ``source``.

    ``from X import y`` counts as an import of ``X.y`` when that is a module of ours
    (``known``), else of ``X`` (``names`` lists what was taken from it).
    """
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name, []) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            names = []
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in known:
                    out.append((node.lineno, sub, []))
                else:
                    names.append(a.name)
            if names:
                out.append((node.lineno, base, names))
    return out


def violations(modules: dict[str, tuple[str, bool]]) -> list[str]:
    """Every import that breaks the rule, and every module without a layer."""
    known = set(modules)
    bad = []
    for mod in sorted(modules):
        src, is_pkg = modules[mod]
        here = layer_of(mod)
        if here is None:
            bad.append(f"{mod}: not assigned a layer "
                       "(add it to LAYERS in tests/support/layers.py)")
            continue
        for line, target, names in imports(mod, src, is_pkg, known):
            if not ours(target):
                continue
            there = layer_of(target)
            where = f"{mod}:{line}: imports {target}"
            if there is None:
                bad.append(f"{where}, which is not assigned a layer")
                continue
            (lh, gh), (lt, gt) = here, there
            private = [n for n in names if n.startswith("_")]
            if gt == gh:
                continue
            if private:
                bad.append(f"{where} private name(s) {', '.join(private)} across groups "
                           f"({gh} -> {gt})")
            if lt > lh:
                bad.append(f"{where}: upward ({gh}, layer {lh} -> {gt}, layer {lt})")
            elif lt == lh:
                bad.append(f"{where}: sideways ({gh} -> {gt}, both layer {lh})")
    return bad


def test_every_import_points_down():
    bad = violations(source_modules())
    assert not bad, "layer rule broken:\n  " + "\n  ".join(bad)


def test_every_layer_is_populated():
    """The table describes the tree: each prefix places at least one module."""
    mods = source_modules()
    for prefix, _layer, _group in LAYERS:
        assert any(m == prefix or m.startswith(prefix + ".") for m in mods), prefix


# ---- the checker itself must catch what it is meant to -----------------------------
def _synthetic(extra: dict[str, str]) -> dict[str, tuple[str, bool]]:
    mods = {
        "hil": ("", True),
        "hil.core": ("", True),
        "hil.core.clock": ("import numpy\n", False),
        "hil.runtime": ("", True),
        "hil.runtime.tick": ("from hil.core import clock\nfrom drivers.dac import ring\n",
                             False),
        "drivers": ("import hil\n", True),
        "drivers.dac": ("", True),
        "drivers.dac.ring": ("from hil.core.clock import now\n", False),
        "firmware_sim": ("import hil\n", True),
        "firmware_sim.plant": ("from hil.core import clock\n", False),
        "hil.rig": ("", True),
        "hil.rig.lockstep": ("from hil.runtime import tick\nimport firmware_sim.plant\n",
                             False),
        "hil.daemon": ("", True),
        "hil.daemon.rig": ("from hil.rig import lockstep\n", False),
        "hil.tools": ("", True),
        "hil.tools.table1": ("from hil.rig.lockstep import fly\n", False),
        "hil.cli": ("", True),
        "hil.cli.run": ("from hil.daemon import rig\nfrom hil.tools import table1\n", False),
    }
    mods.update({k: (v, False) for k, v in extra.items()})
    return mods


def test_checker_accepts_a_clean_tree():
    assert violations(_synthetic({})) == []


@pytest.mark.parametrize("importer, source, expect", [
    # upward: core reaching into the rig, a driver into the runtime, a function-local one
    ("hil.core.clock", "from hil.rig import lockstep\n", "upward (core, layer 0 -> rig, layer 3)"),
    ("drivers.dac.ring", "def f():\n    import hil.runtime.tick\n",
     "upward (drivers, layer 1 -> runtime, layer 2)"),
    # type-only imports are not exempt
    ("firmware_sim.plant", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
     "    from hil.rig.lockstep import fly\n", "upward (world, layer 2 -> rig, layer 3)"),
    # sideways: the runtime and the world, the daemon and the tools
    ("hil.runtime.tick", "from firmware_sim.plant import PX_POS\n",
     "sideways (runtime -> world, both layer 2)"),
    ("firmware_sim.plant", "from hil.runtime import tick\n",
     "sideways (world -> runtime, both layer 2)"),
    ("hil.daemon.rig", "from hil.tools.table1 import run\n",
     "sideways (daemon -> tools, both layer 4)"),
    # relative imports resolve against the importer
    ("hil.runtime.tick", "from ..rig import lockstep\n",
     "imports hil.rig.lockstep: upward (runtime, layer 2 -> rig, layer 3)"),
    # a private name across groups, even downward
    ("hil.rig.lockstep", "from firmware_sim.plant import _EPS\n", "private name(s) _EPS"),
])
def test_checker_reports_the_offence(importer, source, expect):
    bad = violations(_synthetic({importer: source}))
    assert len(bad) == 1, bad
    assert bad[0].startswith(f"{importer}:") and expect in bad[0], bad[0]


def test_checker_reports_an_unassigned_module():
    bad = violations(_synthetic({"hil.kernel": "import numpy\n"}))
    assert bad == ["hil.kernel: not assigned a layer "
                   "(add it to LAYERS in tests/support/layers.py)"]


def test_checker_lists_every_offending_import():
    bad = violations(_synthetic({
        "hil.core.clock": "from hil.rig import lockstep\nimport firmware_sim.plant\n",
        "hil.runtime.tick": "from firmware_sim import plant\n",
    }))
    assert [b.split(": imports ")[0] for b in bad] == [
        "hil.core.clock:1", "hil.core.clock:2", "hil.runtime.tick:1"]

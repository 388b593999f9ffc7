"""Compiled functions take bundles, not argument lists.

A compiled loop used to take 30-64 arrays spelled out at every call site, which let a
caller pass two of the same shape in the wrong order without any error. The arrays now
travel as NamedTuple bundles (``hil.runtime.tick.Runtime``, ``firmware_sim.stages.World``,
``hil.rig.loop_stages``); this scan fails on any ``@njit`` function of ours that takes
more than MAX_PARAMS parameters, so a new one is bundled from the start. It also checks
that every paced use of the runtime goes through the one skeleton.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "firmware_sim")
MAX_PARAMS = 12


def _is_njit(dec: ast.expr) -> bool:
    target = dec.func if isinstance(dec, ast.Call) else dec
    return getattr(target, "id", getattr(target, "attr", None)) == "njit"


def _compiled_functions() -> list[tuple[str, ast.FunctionDef]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef) and any(map(_is_njit,
                                                                 node.decorator_list)):
                    out.append((str(path.relative_to(ROOT)), node))
    return out


def test_no_compiled_function_takes_an_argument_list() -> None:
    funcs = _compiled_functions()
    assert len(funcs) > 50  # the scan sees the compiled code at all
    wide = [f"{where}:{fn.name} takes {len(fn.args.args) + len(fn.args.kwonlyargs)}"
            for where, fn in funcs
            if len(fn.args.args) + len(fn.args.kwonlyargs) > MAX_PARAMS]
    assert not wide, f"bundle these (at most {MAX_PARAMS} parameters): {wide}"


def test_paced_loops_share_one_skeleton() -> None:
    """Only hil/rig/paced_loop.py waits for deadlines inside a runtime loop: a second
    paced loop around runtime_tick would be a copy of it."""
    pacers = set()
    for where, fn in _compiled_functions():
        names = {n.func.id for n in ast.walk(fn)
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        if "runtime_tick" in names and names & {"wait_for_tick", "wait_until"}:
            pacers.add(f"{where}:{fn.name}")
    assert pacers == {"hil/rig/paced_loop.py:paced_loop"}, pacers

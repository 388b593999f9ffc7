"""Compiled functions take bundles, not argument lists.

A compiled loop used to take 30-64 arrays spelled out at every call site, which let a
caller pass two of the same shape in the wrong order without any error. The arrays now
travel as NamedTuple bundles (``hil.runtime.tick.Runtime``, ``firmware_sim.stages.World``,
``hil.rig.loop_stages``); this scan fails on any ``@njit`` function of ours that takes
more than MAX_PARAMS parameters, so a new one is bundled from the start. It also checks
that every mode runs the runtime through the one loop skeleton (hil.rig.rig_loop).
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


def _calls(fn: ast.FunctionDef) -> set[str]:
    return {n.func.id for n in ast.walk(fn)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}


def test_every_mode_runs_one_loop_skeleton() -> None:
    """Only hil/rig/rig_loop.py runs the runtime's tick: lockstep, real time, the
    daemon, replay and the bench are its stages, so a second compiled function that
    calls runtime_tick (or the daemon's idle tick) would be a copied loop. Nor may any
    other compiled function wait for deadlines around the runtime."""
    tick_callers, pacers = set(), set()
    for where, fn in _compiled_functions():
        names = _calls(fn)
        if names & {"runtime_tick", "idle_tick"}:
            tick_callers.add(f"{where}:{fn.name}")
        if names & {"wait_for_clock", "wait_for_tick", "wait_until"} and "runtime_tick" in names:
            pacers.add(f"{where}:{fn.name}")
    assert tick_callers == {"hil/rig/rig_loop.py:rig_loop"}, tick_callers
    assert pacers == {"hil/rig/rig_loop.py:rig_loop"}, pacers


def test_the_scan_sees_a_copied_loop(tmp_path) -> None:
    """The rule above can fail: a compiled function calling runtime_tick is seen."""
    src = ("from numba import njit\n@njit(cache=True)\n"
           "def my_loop(R, n):\n    for k in range(n):\n        runtime_tick(R, k)\n")
    fn = next(n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.FunctionDef))
    assert any(map(_is_njit, fn.decorator_list)) and "runtime_tick" in _calls(fn)

"""The layer table: which package of ours sits on which layer, in which group.

``tests/test_layers.py`` checks every import of ``hil/``, ``drivers/`` and
``firmware_sim/`` against it (its docstring states the rule) and
``tests/test_test_layout.py`` checks that each ``tests/<dir>/`` imports nothing from
above the layer it mirrors.
"""

from __future__ import annotations

PACKAGES = ("hil", "drivers", "firmware_sim")

# (module prefix, layer, group); the longest matching prefix wins. "hil" matches the
# package's own __init__ only, so a module directly in hil/ is unassigned (and fails).
LAYERS: tuple[tuple[str, int, str], ...] = (
    ("hil", 0, "core"),
    ("hil.core", 0, "core"),
    ("drivers", 1, "drivers"),
    ("hil.runtime", 2, "runtime"),
    ("firmware_sim", 2, "world"),
    ("hil.rig", 3, "rig"),
    ("hil.scope", 3, "scope"),
    ("hil.daemon", 4, "daemon"),
    ("hil.tools", 4, "tools"),
    ("hil.cli", 5, "cli"),
)
EXACT = {"hil"}  # prefixes that name one module, not a package's subtree


def layer_of(module: str) -> tuple[int, str] | None:
    """(layer, group) of a module of ours, None if the table does not place it."""
    best: tuple[str, int, str] | None = None
    for prefix, layer, group in LAYERS:
        hit = module == prefix or (prefix not in EXACT and module.startswith(prefix + "."))
        if hit and (best is None or len(prefix) > len(best[0])):
            best = (prefix, layer, group)
    return None if best is None else (best[1], best[2])


def ours(module: str) -> bool:
    return module.split(".")[0] in PACKAGES

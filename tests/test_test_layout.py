"""The test tree mirrors the layers (the table in ``tests/support/layers.py``, checked
for the code by ``tests/test_layers.py``), and three rules keep it that way:

1. **No test module imports another.** What tests share is a fixture in a
   ``conftest.py`` (``tests/conftest.py`` for all, ``tests/<dir>/conftest.py`` for one
   directory) or a plain helper in ``tests/support/`` (never named ``test_*.py``, never
   collected). A conftest is not imported either: pytest finds its fixtures.
2. **A test that spawns a process or runs in real time is marked** ``rt`` (a module
   ``pytestmark``, a class or a function decorator): ``pytest -m "not rt"`` is then
   the quick, deterministic part, ``pytest -m rt`` the part a busy machine may skip.
   What counts (by name, in the test, in a same-module helper it calls, or in a
   fixture it asks for): ``subprocess``/``multiprocessing``, the real-time rig
   (``fly_realtime``, ``measure_closed_loop``, ``RigVehicle``, ``hil.cli.run.main``,
   the bench's real-time and reference runs, ``tests.support.realtime.fly_or_skip``),
   and a paced or threaded drive (``x.start(period_s=...)``, ``threaded=True``).
3. **A test module under** ``tests/<dir>/`` **imports, at module level, nothing from a
   layer above the one its directory mirrors** (``tests/support`` modules count as
   what they import). Peers on the same layer are allowed (a controller test may use
   the plant): a test composes, the rule for the code is in ``tests/test_layers.py``.
   A test that reaches up for one cross-check imports inside the function; a file
   whose tests drive a console script lives in ``tests/cli/``.

Directly in ``tests/`` only the repository-wide checks (``TOP``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.support.layers import layer_of, ours

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent

# tests/<dir> -> the layer (tests/test_layers.py's table) whose code it tests
DIR_LAYER = {"core": 0, "drivers": 1, "runtime": 2, "world": 2, "rig": 3, "scope": 3,
             "daemon": 4, "tools": 4, "cli": 5}
SUPPORT = "support"
TOP = {  # repository-wide checks, not one layer's
    "test_config_defaults.py": "one source of defaults, across every package",
    "test_docs.py": "README.md and docs/ against the tree",
    "test_layers.py": "the dependency rule over hil/, drivers/, firmware_sim/",
    "test_layouts.py": "state layouts from field tables, over hil/, drivers/, firmware_sim/",
    "test_dac_backend_names.py": "no branch on a DAC backend's name outside the registry, "
                                 "over hil/, drivers/, firmware_sim/, benchmarks/",
    "test_test_layout.py": "this file: the test tree's own rules",
    "test_compiled_signatures.py": "bundles, not argument lists, and one paced loop, over "
                                   "hil/, drivers/, firmware_sim/",
}

# what makes a test real-time or process-spawning: imported modules (any use) ...
SPAWNING_MODULES = ("subprocess", "multiprocessing")
# ... and fully qualified names (a call, a reference or a monkeypatch of them)
SPAWNING_NAMES = {
    "hil.rig.realtime.fly_realtime",
    "hil.rig.realtime.measure_closed_loop",
    "hil.daemon.rig.RigVehicle",
    "hil.cli.run.main",
    "hil.cli.bench.main",
    "hil.tools.bench.bench_realtime",
    "hil.tools.bench.run_reference",
    "tests.support.realtime.fly_or_skip",
    "hil.tools.sweep.engines.run_local",
    "hil.tools.sweep.engines.run_dask",
}


def tree_paths() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if "__pycache__" not in p.parts)


def module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    pkg = module.split(".") if is_package else module.split(".")[:-1]
    pkg = pkg[:len(pkg) - (node.level - 1)]
    return ".".join(pkg + ([node.module] if node.module else []))


def imported(module: str, tree: ast.Module, is_package: bool = False,
             top_level_only: bool = False) -> list[tuple[int, str]]:
    """(line, module) for each import; ``from X import y`` names ``X.y`` as well."""
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out: list[tuple[int, str]] = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node)
            out.append((node.lineno, base))
            out.extend((node.lineno, f"{base}.{a.name}") for a in node.names)
    return out


def _is_test_module(name: str) -> bool:
    last = name.split(".")[-1]
    return (name.startswith("tests.") or "." not in name) and (
        last.startswith("test_") or last == "conftest")


# ---- rule 1: no test module imports another ----------------------------------------
def cross_imports(files: dict[str, tuple[str, bool]]) -> list[str]:
    """Every import of a test module or a conftest, from any file of the tree."""
    bad = []
    for mod, (src, is_pkg) in sorted(files.items()):
        for line, target in imported(mod, ast.parse(src), is_pkg):
            if _is_test_module(target) and (target in files or target.startswith("tests.")
                                            or target.startswith("test_")):
                bad.append(f"{mod}:{line}: imports the test module {target} (share it "
                           "as a conftest.py fixture or a tests/support/ helper)")
    return sorted(set(bad))


# ---- rule 2: process-spawning and real-time tests are marked rt -----------------------
def _aliases(tree: ast.Module, module: str) -> dict[str, str]:
    """local name -> fully qualified name, for every import in the file."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else \
                    a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, False, node)
            for a in node.names:
                out[a.asname or a.name] = f"{base}.{a.name}"
    return out


def _qualified(node: ast.AST, aliases: dict[str, str]) -> str | None:
    if isinstance(node, ast.Name):
        return aliases.get(node.id)
    if isinstance(node, ast.Attribute):
        base = _qualified(node.value, aliases)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _spawns(node: ast.AST, aliases: dict[str, str]) -> str | None:
    """What in this function body makes it spawning or real-time, or None."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Name | ast.Attribute):
            q = _qualified(sub, aliases)
            if q and (q in SPAWNING_NAMES or q.split(".")[0] in SPAWNING_MODULES):
                return q
        if isinstance(sub, ast.Call):
            kw = {k.arg: k.value for k in sub.keywords}
            if (isinstance(sub.func, ast.Attribute) and sub.func.attr == "start"
                    and "period_s" in kw):
                return "a paced .start(period_s=...)"
            t = kw.get("threaded")
            if isinstance(t, ast.Constant) and t.value is True:
                return "threaded=True"
    return None


def _marked_rt(decorators: list[ast.expr]) -> bool:
    for d in decorators:
        if isinstance(d, ast.Call):
            d = d.func
        if isinstance(d, ast.Attribute) and d.attr == "rt":
            return True
    return False


def _module_marked_rt(tree: ast.Module) -> bool:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets):
            vals = node.value.elts if isinstance(node.value, ast.List | ast.Tuple) \
                else [node.value]
            if _marked_rt(list(vals)):
                return True
    return False


def _functions(tree: ast.Module) -> dict[str, ast.FunctionDef]:
    """Module-level functions (tests, helpers, fixtures) by name."""
    return {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}


def conftest_fixtures(files: dict[str, tuple[str, bool]]
                      ) -> dict[str, dict[str, tuple[ast.FunctionDef, dict[str, str]]]]:
    """{conftest package: {fixture name: (function, its file's aliases)}}."""
    out: dict[str, dict[str, tuple[ast.FunctionDef, dict[str, str]]]] = {}
    for mod, (src, _) in files.items():
        if mod.split(".")[-1] == "conftest":
            tree = ast.parse(src)
            al = _aliases(tree, mod)
            out[mod.rsplit(".", 1)[0]] = {n: (f, al) for n, f in _functions(tree).items()}
    return out


def unmarked_spawners(mod: str, src: str,
                      conftests: dict[str, dict[str, tuple[ast.FunctionDef, dict[str, str]]]]
                      ) -> list[str]:
    """Tests of ``mod`` that spawn (directly, through a same-module helper they call or
    a fixture they request, transitively) but carry no rt mark."""
    tree = ast.parse(src)
    if _module_marked_rt(tree):
        return []
    aliases = _aliases(tree, mod)
    local = _functions(tree)
    # conftests that apply here: tests/conftest.py, then each package down to mod's
    scopes = []
    parts = mod.split(".")[:-1]
    for i in range(1, len(parts) + 1):
        scopes.append(conftests.get(".".join(parts[:i]), {}))
    available: dict[str, tuple[ast.FunctionDef, dict[str, str]]] = {}
    for s in scopes:
        available.update(s)
    available.update({n: (f, aliases) for n, f in local.items()})
    memo: dict[str, str | None] = {}

    def reason(name: str, seen: frozenset[str] = frozenset()) -> str | None:
        if name in memo:
            return memo[name]
        if name in seen or name not in available:
            return None
        fn, al = available[name]
        why = _spawns(fn, al)
        if why is None:
            called = {c.func.id for c in ast.walk(fn) if isinstance(c, ast.Call)
                      and isinstance(c.func, ast.Name)}
            asked = {a.arg for a in fn.args.args}
            for dep in sorted(called | asked):
                sub = reason(dep, seen | {name})
                if sub:
                    why = f"{dep} -> {sub}"
                    break
        memo[name] = why
        return why

    bad = []
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            cls_rt = _marked_rt(node.decorator_list)
            tests = [(f"{node.name}.{f.name}", f, cls_rt) for f in node.body
                     if isinstance(f, ast.FunctionDef) and f.name.startswith("test")]
        elif isinstance(node, ast.FunctionDef) and node.name.startswith("test"):
            tests = [(node.name, node, False)]
        else:
            continue
        for label, fn, cls_rt in tests:
            if cls_rt or _marked_rt(fn.decorator_list):
                continue
            why = _spawns(fn, aliases)
            if why is None:
                for dep in sorted({c.func.id for c in ast.walk(fn) if isinstance(c, ast.Call)
                                   and isinstance(c.func, ast.Name)}
                                  | {a.arg for a in fn.args.args}):
                    sub = reason(dep)
                    if sub:
                        why = f"{dep} -> {sub}"
                        break
            if why:
                bad.append(f"{mod}::{label}: spawns or runs real time ({why}) "
                           "without @pytest.mark.rt")
    return bad


# ---- rule 3: a layer directory imports nothing from above its layer --------------------
def support_layers(files: dict[str, tuple[str, bool]]) -> dict[str, int]:
    """Layer of each tests/support module: the highest it imports (any depth)."""
    out: dict[str, int] = {}

    def of(mod: str, seen: frozenset[str] = frozenset()) -> int:
        if mod in out:
            return out[mod]
        src, is_pkg = files[mod]
        best = -1
        for _line, target in imported(mod, ast.parse(src), is_pkg):
            if ours(target) and layer_of(target):
                best = max(best, layer_of(target)[0])
            elif target in files and target.startswith("tests.support") and target not in seen:
                best = max(best, of(target, seen | {mod}))
        out[mod] = best
        return best

    for m in files:
        if m.startswith(f"tests.{SUPPORT}"):
            of(m)
    return out


def upward_imports(files: dict[str, tuple[str, bool]]) -> list[str]:
    sup = support_layers(files)
    bad = []
    for mod, (src, is_pkg) in sorted(files.items()):
        parts = mod.split(".")
        if len(parts) < 3 or parts[1] not in DIR_LAYER:
            continue
        allowed = DIR_LAYER[parts[1]]
        reported: set[int] = set()  # one line per statement (``from X import y``: X or X.y)
        for line, target in imported(mod, ast.parse(src), is_pkg, top_level_only=True):
            if ours(target) and layer_of(target):
                there = layer_of(target)[0]
            elif target in sup:
                there = sup[target]
            else:
                continue
            if there > allowed and line not in reported:
                reported.add(line)
                bad.append(f"{mod}:{line}: imports {target} (layer {there}) at module level; "
                           f"tests/{parts[1]}/ mirrors layer {allowed}")
    return sorted(set(bad))


# ---- the tree as it is -----------------------------------------------------------------
def tree_files() -> dict[str, tuple[str, bool]]:
    return {module_of(p): (p.read_text(), p.name == "__init__.py") for p in tree_paths()}


def test_no_test_module_imports_another():
    bad = cross_imports(tree_files())
    assert not bad, "\n  ".join(["test modules import test modules:", *bad])


def test_spawning_and_real_time_tests_are_marked_rt():
    files = tree_files()
    conftests = conftest_fixtures(files)
    bad = [b for mod, (src, _) in sorted(files.items())
           if mod.split(".")[-1].startswith("test_")
           for b in unmarked_spawners(mod, src, conftests)]
    assert not bad, "\n  ".join(["unmarked:", *bad])


def test_layer_directories_import_nothing_from_above():
    bad = upward_imports(tree_files())
    assert not bad, "\n  ".join(["upward imports in the test tree:", *bad])


def test_the_tree_has_only_layer_directories_and_the_repository_wide_checks():
    dirs = {p.name for p in TESTS.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert dirs - {SUPPORT} <= set(DIR_LAYER), sorted(dirs - {SUPPORT} - set(DIR_LAYER))
    top = {p.name for p in TESTS.glob("test_*.py")}
    assert top <= set(TOP), f"put these under a layer directory: {sorted(top - set(TOP))}"
    assert not list((TESTS / SUPPORT).rglob("test_*.py")), "tests/support/ holds no tests"
    for d in dirs:  # a package each, so equal file names in two layers cannot collide
        assert (TESTS / d / "__init__.py").exists(), d


def test_rt_is_a_registered_marker():
    import tomllib

    markers = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"][
        "ini_options"]["markers"]
    assert any(m.startswith("rt:") for m in markers)


# ---- the checks themselves catch what they are meant to --------------------------------
def _fake(**files: str) -> dict[str, tuple[str, bool]]:
    return {k: (v, k.endswith("__init__")) for k, v in files.items()}


@pytest.mark.parametrize("src", [
    "from tests.rig.test_lockstep import seeds\n",
    "import tests.daemon.test_mavlink_endpoint\n",
    "from tests.daemon import test_mavlink_endpoint\n",
    "def f():\n    from .test_mavlink_endpoint import Client\n",
    "from tests.conftest import rt_cfg\n",
])
def test_cross_import_check_catches(src):
    files = _fake(**{"tests.daemon.test_daemon": src,
                     "tests.daemon.test_mavlink_endpoint": "",
                     "tests.support.mavlink": "import socket\n"})
    bad = cross_imports(files)
    assert len(bad) == 1 and bad[0].startswith("tests.daemon.test_daemon:"), bad


def test_cross_import_check_accepts_support_and_products():
    files = _fake(**{"tests.daemon.test_daemon": "from tests.support.mavlink import Client\n"
                     "from hil.daemon.rig import RigVehicle\nimport pytest\n",
                     "tests.support.mavlink": "from hil.daemon import params\n"})
    assert cross_imports(files) == []


@pytest.mark.parametrize("src, expect", [
    ("import subprocess\ndef test_a():\n    subprocess.run(['x'])\n", "subprocess.run"),
    ("from subprocess import Popen\ndef test_a():\n    Popen(['x'])\n", "subprocess.Popen"),
    ("import multiprocessing as mp\ndef test_a():\n    mp.get_context('spawn')\n",
     "multiprocessing.get_context"),
    ("from hil.rig.realtime import fly_realtime\ndef _fly():\n    return fly_realtime()\n"
     "def test_a():\n    _fly()\n", "_fly -> hil.rig.realtime.fly_realtime"),
    ("import pytest\nfrom hil.daemon.rig import RigVehicle\n@pytest.fixture\ndef rig():\n"
     "    yield RigVehicle({})\ndef test_a(rig):\n    pass\n", "rig -> hil.daemon.rig"),
    ("from hil.tools import bench\ndef test_a(monkeypatch):\n"
     "    monkeypatch.setattr(bench, 'x', bench.bench_realtime)\n", "bench_realtime"),
    ("def test_a(board):\n    board.start(period_s=5e-4)\n", "period_s"),
    ("def test_a():\n    CanDac(threaded=True)\n", "threaded=True"),
    ("import pytest\nclass TestA:\n    def test_a(self):\n        import subprocess\n"
     "        subprocess.run([])\n", "subprocess"),
])
def test_rt_check_catches(src, expect):
    bad = unmarked_spawners("tests.rig.test_x", src, {})
    assert len(bad) == 1 and expect in bad[0], bad


def test_rt_check_follows_conftest_fixtures():
    conftests = conftest_fixtures(_fake(**{
        "tests.conftest": "import subprocess\ndef spawned():\n    subprocess.run([])\n"}))
    bad = unmarked_spawners("tests.cli.test_x", "def test_a(spawned):\n    pass\n", conftests)
    assert len(bad) == 1 and "spawned -> subprocess.run" in bad[0], bad


@pytest.mark.parametrize("src", [
    "import pytest\nimport subprocess\npytestmark = pytest.mark.rt\n"
    "def test_a():\n    subprocess.run([])\n",
    "import pytest\nimport subprocess\npytestmark = [pytest.mark.rt, pytest.mark.slow]\n"
    "def test_a():\n    subprocess.run([])\n",
    "import pytest\nimport subprocess\n@pytest.mark.rt\ndef test_a():\n    subprocess.run([])\n",
    "import pytest\nimport subprocess\n@pytest.mark.rt\nclass TestA:\n    def test_a(self):\n"
    "        subprocess.run([])\n",
    "import threading\ndef test_a():\n    threading.Thread(target=print).start()\n",
])
def test_rt_check_accepts_marked_and_plain_tests(src):
    assert unmarked_spawners("tests.rig.test_x", src, {}) == []


def test_layer_check_catches_an_upward_module_level_import():
    files = _fake(**{
        "tests.drivers.test_x": "from firmware_sim.can_board import CanBoard\n"
                                "def test_a():\n    from hil.cli import run\n",
        "tests.runtime.test_y": "from firmware_sim.plant import plant_step\n"  # a peer: fine
                                "from tests.support.realtime import fly_or_skip\n",
        "tests.support.realtime": "def f():\n    from hil.rig.realtime import fly_realtime\n",
        "tests.cli.test_z": "from hil.cli.run import main\n",
    })
    assert upward_imports(files) == [
        "tests.drivers.test_x:1: imports firmware_sim.can_board (layer 2) at module level; "
        "tests/drivers/ mirrors layer 1",
        "tests.runtime.test_y:2: imports tests.support.realtime (layer 3) at module level; "
        "tests/runtime/ mirrors layer 2",
    ]

"""The documentation lives in the repository and stays true to it.

README.md and docs/*.md: every relative link resolves to a file in the repository, no
page points outside it (the design notes it was written from are not shipped), every
repository path named in backticks exists, and the README stays a short guide: at most
300 lines, the two set-up-and-go commands verbatim (``.ci/run`` runs the second), a
"where is X" map whose files exist and define the functions it names, and a line for
every console script of ``pyproject.toml``.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]

FLY = ("python3 -m venv .venv && .venv/bin/pip install -e '.[test,plot]' && "
       ".venv/bin/hil-sim --flight hover")
TEST = ("python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && "
        ".venv/bin/python -m pytest -q")

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
CODE_SPAN = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
# a repository path: starts with one of the top-level directories, no spaces
REPO_PATH = re.compile(r"^(?:hil|drivers|firmware_sim|configs|tests|benchmarks|docs|\.ci)"
                       r"(?:/[\w.-]+)+/?$")
# design notes that exist only outside the repository, and where they lived
EXTERNAL = ("CONTROLLER.md", "DRIVE_SIGNALS.md", "VICON_UDP.md", "LATENCY.md",
            "ARCHITECTURE.md", "/work/shared", "../shared", "shared/design", "shared/seed")
# Pages linked before they are written, each with the change that writes it. A link to
# one of them is excused only while the file is missing, and test_pending_pages_exist
# reports it (xfail) until then; delete the entry once the page is in.
PENDING: dict[str, str] = {}


def _text(page: Path) -> str:
    return page.read_text(encoding="utf-8")


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def _section(text: str, title: str) -> str:
    """The body of the ``## title`` section (up to the next ``## ``)."""
    m = re.search(rf"^## {re.escape(title)}\s*$(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"README has no '## {title}' section"
    return m.group(1)


def test_there_are_doc_pages():
    names = {p.name for p in PAGES}
    for need in ("architecture.md", "controller.md", "drive_signals.md", "vicon_udp.md",
                 "realtime.md", "safety.md", "can.md", "daemon.md", "benchmarks.md"):
        assert need in names, f"docs/{need} is missing"


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_resolve(page):
    bad = []
    for target in LINK.findall(FENCE.sub("", _text(page))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL (http:, mailto:) or an anchor on the same page
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.is_relative_to(ROOT):
            bad.append(target)
        elif not path.exists() and str(path.relative_to(ROOT)) not in PENDING:
            bad.append(target)
    assert not bad, f"{_rel(page)}: links that do not resolve in the repository: {bad}"


def test_pending_pages_exist():
    missing = {name: why for name, why in PENDING.items() if not (ROOT / name).exists()}
    if missing:
        pytest.xfail(f"linked but not written yet: {missing}")


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_no_reference_to_files_outside_the_repository(page):
    text = _text(page)
    found = [name for name in EXTERNAL if name in text]
    assert not found, f"{_rel(page)} refers to files outside the repository: {found}"


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_repository_paths_in_backticks_exist(page):
    missing = [span for span in CODE_SPAN.findall(_text(page))
               if REPO_PATH.match(span) and not (ROOT / span).exists()]
    assert not missing, f"{_rel(page)} names paths that do not exist: {missing}"


def test_readme_is_short():
    n = len(_text(README).splitlines())
    assert n <= 300, f"README.md has {n} lines; move detail to docs/"


def test_readme_has_the_two_commands_and_ci_runs_the_second():
    text = _text(README)
    assert FLY in text
    assert TEST in text
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    # .ci/run may quiet pip; otherwise it is the README's test command
    assert TEST in ci.replace("pip install -q ", "pip install "), ".ci/run drifted"


def _where_rows() -> list[tuple[str, list[str], list[str]]]:
    rows = []
    for line in _section(_text(README), "Where is X").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or set(cells[1]) <= set("-: ") or cells[1] == "file":
            continue
        rows.append((cells[0], CODE_SPAN.findall(cells[1]), CODE_SPAN.findall(cells[2])))
    return rows


def test_where_is_x_map_names_real_files_and_functions():
    rows = _where_rows()
    assert len(rows) >= 8
    for what, files, names in rows:
        assert files, f"'{what}': no file in backticks"
        for f in files:
            assert (ROOT / f).is_file(), f"'{what}': {f} does not exist"
        source = "\n".join((ROOT / f).read_text(encoding="utf-8") for f in files)
        for name in names:
            assert re.search(rf"^\s*(?:def|class)\s+{re.escape(name)}\b", source, re.M), (
                f"'{what}': {name} is not defined in {', '.join(files)}")


def test_where_is_x_map_covers_the_chain():
    text = " ".join(what for what, _, _ in _where_rows()).lower()
    for topic in ("vicon datagram is parsed", "state estimate", "controller runs", "volt",
                  "dac is written", "cut-off fires", "flight log is written",
                  "plant) steps"):
        assert topic in text, f"the 'where is X' map has no row for '{topic}'"


def test_readme_lists_every_console_script():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))[
        "project"]["scripts"]
    section = _section(_text(README), "Command-line tools")
    for name in scripts:
        assert f"`{name}" in section, f"README's command-line tools do not list {name}"

"""The numba cache directory follows the sources: any edit, a fresh consistent cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.core.jit_cache import PACKAGES, _prune, source_digest


def _tree(root: Path) -> None:
    for pkg in PACKAGES:
        (root / pkg).mkdir(parents=True)
        (root / pkg / "a.py").write_text("x = 1\n")


def test_digest_changes_with_any_source_file(tmp_path):
    _tree(tmp_path)
    d0 = source_digest(tmp_path)
    assert source_digest(tmp_path) == d0
    (tmp_path / "firmware_sim" / "a.py").write_text("x = 2\n")
    assert source_digest(tmp_path) != d0


def test_prune_keeps_the_newest(tmp_path):
    for i in range(5):
        d = tmp_path / f"v{i}"
        d.mkdir()
        os.utime(d, (i, i))
    _prune(tmp_path, keep=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v2", "v3", "v4"]


@pytest.mark.rt
def test_user_setting_wins(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "mine")}
    out = subprocess.run([sys.executable, "-c", "import hil, os; print(os.environ["
                          "'NUMBA_CACHE_DIR'])"], env=env, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == str(tmp_path / "mine")

"""The test tree mirrors the layers (docs/architecture.md; the rules: tests/test_test_layout.py).

    tests/core      hil.core          tests/rig     hil.rig
    tests/drivers   drivers           tests/daemon  hil.daemon
    tests/runtime   hil.runtime       tests/tools   hil.tools
    tests/world     firmware_sim      tests/cli     hil.cli (the console scripts)
    tests/test_*.py repository-wide checks (layers, defaults, docs, this layout)

Fixtures that tests in more than one directory share live here, those of one directory
in its own ``conftest.py`` (e.g. tests/tools/conftest.py); plain helpers live in
``tests/support/``. No test module imports another.

Tests that spawn a process or run in real time are marked ``rt``: ``pytest -m "not
rt"`` is the quick, deterministic part; on a busy machine an ``rt`` test may skip,
always with the measured reason (tests/support/realtime.py).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path

import pytest

from tests.support.realtime import FIFO, RT_SETTINGS


def pytest_report_header(config) -> list[str]:
    """What the real-time tests run with here: their skips depend on it."""
    fifo = f"SCHED_FIFO priority {FIFO}" if FIFO else "no SCHED_FIFO (not root)"
    return [f"real-time tests: {fifo}, {os.cpu_count()} CPUs, --set {' '.join(RT_SETTINGS)}"]


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 1 MiB tmpfs (root only): a disk that fills."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.decode().strip()[:80]})")
    try:
        yield mnt
    finally:
        with contextlib.suppress(Exception):
            subprocess.run(["umount", str(mnt)], check=False)

"""Flight recorder: always np.load-readable, survives SIGKILL up to its last flush."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.core import recorder
from hil.runtime.flightlog import L_CUTOFF, L_T, LOG_DTYPE, LOG_N
from tests.support import REPO

WRITER = r"""
import sys, time
import numpy as np
from hil.core.recorder import Recorder
r = Recorder(sys.argv[1], width=4, flush_s=0.05, meta={"flight": "crash"})
i = 0
t_end = time.monotonic() + 20.0       # bounded even if nobody kills us
while time.monotonic() < t_end:
    if r.append(np.full(4, float(i))):
        i += 1
    if i % 200 == 0:
        time.sleep(0.001)
    if i == 3000:
        r.flush()
        print("go", flush=True)
        i += 1
        r.append(np.full(4, 3000.0))
"""


@pytest.mark.rt
def test_sigkill_leaves_a_loadable_log(tmp_path: Path) -> None:
    path = tmp_path / "crash.npy"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            env=env, cwd=REPO)
    try:
        r, _, _ = select.select([proc.stdout], [], [], 60.0)
        assert r, "writer did not start"
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(0.4)  # several flush periods of recording after the forced flush
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(10.0) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
    arr = np.load(path)  # ONE numpy call
    assert arr.ndim == 2 and arr.shape[1] == 4
    n = len(arr)
    assert n >= 3000  # everything up to the last flush before the kill
    np.testing.assert_array_equal(arr[:, 0], np.arange(n, dtype=float))
    np.testing.assert_array_equal(arr[:, 3], arr[:, 0])
    full = recorder.load(path)
    assert len(full) >= n
    np.testing.assert_array_equal(full[:, 0], np.arange(len(full), dtype=float))
    side = recorder.read_sidecar(path)
    assert side is not None and side["closed"] is False and side["meta"]["flight"] == "crash"
    from hil.cli import log as hil_log  # the CLI reads it too (its own tests: tests/cli)

    assert hil_log.main(["info", str(path)]) == 0


def test_clean_close_structured_log(tmp_path: Path) -> None:
    path = recorder.flight_log_path(tmp_path, "traj 1s")
    assert path.name.endswith("-traj_1s.npy")
    rows = np.zeros((500, LOG_N))
    rows[:, L_T] = np.arange(500) * 1e-4
    rows[400:, L_CUTOFF] = 9  # kill
    with recorder.Recorder(path, LOG_N, dtype=LOG_DTYPE, ring_rows=128, flush_s=0.01,
                           fsync=True, meta={"flight": "traj_1s"}) as rec:
        for r in rows:  # ring smaller than the log: the writer must keep up
            while not rec.append(r):
                time.sleep(0.001)
                rec.ctr[recorder.C_DROPPED] -= 1  # retried, not lost
    log = np.load(path)
    assert log.dtype == LOG_DTYPE and len(log) == 500
    np.testing.assert_array_equal(log["t"], rows[:, L_T])
    assert recorder.read_sidecar(path)["closed"] is True
    assert recorder.flight_log_path(tmp_path, "traj 1s") != path  # unique per flight


def test_full_ring_drops_and_counts(tmp_path: Path) -> None:
    rec = recorder.Recorder(tmp_path / "drop.npy", 2, ring_rows=8, flush_s=1.0)
    try:
        assert rec.append_many(np.ones((20, 2))) == 8
        assert rec.dropped == 12
        assert rec.flush() == 8
        assert len(np.load(tmp_path / "drop.npy")) == 8
    finally:
        rec.close()
    assert recorder.read_sidecar(tmp_path / "drop.npy")["dropped"] == 12


def test_compiled_ring_push(tmp_path: Path) -> None:
    rec = recorder.Recorder(tmp_path / "njit.npy", 3, ring_rows=4, flush_s=1.0)
    try:
        row = np.array([1.0, 2.0, 3.0])
        assert [recorder.ring_push(rec.ring, rec.ctr, row * i) for i in range(6)] == [
            True] * 4 + [False] * 2
        rec.flush()
    finally:
        rec.close()
    np.testing.assert_array_equal(np.load(tmp_path / "njit.npy")[:, 0], [0, 1, 2, 3])


def test_load_recovers_rows_after_last_header(tmp_path: Path) -> None:
    path = tmp_path / "tail.npy"
    rec = recorder.Recorder(path, 2, flush_s=1.0)
    rec.append_many(np.arange(10.0).reshape(5, 2))
    rec.flush()
    rec.close()
    with open(path, "ab") as f:  # as if killed between the data write and the header
        f.write(np.array([[10.0, 11.0]]).tobytes() + b"\x00\x01")  # + a torn row
    assert len(np.load(path)) == 5
    full = recorder.load(path)
    np.testing.assert_array_equal(full, np.arange(12.0).reshape(6, 2))

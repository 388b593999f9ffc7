"""hil-log: info and export (CSV, HDF5) of a flight recorder log, a missing file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import log as hil_log
from hil.core import recorder
from hil.runtime.flightlog import L_CUTOFF, LOG_DTYPE, LOG_N


def test_hil_log_export_csv_and_h5(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "f.npy"
    rows = np.random.default_rng(0).normal(size=(50, LOG_N))
    rows[:, L_CUTOFF] = 0
    rows[30:, L_CUTOFF] = 2
    with recorder.Recorder(path, LOG_N, dtype=LOG_DTYPE, meta={"flight": "f"}) as rec:
        rec.append_many(rows)
    assert hil_log.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "rows      50" in out and "closed cleanly" in out and "geofence" in out
    assert hil_log.main(["export", str(path), "--to", "csv"]) == 0
    csv = path.with_suffix(".csv")
    header = csv.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t", "pos_x", "pos_y", "pos_z"] and len(header) == LOG_N
    back = np.loadtxt(csv, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(back, rows)  # %.17g round-trips float64
    code = hil_log.main(["export", str(path), "--to", "h5", "--out", str(tmp_path / "x.h5")])
    try:
        import h5py
    except ImportError:
        assert code == 2 and "pip install h5py" in capsys.readouterr().err
        return
    assert code == 0
    with h5py.File(tmp_path / "x.h5") as f:
        np.testing.assert_array_equal(f["pos"][:], np.load(path)["pos"])
        assert json.loads(f.attrs["meta"])["flight"] == "f"


def test_hil_log_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_log.main(["info", str(tmp_path / "nope.npy")]) == 2
    assert "nope.npy" in capsys.readouterr().err

"""hil-log: info and export (CSV, HDF5) of a flight recorder log, a missing file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import log as hil_log
from hil.core import recorder
from hil.runtime.flightlog import L_CUTOFF, LOG_DTYPE, LOG_N
from tests.support import corrupt_logs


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


def test_hil_log_info_says_a_daemon_log_has_no_truth(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The daemon's logs hold NaN where the true state would be (the runtime does not
    know it): hil-log says there is none, and exports the NaN as such."""
    from hil.runtime.flightlog import L_POS, L_ZAXIS

    rows = np.random.default_rng(1).normal(size=(20, LOG_N))
    rows[:, L_CUTOFF] = 0
    lab = tmp_path / "lab.npy"
    with recorder.Recorder(lab, LOG_N, dtype=LOG_DTYPE) as rec:
        rec.append_many(rows)
    assert hil_log.main(["info", str(lab)]) == 0
    assert "truth" not in capsys.readouterr().out  # a log with the truth says nothing
    rows[:, L_POS:L_POS + 3] = np.nan
    rows[:, L_ZAXIS:L_ZAXIS + 3] = np.nan
    path = tmp_path / "daemon.npy"
    with recorder.Recorder(path, LOG_N, dtype=LOG_DTYPE) as rec:
        rec.append_many(rows)
    assert hil_log.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "truth     none (pos, zaxis NaN" in out and "cut-off   none" in out
    assert hil_log.main(["export", str(path), "--to", "csv"]) == 0
    back = np.loadtxt(path.with_suffix(".csv"), delimiter=",", skiprows=1)
    assert np.isnan(back[:, L_POS:L_POS + 3]).all()
    np.testing.assert_array_equal(back[:, L_POS + 3:L_ZAXIS], rows[:, L_POS + 3:L_ZAXIS])
    rows[:, L_POS:L_POS + 3] = 0.0  # an older daemon log: zeros
    rows[:, L_ZAXIS:L_ZAXIS + 3] = 0.0
    old = tmp_path / "old.npy"
    with recorder.Recorder(old, LOG_N, dtype=LOG_DTYPE) as rec:
        rec.append_many(rows)
    assert hil_log.main(["info", str(old)]) == 0
    assert "truth     none (pos, zaxis all zero" in capsys.readouterr().out


def test_hil_log_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_log.main(["info", str(tmp_path / "nope.npy")]) == 2
    assert "nope.npy" in capsys.readouterr().err


def test_hil_log_refuses_every_corrupt_kind_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue #16: hil-log printed tracebacks on 8 of 29 bad files and loaded flipped bits
    silently. Each corrupt kind is now one line naming the file, exit 2, for both
    commands."""
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    for name, p in corrupt_logs.build(tmp_path, corrupt_logs.CORRUPT, good).items():
        for argv in (["info", str(p)], ["export", str(p), "--to", "csv"]):
            assert hil_log.main(argv) == 2, name
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and err.startswith(f"hil-log: {p}: "), (name, err)
            assert "Traceback" not in err
        assert not p.with_suffix(".csv").exists(), name  # nothing exported from it


def test_hil_log_refuses_what_its_checksum_does_not_cover_without_force(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue #25 item 3: a torn, cut-short, appended-to or legacy log is refused in one
    line naming what is not covered, exit 2, and nothing is exported; --force reads it."""
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    cases = corrupt_logs.build(tmp_path, corrupt_logs.TORN, good)
    legacy = tmp_path / "legacy.npy"
    np.save(legacy, corrupt_logs.good_rows().view(LOG_DTYPE).reshape(-1))
    cases["legacy"] = legacy
    appended = tmp_path / "appended.npy"
    appended.write_bytes(good + bytes(8 * LOG_N))  # one zero row after the counted ones
    cases["appended"] = appended
    for name, p in cases.items():
        for argv in (["info", str(p)], ["export", str(p), "--to", "csv"]):
            assert hil_log.main(argv) == 2, name
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and err.startswith(f"hil-log: {p}: not verified: ")
            assert "--force" in err, (name, err)
        assert not p.with_suffix(".csv").exists(), name
        assert hil_log.main(["info", str(p), "--force"]) == 0, name
        assert "warning" in capsys.readouterr().err, name


def test_hil_log_recovers_a_torn_log_with_a_warning(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    assert hil_log.main(["info", str(tmp_path / "good.npy")]) == 0
    out, err = capsys.readouterr()
    assert "checksum  verified" in out and "writer    closed" in out and err == ""
    torn = corrupt_logs.build(tmp_path, corrupt_logs.TORN, good)
    p = torn["cut mid-row"]
    assert hil_log.main(["info", str(p), "--force"]) == 0
    out, err = capsys.readouterr()
    assert "rows      123 (77 of the counted rows missing)" in out
    assert "checksum  unverifiable" in out
    lines = err.splitlines()
    assert lines[0] == (f"hil-log: warning: {p}: cut short: recovered 123 of the 200 rows its "
                        "header counts, not verified (the checksum covers all of them)")
    assert any("torn last row (17 of" in ln for ln in lines)
    p = torn["killed mid-flush, 2 rows and a torn one"]
    assert hil_log.main(["export", str(p), "--to", "csv", "--force"]) == 0
    assert "2 complete rows after the last checksummed flush" in capsys.readouterr().err
    back = np.loadtxt(p.with_suffix(".csv"), delimiter=",", skiprows=1)
    np.testing.assert_array_equal(back, corrupt_logs.expected_rows(200, 2))

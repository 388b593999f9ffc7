"""hil-bench: the interpreted reference computes what the compiled tick computes, the JSON
has the documented keys, and the pacing harness produces self-consistent numbers.

No timing thresholds: on a shared 2-core machine any such assertion would test the
neighbours. What is asserted is structure and correctness, never speed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.cli import bench as cli
from hil.core.pacing_bench import run_pacing_bench
from hil.tools import bench

N_TICKS = 1000  # past the first adapting tick (0.2 s) and the first pow()/x*x ulp (~445)


@pytest.fixture(scope="module")
def kernel_runs() -> dict[str, Any]:
    """One recorded lockstep input set, run compiled and interpreted (module-wide)."""
    cfg = bench.kernel_config()
    inputs = bench.record_kernel_inputs(cfg, bench.KERNEL_FLIGHT, N_TICKS)
    compiled, _ = bench.run_kernel(cfg, bench.KERNEL_FLIGHT, inputs)
    reference, _ = bench.run_reference(inputs, N_TICKS)
    return {"inputs": inputs, "compiled": compiled, "reference": reference}


def test_reference_computes_the_same_outputs(kernel_runs: dict[str, Any]) -> None:
    """The NumPy/Python reference (same source, NUMBA_DISABLE_JIT=1) matches the compiled
    tick: DAC codes and causes exactly, log rows within the stated tolerance."""
    c, r = kernel_runs["compiled"], kernel_runs["reference"]
    assert r["rows"].shape == c["rows"].shape == (N_TICKS, c["rows"].shape[1])
    cmp = bench.compare_outputs(c, r)
    assert cmp["codes_identical"] and cmp["causes_identical"]
    assert cmp["max_rel_diff"] <= bench.ROW_RTOL
    assert cmp["same_outputs"]
    if not cmp["bit_identical"]:  # the rows agree bit for bit up to the first pow() ulp
        k = cmp["first_diff_tick"]
        assert np.array_equal(c["rows"][:k].view(np.int64), r["rows"][:k].view(np.int64))
    # a non-trivial run: poses arrived, the drive waveform moves, nothing cut off
    assert np.count_nonzero(kernel_runs["inputs"]["pose_new"]) > 10
    assert len(np.unique(c["codes"][:, 1])) > 10  # channel 0 is the bias, 1-2 flap
    assert not np.any(c["causes"])


def test_recorded_inputs_reproduce_the_lockstep_flight(kernel_runs: dict[str, Any]) -> None:
    """Replaying the recorded poses through kernel_loop gives the lockstep flight's rows
    (all but the true-state columns, which the runtime does not know)."""
    from hil.runtime import flightlog

    rows, ls = kernel_runs["compiled"]["rows"], kernel_runs["inputs"]["lockstep_rows"]
    w = slice(flightlog.L_WRENCH, flightlog.L_WRENCH + 4)
    assert np.array_equal(rows[:, w], ls[:, w])
    assert np.array_equal(rows[:, flightlog.L_FRAME], ls[:, flightlog.L_FRAME])


def test_compare_outputs_detects_a_difference(kernel_runs: dict[str, Any]) -> None:
    """A single changed DAC code or a row off by more than the tolerance is caught."""
    c = kernel_runs["compiled"]
    bad = {k: v.copy() for k, v in c.items()}
    bad["codes"][500, 1] += 1
    res = bench.compare_outputs(c, bad)
    assert not res["same_outputs"] and res["first_diff_tick"] == 500
    bad = {k: v.copy() for k, v in c.items()}
    bad["rows"][700, 0] *= 1.0 + 1e-6
    assert not bench.compare_outputs(c, bad)["same_outputs"]
    assert bench.compare_outputs(c, c)["bit_identical"]


def _check_pct(d: dict[str, Any], keys: tuple[str, ...] = ("p50", "p99", "p999", "max")
               ) -> None:
    vals = [d[k] for k in keys]
    assert all(v is not None and v >= 0 for v in vals), d
    assert vals == sorted(vals), d


def test_pacing_harness_produces_sane_numbers() -> None:
    """A tiny bounded run of every strategy: samples counted, p50 <= p99 <= p99.9 <= max."""
    res = run_pacing_bench(True, seconds=0.03, fifo_modes=(False,), with_cyclictest=False)
    assert [r["strategy"] for r in res["pacing"]] == ["spin", "hybrid", "sleep"]
    for r in res["pacing"]:
        assert r["wake_us"]["count"] > 0 and r["ticks"] > 0
        _check_pct(r["wake_us"])
        _check_pct(r["tet_us"])
        assert 0.0 <= r["overrun_fraction"] <= 1.0
        assert r["cyclictest_us"] is None
    assert res["pacing_settings"]["cyclictest"]["other"]["unavailable"]


def test_pacing_harness_with_fifo_and_cyclictest() -> None:
    """FIFO (applied or refused, never fatal) and cyclictest beside it, both bounded."""
    from hil.core.cyclictest import find_cyclictest

    res = run_pacing_bench(True, seconds=0.03, strategies=("sleep",), fifo_modes=(True,),
                           install_cyclictest=False)
    (row,) = res["pacing"]
    assert row["fifo"] is True and row["wake_us"]["count"] > 0
    _check_pct(row["wake_us"])
    if find_cyclictest(False)[0] is None:
        assert row["cyclictest_us"] is None
    else:
        _check_pct(row["cyclictest_us"])


@pytest.fixture
def tiny_parts(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every part of run_all, real but tiny (a closed-loop stand-in: it flies 2 s)."""
    from hil.rig import realtime

    k, p, ls, rt = bench.bench_kernel, bench.bench_pacing, bench.bench_lockstep_rtf, \
        bench.bench_realtime
    monkeypatch.setattr(bench, "bench_kernel",
                        lambda q, prog: k(q, prog, n_ticks=300, repeats=2))
    monkeypatch.setattr(bench, "bench_pacing", lambda q, prog: p(
        q, prog, seconds=0.02, strategies=("sleep",), fifo_modes=(False,)))
    monkeypatch.setattr(bench, "bench_lockstep_rtf",
                        lambda prog: ls(prog, duration_s=0.1, repeats=1))
    monkeypatch.setattr(bench, "bench_realtime", lambda q, prog: rt(q, prog, duration_s=0.4))
    monkeypatch.setattr(realtime, "measure_closed_loop",
                        lambda cfg, flight_name="hover", progress=None: {"closed_loop_ms": 7.5},
                        raising=False)


def test_json_has_the_documented_keys(tiny_parts: None, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    """hil-bench --json writes the issue's keys (values from tiny real runs)."""
    out = tmp_path / "bench.json"
    assert cli.main(["--quick", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for key in ("compiled_ns", "numpy_ns", "speedup"):
        assert res["kernel"][key] > 0
    assert res["kernel"]["outputs"]["same_outputs"]
    assert res["pacing"]
    for row in res["pacing"]:
        assert {"strategy", "fifo", "wake_us", "overrun_fraction", "cyclictest_us"} <= set(row)
        assert {"p50", "p99", "p999", "max"} <= set(row["wake_us"])
        ct = row["cyclictest_us"]
        assert ct is None or {"p50", "p99", "p999", "max"} <= set(ct)
    assert res["preflight"]["verdict"].startswith("pre-flight check:")
    p2d = res["pose_to_drive_us"]
    why = res.get("pose_to_drive_unavailable") or ""
    if p2d is None and why.startswith("pre-flight check refused"):
        pytest.skip(why)  # this machine cannot hold the period now (measured, in the text)
    assert p2d is not None, why
    assert p2d["count"] > 0
    _check_pct(p2d)
    assert res["pose_age_us"]["count"] > 0  # reported beside it, under its own key
    assert res["closed_loop_ms"] == 7.5
    assert res["lockstep_rtf"]["volts"] > 0 and res["lockstep_rtf"]["wrench"] > 0
    m = res["machine"]
    assert m["cores"] >= 1 and m["kernel"] and "sched_rt_runtime_us" in m and "cpu_model" in m
    assert "targets" in res
    assert "speedup" in capsys.readouterr().out


def test_missing_closed_loop_is_null_with_a_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without hil.rig.realtime.measure_closed_loop the key is null and says why."""
    from hil.rig import realtime

    monkeypatch.delattr(realtime, "measure_closed_loop", raising=False)
    res = bench.bench_closed_loop(True)
    assert res["closed_loop_ms"] is None and "not in this build" in res["closed_loop_reason"]


def test_everything_skipped_still_prints_and_writes(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Skipped parts leave null keys (never invented numbers) and the table still renders."""
    out = tmp_path / "b.json"
    argv = ["--quick", "--json", str(out)]
    for part in cli.PARTS:
        argv += ["--skip", part]
    assert cli.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["kernel"] is None and res["pacing"] == [] and res["pose_to_drive_us"] is None
    assert res["closed_loop_ms"] is None and res["lockstep_rtf"] is None
    assert res["targets"]["pose_to_drive_p99_le_150us"]["met"] is None
    assert "skipped" in capsys.readouterr().out

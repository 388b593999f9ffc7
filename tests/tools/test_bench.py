"""The bench (hil.tools.bench): the interpreted reference computes what the compiled
tick computes, and the pacing harness produces self-consistent numbers (hil-bench's
JSON keys: tests/cli/test_bench.py).

No timing thresholds: on a shared 2-core machine any such assertion would test the
neighbours. What is asserted is structure and correctness, never speed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hil.core.pacing_bench import run_pacing_bench
from hil.tools import bench
from tests.support.stats import check_percentiles

N_TICKS = 1000  # past the first adapting tick (0.2 s) and the first pow()/x*x ulp (~445)


@pytest.fixture(scope="module")
def kernel_runs() -> dict[str, Any]:
    """One recorded lockstep input set, run compiled and interpreted (module-wide)."""
    cfg = bench.kernel_config()
    inputs = bench.record_kernel_inputs(cfg, bench.KERNEL_FLIGHT, N_TICKS)
    compiled, _ = bench.run_kernel(cfg, bench.KERNEL_FLIGHT, inputs)
    reference, _ = bench.run_reference(inputs, N_TICKS)
    return {"inputs": inputs, "compiled": compiled, "reference": reference}


@pytest.mark.rt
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


@pytest.mark.rt
def test_recorded_inputs_reproduce_the_lockstep_flight(kernel_runs: dict[str, Any]) -> None:
    """Replaying the recorded poses through the rig's loop gives the lockstep flight's rows
    (all but the true-state columns, which the runtime does not know)."""
    from hil.runtime import flightlog

    rows, ls = kernel_runs["compiled"]["rows"], kernel_runs["inputs"]["lockstep_rows"]
    w = slice(flightlog.L_WRENCH, flightlog.L_WRENCH + 4)
    assert np.array_equal(rows[:, w], ls[:, w])
    assert np.array_equal(rows[:, flightlog.L_FRAME], ls[:, flightlog.L_FRAME])


@pytest.mark.rt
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


def test_pacing_harness_produces_sane_numbers() -> None:
    """A tiny bounded run of every strategy: samples counted, p50 <= p99 <= p99.9 <= max."""
    res = run_pacing_bench(True, seconds=0.03, fifo_modes=(False,), with_cyclictest=False)
    assert [r["strategy"] for r in res["pacing"]] == ["spin", "hybrid", "sleep"]
    for r in res["pacing"]:
        assert r["wake_us"]["count"] > 0 and r["ticks"] > 0
        check_percentiles(r["wake_us"])
        check_percentiles(r["tet_us"])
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
    check_percentiles(row["wake_us"])
    if find_cyclictest(False)[0] is None:
        assert row["cyclictest_us"] is None
    else:
        check_percentiles(row["cyclictest_us"])


def test_missing_closed_loop_is_null_with_a_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without hil.rig.realtime.measure_closed_loop the key is null and says why."""
    from hil.rig import realtime

    monkeypatch.delattr(realtime, "measure_closed_loop", raising=False)
    res = bench.bench_closed_loop(True)
    assert res["closed_loop_ms"] is None and "not in this build" in res["closed_loop_reason"]

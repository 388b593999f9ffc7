"""hil-bench: the JSON has the documented keys (values from tiny real runs of every
part) and, with every part skipped, still prints and writes null keys."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import bench as cli
from hil.tools import bench
from tests.support.stats import check_percentiles

# every hil-bench run spawns (the interpreted reference, the machine probes) and the
# full one flies the real-time rig
pytestmark = pytest.mark.rt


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
    check_percentiles(p2d)
    assert res["pose_age_us"]["count"] > 0  # reported beside it, under its own key
    assert res["closed_loop_ms"] == 7.5
    assert res["lockstep_rtf"]["volts"] > 0 and res["lockstep_rtf"]["wrench"] > 0
    m = res["machine"]
    assert m["cores"] >= 1 and m["kernel"] and "sched_rt_runtime_us" in m and "cpu_model" in m
    assert "targets" in res
    assert "speedup" in capsys.readouterr().out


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


@pytest.mark.parametrize("backend", ["comedi", "nidaq"])
def test_io_loopback_refuses_a_card_without_its_input_in_one_line(backend, capsys):
    """A card whose config names no analog input wired back: one line naming the key to
    set, exit 2, nothing opened."""
    assert cli.main(["--io-loopback", "--set", f"dac.backend={backend}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"hil-bench: error: --io-loopback: config key '{backend}.loopback_input': ")


@pytest.mark.parametrize("backend, line", [
    ("comedi", "config key 'comedi.device': comedi: cannot open /dev/comedi0"),
    ("nidaq", "nidaq: the NI-DAQmx driver is not installed"),
])
def test_io_loopback_without_the_card_says_so_in_one_line(backend, line, capsys):
    """This machine has no card (nor NI's driver): the input named, the rig's refusal
    of the missing device is one line, exit 2."""
    import ctypes.util

    if backend == "comedi" and ctypes.util.find_library("comedi") is None:
        line = "config key 'dac.backend': comedi: libcomedi is not installed"
    if backend == "nidaq" and ctypes.util.find_library("nidaqmx") is not None:
        pytest.skip("NI-DAQmx is installed here: a missing card, not a missing driver")
    wired = "0" if backend == "comedi" else '"Dev1/ai0"'
    assert cli.main(["--io-loopback", "--set", f"dac.backend={backend}",
                     "--set", f"{backend}.loopback_input={wired}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"hil-bench: error: --io-loopback: {line}"), err[0]


def test_io_loopback_refuses_an_unknown_channel_in_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--io-loopback", "--channel", "middle"])
    assert e.value.code == 2
    assert "--channel" in capsys.readouterr().err

"""hil-sweep: spec validation, run identity, the result file, both engines, kill and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.tools.sweep import engines, summary
from hil.tools.sweep.results import open_store, read_rows
from hil.tools.sweep.spec import SpecError, load_spec
from tests.support.realtime import process_alive

ROOT = Path(__file__).resolve().parents[2]

SPEC = """
[sweep]
name = "t"
flights = ["hover"]
duration_s = {dur}
[grid]
"controller.kind" = ["single_loop", "cascaded"]
[zip]
"sim.robot_seed" = {{ from = 1, to = {n} }}
"sim.seed" = {{ from = 1, to = {n} }}
"""


def _spec(tmp_path: Path, text: str | None = None, dur: float = 2.0, n: int = 3) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(text if text is not None else SPEC.format(dur=dur, n=n))
    return p


# ---- the spec ------------------------------------------------------------------------
def test_spec_expands_the_grid_and_names_runs_by_their_config(tmp_path):
    sw = load_spec(_spec(tmp_path, n=3))
    assert len(sw.runs) == 6 and sw.over == ["sim.robot_seed", "sim.seed"]
    assert {(r.params["controller.kind"], r.params["sim.robot_seed"]) for r in sw.runs} == {
        (c, s) for c in ("single_loop", "cascaded") for s in (1, 2, 3)}
    for r in sw.runs:  # the run's config is what its params say
        assert r.config["controller"]["kind"] == r.params["controller.kind"]
        assert r.config["sim"]["robot_seed"] == r.params["sim.robot_seed"]
    again = load_spec(_spec(tmp_path, n=3))
    assert [r.run_id for r in again.runs] == [r.run_id for r in sw.runs]  # reproducible
    assert len({r.run_id for r in sw.runs}) == 6


def test_spec_deduplicates_identical_runs_and_draws_reproducibly(tmp_path):
    dup = '[sweep]\nflights = ["hover", "hover"]\n[grid]\n"sim.seed" = [1, 1, 2]\n'
    assert len(load_spec(_spec(tmp_path, dup)).runs) == 2  # each distinct run once
    text = """
[sweep]
flights = ["hover"]
[grid]
"sim.seed" = [1, 2]
[random]
draws = 3
seed = 7
"vicon.latency_s" = { uniform = [0.002, 0.006] }
"""
    a = load_spec(_spec(tmp_path, text))
    b = load_spec(_spec(tmp_path, text))
    assert len(a.runs) == 6  # 2 grid points x 3 draws
    lat = [r.params["vicon.latency_s"] for r in a.runs]
    assert lat == [r.params["vicon.latency_s"] for r in b.runs]  # the same draws again
    assert all(0.002 <= v <= 0.006 for v in lat) and len(set(lat)) == 6


def test_seed_per_flight_gives_each_flight_fresh_noise_on_the_same_robot(tmp_path):
    text = ('[sweep]\nflights = ["hover", "hover2"]\nseed_per_flight = 100\n'
            '[zip]\n"sim.seed" = [1, 2]\n"sim.robot_seed" = [1, 2]\n')
    sw = load_spec(_spec(tmp_path, text))
    got = sorted((r.flight, r.config["sim"]["seed"], r.config["sim"]["robot_seed"])
                 for r in sw.runs)
    # as hil-sim --table1: row i of the paper flies noise seed 100 i + k on robot k
    assert got == [("hover", 1, 1), ("hover", 2, 2), ("hover2", 101, 1), ("hover2", 102, 2)]


@pytest.mark.parametrize("text, names", [
    ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.no_such_key" = [1]\n', "vicon.no_such_key"),
    ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.latency_s" = [-0.004]\n', "vicon.latency_s"),
    ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.latency_s" = ["slow"]\n', "vicon.latency_s"),
    ('[sweep]\nflights = ["nowhere"]\n', "sweep.flights"),
    ('[sweep]\nflights = []\n', "sweep.flights"),
    ('[sweep]\nflights = ["hover"]\nspeed = 3\n', "sweep.speed"),
    ('[sweep]\nflights = ["hover"]\n[grids]\n', "grids"),
    ('[sweep]\nflights = ["hover"]\n[zip]\n"sim.seed" = [1, 2]\n"sim.robot_seed" = [1]\n',
     "zip."),
    ('[sweep]\nflights = ["hover"]\nmetrics = ["rms"]\n', "sweep.metrics"),
    ('[sweep]\nflights = ["hover"]\nover = ["sim.seed"]\n', "sweep.over"),
    ('[sweep]\nflights = ["hover"]\n[grid]\n"sim.seed" = { from = 1, to = 1000 }\n'
     '"sim.robot_seed" = { from = 1, to = 1000 }\n', "runs"),
    ('[sweep]\nflights = ["hover"]\n[random]\n"sim.seed" = { gauss = [1, 2] }\n',
     "random.sim.seed"),
    ('[sweep\n', "not valid TOML"),
    ('[sweep]\nflights = ["hover"]\nseed_per_flight = -1\n', "sweep.seed_per_flight"),
    # issue #25: non-finite bounds and parameters, names that are paths, the run cap
    ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.latency_s" = { from = 0.002, to = inf, '
     'step = 0.002 }\n', "must be finite"),
    ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.latency_s" = { from = 0.002, to = 0.01, '
     'step = nan }\n', "must be finite"),
    ('[sweep]\nflights = ["hover"]\n[random]\n"vicon.latency_s" = { uniform = [nan, 0.01] '
     '}\n', "random.vicon.latency_s"),
    ('[sweep]\nflights = ["hover"]\n[random]\n"vicon.latency_s" = { normal = [0.004, -1] '
     '}\n', "sd >= 0"),
    ('[sweep]\nflights = ["hover"]\n[random]\n"vicon.latency_s" = { uniform = [0.01, '
     '0.002] }\n', "lo <= hi"),
    ('[sweep]\nname = "../../escape"\nflights = ["hover"]\n', "sweep.name"),
    ('[sweep]\nname = "/tmp/abs"\nflights = ["hover"]\n', "sweep.name"),
    ('[sweep]\nname = ".."\nflights = ["hover"]\n', "sweep.name"),
    ('[sweep]\nflights = ["hover"]\n[grid]\n"sim.seed" = { from = 1, to = 20001 }\n',
     "at most 20000"),
    ('[sweep]\nflights = ["hover"]\nduration_s = 61.0\n', "max_flight_s"),
])
def test_a_bad_spec_fails_before_any_run_naming_the_key(tmp_path, text, names):
    with pytest.raises(SpecError) as e:
        load_spec(_spec(tmp_path, text))
    assert names in str(e.value) and "\n" not in str(e.value)


def test_a_flight_that_cannot_fly_is_refused_by_the_dry_run(tmp_path, capsys):
    """A flight file with a non-finite waypoint used to pass --dry-run and fail every run
    with exit 3: every flight is loaded and checked when the spec is."""
    from hil.cli.sweep import main

    fl = tmp_path / "nan.toml"
    fl.write_text("waypoints_m = [[0.0, 0.0, 0.1], [0.0, 0.0, nan]]\nsegment_times_s = [1.0]"
                  "\nhover_before_s = 0.5\nhover_after_s = 0.5\n")
    spec = _spec(tmp_path, f'[sweep]\nflights = ["{fl}"]\n[grid]\n"sim.seed" = [1]\n')
    assert main([str(spec), "--dry-run", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nan.toml" in err and "finite" in err


def test_the_largest_allowed_spec_expands_in_seconds(tmp_path):
    """20,000 runs, every config resolved and checked: well inside a minute even on a busy
    2-vCPU machine (about 3 s quiet; the issue measured over two minutes for the old cap)."""
    t0 = time.monotonic()
    sw = load_spec(_spec(tmp_path, '[sweep]\nflights = ["hover"]\n[grid]\n'
                         '"sim.seed" = { from = 1, to = 20000 }\n'))
    assert len(sw.runs) == 20_000 and time.monotonic() - t0 < 60.0
    assert sw.runs[0].config["sim"]["seed"] == 1 and sw.runs[-1].config["sim"]["seed"] == 20000
    assert sw.runs[0].config._data["robot"] is sw.runs[1].config._data["robot"]  # shared


def test_cli_refuses_a_bad_spec_with_one_line(tmp_path, capsys):
    from hil.cli.sweep import main

    bad = _spec(tmp_path, '[sweep]\nflights = ["hover"]\n[grid]\n"robot.nope" = [1]\n')
    assert main([str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "robot.nope" in err
    assert not (tmp_path / "o").exists()  # nothing flown, nothing written


# ---- the result file ---------------------------------------------------------------
def test_store_cuts_a_torn_line_and_refuses_to_mix_sweeps(tmp_path):
    d = tmp_path / "out"
    with open_store(d, resume=False) as st:
        st.append({"run_id": "a", "x": 1})
        st.append({"run_id": "b", "x": 2})
    with open(d / "runs.jsonl", "a") as fh:
        fh.write('{"run_id": "c", "x"')  # a kill mid-write
    with pytest.raises(FileExistsError):
        open_store(d, resume=False)
    with open_store(d, resume=True) as st:
        assert set(st.rows) == {"a", "b"}
        st.append({"run_id": "c", "x": 3})
    rows, _ = read_rows(d / "runs.jsonl")
    assert {k: v["x"] for k, v in rows.items()} == {"a": 1, "b": 2, "c": 3}


def test_summary_does_not_depend_on_the_order_runs_finished(tmp_path):
    sw = load_spec(_spec(tmp_path, n=4))
    rows = {r.run_id: {"run_id": r.run_id, "error": None, "cutoff": None,
                       "rms_cm": {"x": 0.1 + 1e-3 * i, "y": 0.2, "z": 1 / (i + 3)},
                       "max_err_cm": 0.3}
            for i, r in enumerate(sw.runs)}
    rows[sw.runs[0].run_id]["cutoff"] = {"cause": "tilt", "t_s": 1.0}
    a = summary.summarize(sw, rows)
    b = summary.summarize(sw, dict(reversed(list(rows.items()))))
    assert a == b
    assert [c["runs"] for c in a] == [4, 4] and a[0]["cutoffs"] == 1
    assert a[0]["metrics"]["rms_cm.x"]["max"] == pytest.approx(0.103)  # cut-off not averaged
    assert "single_loop" in summary.table(sw, a)
    # each run against the paper's cells (#27): the mean hides no robot outside them
    hover = [c for c in a if c["flight"] == "hover"]
    for c in hover:
        assert c["paper"]["paper_rms_cm"]["z"] == 0.15
        fails = [v["fails"] for v in c["paper"]["failing"]]
        assert c["paper"]["within"] + len(fails) == c["runs"]
        assert all(f == ["z"] or f == ["cut-off tilt"] for f in fails), fails
    if hover:
        assert "runs outside the paper's Table I cells" in summary.table(sw, a)


# ---- the engines -------------------------------------------------------------------
def _fly(engine, runs, workers):
    rows = {}
    if engine == "local":
        engines.run_local(runs, workers, lambda r: rows.__setitem__(r["run_id"], r))
    else:
        engines.run_dask(runs, workers, lambda r: rows.__setitem__(r["run_id"], r))
    return rows


@pytest.mark.rt
def test_local_engine_gives_the_same_rows_on_one_and_two_workers(tmp_path):
    sw = load_spec(_spec(tmp_path, n=2))
    one, two = _fly("local", sw.runs, 1), _fly("local", sw.runs, 2)
    assert set(one) == set(two) == {r.run_id for r in sw.runs}
    assert {k: v["digest"] for k, v in one.items()} == {k: v["digest"] for k, v in two.items()}
    assert len({v["pid"] for v in two.values()}) == 2  # both workers flew
    assert all(v["error"] is None and v["rms_cm"]["z"] is not None for v in one.values())


@pytest.mark.rt
def test_dask_local_cluster_gives_the_local_engines_digests(tmp_path):
    pytest.importorskip("distributed")
    sw = load_spec(_spec(tmp_path, n=2))
    local, dask = _fly("local", sw.runs, 1), _fly("dask", sw.runs, 2)
    assert {k: v["digest"] for k, v in dask.items()} == {k: v["digest"] for k, v in local.items()}


def test_a_run_that_raises_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    import hil.rig.lockstep as lockstep
    from hil.tools.sweep.runner import run_one

    sw = load_spec(_spec(tmp_path, n=2))
    bad = sw.runs[1].run_id

    orig = lockstep.fly

    def fly(cfg, flight, est, **kw):
        if cfg["sim"]["robot_seed"] == sw.runs[1].params["sim.robot_seed"] and \
                cfg["controller"]["kind"] == sw.runs[1].params["controller.kind"]:
            raise FloatingPointError("boom")
        return orig(cfg, flight, est, **kw)

    monkeypatch.setattr(lockstep, "fly", fly)  # run_one imports it at call time
    rows = {r.run_id: run_one(r) for r in sw.runs}
    assert len(rows) == len(sw.runs)
    assert rows[bad]["error"] == "FloatingPointError: boom"
    assert all(r["error"] is None for k, r in rows.items() if k != bad)
    cells = summary.summarize(sw, rows)
    assert sum(c["errors"] for c in cells) == 1


# ---- kill and resume ---------------------------------------------------------------
def _cli(spec: Path, out: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hil.cli.sweep", str(spec), "--out",
                             str(out), "--workers", "2", "--quiet", *extra], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


@pytest.mark.rt
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_killed_halfway_resume_finishes_it_and_the_table_is_the_same(tmp_path, sig):
    spec = _spec(tmp_path, dur=6.0, n=30)  # 60 runs
    ref = _cli(spec, tmp_path / "ref")
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    want = json.loads((tmp_path / "ref" / "summary.json").read_text())["cells"]

    out = tmp_path / "cut"
    p = _cli(spec, out)
    deadline = time.monotonic() + 300
    while _lines(out / "runs.jsonl") < 10 and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.01)
    if p.poll() is not None:
        pytest.skip("the sweep finished before it could be interrupted")
    workers = _children(p.pid)
    assert workers, "the local engine's workers are not running"
    p.send_signal(sig)
    rc = p.wait(timeout=60)
    deadline = time.monotonic() + 10
    while (alive := [w for w in workers if process_alive(w)]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive, f"worker processes {alive} outlived the sweep"
    assert rc == (130 if sig == signal.SIGINT else -signal.SIGKILL), p.stderr.read()
    first, _ = read_rows(out / "runs.jsonl")
    assert 10 <= len(first) < 60
    res = _cli(spec, out, "--resume")
    assert res.wait(timeout=600) == 0, res.stderr.read()
    lines = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    ids = [r["run_id"] for r in lines]
    assert len(ids) == len(set(ids)) == 60  # nothing recorded was flown again
    got = json.loads((out / "summary.json").read_text())
    assert got["complete"] and got["cells"] == want


def test_plot_writes_the_error_curves_and_the_distributions(tmp_path):
    pytest.importorskip("matplotlib")
    text = ('[sweep]\nflights = ["hover"]\n[grid]\n"vicon.latency_s" = [0.002, 0.004]\n'
            '[zip]\n"sim.seed" = [1, 2, 3]\n"sim.robot_seed" = [1, 2, 3]\n')
    sw = load_spec(_spec(tmp_path, text))
    rows = {r.run_id: {"run_id": r.run_id, "error": None, "cutoff": None,
                       "rms_cm": {"x": 0.01 * i, "y": 0.02, "z": 0.03}, "max_err_cm": 0.1}
            for i, r in enumerate(sw.runs)}
    paths = summary.plot(sw, summary.summarize(sw, rows), tmp_path, rows)
    assert sorted(Path(p).name for p in paths) == ["distributions.png", "vicon_latency_s.png"]
    assert all(Path(p).stat().st_size > 1000 for p in paths)

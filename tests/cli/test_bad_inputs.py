"""Bad input to hil-sim gives one line naming what is wrong and exit 2: no traceback, no
truncation, no attempt to allocate what a number asks for (issue #16's cases)."""

from __future__ import annotations

import pytest

from hil.cli.sim import main

BAD = [
    (["--set", "sim.seed=1.5"], "sim.seed"),  # an int key never truncates a float
    (["--set", "vicon.occlusion_frames=2.5"], "vicon.occlusion_frames"),
    (["--set", "vicon.occlusion_frames=0"], "vicon.occlusion_frames"),
    (["--set", "robot.mass_kg=1e308"], "robot.mass_kg"),
    (["--set", "safety.stale_pose_s=nan"], "safety.stale_pose_s"),
    (["--set", "safety.stale_pose_s=-1"], "safety.stale_pose_s"),
    (["--set", "dac.ring_slots=0"], "dac.ring_slots"),
    (["--set", "dac.ring_slots=10000000000"], "dac.ring_slots"),
    (["--set", "vicon.frame_window=0"], "vicon.frame_window"),
    (["--set", "vicon.block_size=70000"], "vicon.block_size"),
    (["--set", "mavlink.telemetry_hz=0"], "mavlink.telemetry_hz"),
    (["--set", "mavlink.heartbeat_hz=-1"], "mavlink.heartbeat_hz"),
    (["--set", "sim.robot_seed=-3"], "sim.robot_seed"),
    (["--duration", "inf"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "1e12"], "max_flight_s"),  # 2.7 EiB of log it used to try
    (["--duration", "0"], "--duration"),
    (["--duration", "-1"], "--duration"),
]


@pytest.mark.parametrize("args, names", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2(args, names, capsys):
    rc = main(["--flight", "hover", "--estimates", "none", "--quiet", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert names in err and err.count("\n") == 0 and "Traceback" not in err, err


@pytest.mark.parametrize("args, says", [
    (["--inject", "stall@0.2:ticks=9000"], "after the flight's end"),  # used to exit 0 at 0.2 s
    (["--inject", "teleport@5"], "never fire"),
    (["--json", "/"], "is a directory"),  # used to fly, then raise IsADirectoryError
    (["--log", "/no/such/dir/x.npy"], "does not exist"),
])
def test_what_cannot_work_is_refused_before_the_flight(args, says, capsys):
    rc = main(["--flight", "hover", "--estimates", "none", "--quiet", "--duration", "1", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and says in err and err.count("\n") == 0, err


def test_an_unexpected_error_is_one_line_and_exit_3(monkeypatch, capsys):
    """The guard every hil-* command wears: an internal error is exit 3 and one line
    pointing at HIL_DEBUG, never a traceback; with HIL_DEBUG=1 the exception surfaces."""
    import hil.cli.sim as sim

    def boom(*a, **k):
        raise ZeroDivisionError("float division by zero\nsecond line")

    monkeypatch.setattr(sim, "load_config", boom)
    monkeypatch.delenv("HIL_DEBUG", raising=False)
    assert sim.main(["--flight", "hover"]) == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ZeroDivisionError" in err and "HIL_DEBUG=1" in err
    monkeypatch.setenv("HIL_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        sim.main(["--flight", "hover"])


def test_every_command_wears_the_guard():
    import importlib

    for mod in ("bench", "log", "replay", "run", "sim", "sweep", "vicon"):
        main_fn = importlib.import_module(f"hil.cli.{mod}").main
        assert hasattr(main_fn, "__wrapped__"), f"hil.cli.{mod}.main is not guarded"


def test_an_empty_log_file_and_a_bad_allowlist_are_bad_input(tmp_path, capsys):
    from hil.cli.log import main as log_main

    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    assert log_main(["info", str(empty)]) == 2  # was an EOFError traceback
    assert capsys.readouterr().err.count("\n") == 1
    assert main(["--flight", "hover", "--set", 'vicon.allowlist="not-an-ip"']) == 2
    assert "vicon.allowlist" in capsys.readouterr().err

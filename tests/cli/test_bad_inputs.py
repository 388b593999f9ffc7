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

"""Issue #16's acceptance table: bad inputs to every shipped command that reads them
(hil-sim, hil-run before it flies, hil-log, hil-replay, hil-vicon, hil-sweep), each
answered with exit 2 and exactly one line on stderr, naming what is wrong, with no
traceback, nothing flown and no file or shared memory left behind.

A case is (command, argv, text the line must hold). ``{d}`` in an argument is the
directory of bad files built once per module (:func:`files`).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.runtime.flightlog import LOG_N
from tests.support import corrupt_logs

Case = tuple[str, list[str], str]
FLY = ["--flight", "hover", "--estimates", "none", "--quiet", "--duration", "1"]

# ---------------------------------------------------------------- hil-sim
SIM_SET = [  # --set KEY=VALUE -> the key named in the line
    ("sim.seed=1.5", "sim.seed"), ("sim.seed=-1", "sim.seed"),
    # one line each: a newline once hid the line after it, and the value it refused
    ("sim.seed=1\nsim.dt_s=0", "one line"), ("sim.seed=1\x00", "one line"),
    ("sim.seed=1\rx", "one line"),
    ('recorder.on_failure="explode"', "recorder.on_failure"),
    ('recorder.directory=""', "recorder.directory"), ("recorder.fsync=2", "recorder.fsync"),
    ("faults.stall_s=0", "faults.stall_s"), ("faults.flyaway_s=-1", "faults.flyaway_s"),
    ("faults.driver_error_code=0", "faults.driver_error_code"),
    ("faults.teleport_offset_m=[0.0, 0.0, 11.0]", "faults.teleport_offset_m[2]"),
    ("safety.max_flight_s=0", "safety.max_flight_s"),
    ("vicon.rate_hz=1e9", "vicon.rate_hz"), ("sim.robot_seed=-3", "sim.robot_seed"),
    ('sim.seed="1"', "sim.seed"), ("sim.seed=[1]", "sim.seed"), ("sim=1", "sim"),
    ("sim.dt_s=0", "sim.dt_s"), ("sim.dt_s=nan", "sim.dt_s"),
    ('sim.actuators="both"', "sim.actuators"), ('sim.start="mid-air"', "sim.start"),
    ('robot.name=""', "robot.name"), ("robot.mass_kg=1e308", "robot.mass_kg"),
    ("robot.mass_kg=-1.0", "robot.mass_kg"), ("robot.inertia_kg_m2=[1e-9, 0.0, 1e-9]",
                                              "robot.inertia_kg_m2[1]"),
    ("robot.inertia_kg_m2=[1e-9, 1e-9]", "robot.inertia_kg_m2"),
    ("robot.torque_max_N_m=[1e-6, 1e-6, inf]", "robot.torque_max_N_m[2]"),
    ("robot.unknowns.eps_x_rad=3.0", "robot.unknowns.eps_x_rad"),
    ("robot.unknowns_draw.torque_offset_frac=[0.3, 0.1]",
     "robot.unknowns_draw.torque_offset_frac"),
    ("robot.unknowns_draw.torque_offset_frac=[-0.1, 0.3]",
     "robot.unknowns_draw.torque_offset_frac[0]"),
    ("plant.flap_thrust_ripple=-2.0", "plant.flap_thrust_ripple"),
    ("plant.flap_freq_hz=6000.0", "plant.flap_freq_hz"),
    ("plant.ground=1", "plant.ground"),
    ('vicon.bind="nowhere"', "vicon.bind"), ("vicon.port=70000", "vicon.port"),
    ('vicon.allowlist="not-an-ip"', "vicon.allowlist"), ('vicon.allowlist=""', "vicon.allowlist"),
    ('vicon.object=""', "vicon.object"), ('vicon.object="' + "x" * 25 + '"', "vicon.object"),
    ("vicon.occlusion_frames=0", "vicon.occlusion_frames"),
    ("vicon.occlusion_frames=2.5", "vicon.occlusion_frames"),
    ("vicon.frame_window=0", "vicon.frame_window"), ("vicon.block_size=70000", "vicon.block_size"),
    ("vicon.buffer_size=100", "vicon.buffer_size"), ("vicon.loss=1.5", "vicon.loss"),
    ("vicon.latency_s=-0.001", "vicon.latency_s"), ("vicon.n_slots=3", "vicon.n_slots"),
    ("vicon.rate_hz=0", "vicon.rate_hz"),
    ("estimator.pos_cutoff_hz=0", "estimator.pos_cutoff_hz"),
    ('controller.kind="pid"', "controller.kind"),
    ("controller.single_loop.lambda3=1e6", "controller.single_loop.lambda3"),
    ("controller.single_loop.K_tau=[1.0, 0.0, 0.0]", "controller.single_loop.K_tau[0]"),
    ("adaptation.Upsilon=[-1.0, 0.0, 0.0]", "adaptation.Upsilon[0]"),
    ("safety.stale_pose_s=nan", "safety.stale_pose_s"),
    ("safety.stale_pose_s=-1", "safety.stale_pose_s"),
    ("safety.volume_min_m=[0.2, -0.15, -0.02]", "safety.volume_min_m[0]"),
    ('safety.actuator_sat_flags=["rail", "nope"]', "safety.actuator_sat_flags[1]"),
    ("safety.max_flight_s=1e9", "safety.max_flight_s"),
    ("limits.tilt_max_rad=1.2", "limits.tilt_max_rad"),
    ("faults.flood_rate_hz=1e300", "faults.flood_rate_hz"),
    ("drive.flap_freq_hz=5.0", "drive.flap_freq_hz"),
    ('drive.update="sometimes"', "drive.update"),
    ("amplifier.watchdog_timeout_s=0", "amplifier.watchdog_timeout_s"),
    ("dac.ring_slots=0", "dac.ring_slots"), ("dac.ring_slots=10000000000", "dac.ring_slots"),
    ("dac.ring_slots=16", "dac.ring_slots"), ("dac.range_V=[3.0, 0.0]", "dac.range_V"),
    ('dac.backend="nope"', "nope"), ("dac.max_rate_hz=100.0", "dac.max_rate_hz"),
    ("executive.cpus=[-1]", "executive.cpus[0]"), ("executive.cpus=[99999]", "executive.cpus[0]"),
    ("executive.fifo_priority=100", "executive.fifo_priority"),
    ('executive.strategy="fast"', "executive.strategy"),
    ("can.bitrate=0", "can.bitrate"), ("can.max_seq_gap=16", "can.max_seq_gap"),
    ("mavlink.telemetry_hz=0", "mavlink.telemetry_hz"),
    ("mavlink.heartbeat_hz=-1", "mavlink.heartbeat_hz"), ("mavlink.sysid=0", "mavlink.sysid"),
    ("recorder.ring_rows=10", "recorder.ring_rows"), ("recorder.flush_s=0", "recorder.flush_s"),
    ("vicon.latncy_s=0.008", "vicon.latncy_s"), ("nosuch.key=1", "nosuch"),
    ("sim=1", "sim"), ("no-equals-sign", "no-equals-sign"),
]
SIM: list[Case] = [("hil-sim", ["--set", s], says) for s, says in SIM_SET] + [
    ("hil-sim", ["--duration", "inf"], "--duration"),
    ("hil-sim", ["--duration", "nan"], "--duration"),
    ("hil-sim", ["--duration", "1e12"], "max_flight_s"),
    ("hil-sim", ["--duration", "60.5"], "max_flight_s"),  # not even a second past it
    ("hil-sim", ["--duration", "-1"], "--duration"),
    ("hil-sim", ["--duration", "soon"], "--duration"),
    ("hil-sim", ["--seed", "x"], "--seed"),
    ("hil-sim", ["--seed", "-5"], "sim.seed"),
    ("hil-sim", ["--controller", "pid"], "--controller"),
    ("hil-sim", ["--dac", "nope"], "--dac"),
    ("hil-sim", ["--no-such-flag"], "--no-such-flag"),
    ("hil-sim", ["--seeds", "0", "--table1"], "--seeds"),
    ("hil-sim", ["--flight", "nope"], "unknown flight"),
    ("hil-sim", ["--flight", "{d}/missing.toml"], "not found"),
    ("hil-sim", ["--flight", "{d}/flight_binary.toml"], "not UTF-8"),
    ("hil-sim", ["--flight", "{d}/flight_not_toml.toml"], "not valid TOML"),
    ("hil-sim", ["--flight", "{d}/flight_unknown_key.toml"], "speed_m_s"),
    ("hil-sim", ["--flight", "{d}/flight_1e9_hover.toml"], "hover_before_s"),
    ("hil-sim", ["--flight", "{d}/flight_1ns.toml"], "segment_times_s[0]"),
    ("hil-sim", ["--flight", "{d}/flight_outside.toml"], "waypoints_m[1]"),
    ("hil-sim", ["--flight", "{d}/flight_infeasible.toml"], "infeasible"),
    ("hil-sim", ["--flight", "{d}/flight_many.toml"], "waypoints_m"),
    ("hil-sim", ["--config", "{d}/missing.toml"], "not found"),
    ("hil-sim", ["--config", "{d}/cfg_binary.toml"], "not UTF-8"),
    ("hil-sim", ["--config", "{d}/cfg_deep.toml"], "nested too deeply"),
    ("hil-sim", ["--config", "{d}/cfg_unknown.toml"], "robot.colour"),
    ("hil-sim", ["--config", "{d}/cfg_type.toml"], "sim.seed"),
    ("hil-sim", ["--config", "{d}"], "is a directory"),
    ("hil-sim", ["--estimates", "{d}/est_list.json"], "JSON object"),
    ("hil-sim", ["--estimates", "{d}/est_nan.json"], "thrust_offset_m_s2"),
    ("hil-sim", ["--estimates", "{d}/est_short.json"], "torque_offset_N_m"),
    ("hil-sim", ["--estimates", "{d}/est_binary.json"], "not valid JSON"),
    ("hil-sim", ["--estimates", "{d}"], "not a regular file"),
    ("hil-sim", ["--inject", "stall@0.2:ticks=9000"], "after the flight's end"),
    ("hil-sim", ["--inject", "teleport@5"], "never fire"),
    ("hil-sim", ["--inject", "teleport@1e300"], "never fire"),
    ("hil-sim", ["--inject", "flood@0.2:rate=1e300"], "rate"),
    ("hil-sim", ["--inject", "nope@0.2"], "nope"),
    ("hil-sim", ["--inject", "nan@soon"], "T_S"),
    ("hil-sim", ["--inject", "stall@1:ticks=2.5"], "ticks"),
    # each parameter held to its [faults] key's rule (#25 item 5)
    ("hil-sim", ["--inject", "flyaway@0.2:dur=-1"], "faults.flyaway_s"),
    ("hil-sim", ["--inject", "tilt@0.2:dur=-0.5"], "faults.tilt_s"),
    ("hil-sim", ["--inject", "flood@0.2:rate=0"], "faults.flood_rate_hz"),
    ("hil-sim", ["--inject", "flood@0.2:dur=-1"], "faults.flood_s"),
    ("hil-sim", ["--inject", "malformed@0.2:rate=-1"], "faults.malformed_rate_hz"),
    ("hil-sim", ["--inject", "malformed@0.2:dur=1e9"], "faults.malformed_s"),
    ("hil-sim", ["--inject", "flyaway@0.2:force=0,0,5"], "force[2]"),
    ("hil-sim", ["--inject", "tilt@0.2:torque=9,0,0"], "torque[0]"),
    ("hil-sim", ["--inject", "teleport@0.2:offset=0,20,0"], "offset[1]"),
    ("hil-sim", ["--inject", "driver-error@0.2:code=-1"], "faults.driver_error_code"),
    ("hil-sim", ["--inject", "driver-error@0.2:code=1.5"], "code"),
    ("hil-sim", ["--inject", "stall@0.2:dur=0"], "faults.stall_s"),
    ("hil-sim", ["--inject", "stall@0.2:dur=0.01:ticks=5"], "twice"),
    ("hil-sim", ["--inject", "flood@0.2:rate=10:rate=20"], "twice"),
    ("hil-sim", ["--inject", "teleport@0.2:offset=0,0,0:offset=0,0,0"], "twice"),
    ("hil-sim", ["--inject", "teleport@0.2", "--inject", "teleport@0.3"], "already injected"),
    ("hil-sim", ["--inject", "flood@0.2:rate=nan"], "finite"),
    ("hil-sim", ["--json", "/"], "is a directory"),
    ("hil-sim", ["--log", "/no/such/dir/x.npy"], "does not exist"),
    ("hil-sim", ["--plot", "{d}"], "is a directory"),
]

# ---------------------------------------------------------------- hil-log
_FLIPPED = list(corrupt_logs.CORRUPT).index("bit flipped in row 40")
LOG: list[Case] = [("hil-log", ["info", f"{{d}}/log_{i:02d}.npy"], "")
                   for i in range(len(corrupt_logs.CORRUPT))] + [
    ("hil-log", ["info", "{d}/missing.npy"], "missing.npy"),
    ("hil-log", ["info", "{d}"], "is a directory"),
    ("hil-log", ["export", f"{{d}}/log_{_FLIPPED:02d}.npy", "--to", "csv"], "checksum"),
    ("hil-log", ["export", "{d}/good.npy", "--to", "xls"], "--to"),
    ("hil-log", ["export", "{d}/good.npy", "--to", "csv", "--out", "{d}"], "is a directory"),
    ("hil-log", ["export", "{d}/good.npy", "--to", "csv", "--out", "{d}/good.npy"],
     "must not overwrite"),
    ("hil-log", ["info", "/dev/zero"], "character device"),
    ("hil-replay", ["/dev/zero"], "character device"),
    ("hil-sim", ["--config", "/dev/zero"], "character device"),
    ("hil-sim", ["--flight", "/dev/zero"], "character device"),
    ("hil-sim", ["--estimates", "/dev/zero"], "character device"),
    ("hil-log", ["frobnicate"], "invalid choice"),
    ("hil-log", [], "required"),
]

# ---------------------------------------------------------------- hil-replay
REPLAY: list[Case] = [
    ("hil-replay", ["{d}/missing.npz"], "not found"),
    ("hil-replay", ["{d}"], "is a directory"),
    ("hil-replay", ["{d}/rec_empty.npz"], "not a robobee-hil recording"),
    ("hil-replay", ["{d}/rec_random.npz"], "not a robobee-hil recording"),
    ("hil-replay", ["{d}/rec_truncated.npz"], "not a robobee-hil recording"),
    ("hil-replay", ["{d}/rec_flipped.npz"], "not a robobee-hil recording"),
    ("hil-replay", ["{d}/rec_no_meta.npz"], "meta"),
    ("hil-replay", ["{d}/rec_meta_list.npz"], "meta"),
    ("hil-replay", ["{d}/rec_pickle.npz"], "not a robobee-hil recording"),
    ("hil-replay", ["{d}/rec_huge_shape.npz"], "not a robobee-hil recording"),
    ("hil-replay", [], "required"),
    ("hil-replay", ["{d}/missing.npz", "--key", "{d}/no.key"], "--key"),
    ("hil-replay", ["{d}/missing.npz", "--key", "{d}/good.npy"], "--key"),
    ("hil-replay", ["{d}/missing.npz", "--key", "{d}"], "--key"),
    ("hil-replay", ["{d}/missing.npz", "--force"], "not found"),
    ("hil-replay", ["{d}/rec_empty.npz", "--force"], "not a robobee-hil recording"),
]

# ---------------------------------------------------------------- hil-vicon
VICON: list[Case] = [
    ("hil-vicon", ["stream", "--dest", "nohost"], "HOST:PORT"),
    ("hil-vicon", ["stream", "--dest", "127.0.0.1:0"], "1..65535"),
    ("hil-vicon", ["stream", "--dest", "127.0.0.1:99999"], "1..65535"),
    ("hil-vicon", ["stream", "--dest", "no.such.host.invalid:51001"], "cannot resolve"),
    ("hil-vicon", ["stream", "--dest", "224.0.0.1:51001"], "unicast"),
    ("hil-vicon", ["stream", "--rate", "0"], "--rate"),
    ("hil-vicon", ["stream", "--rate", "nan"], "--rate"),
    ("hil-vicon", ["stream", "--block-size", "70000"], "--block-size"),
    ("hil-vicon", ["stream", "--block-size", "10"], "block_size"),
    ("hil-vicon", ["stream", "--object", ""], "object name"),
    ("hil-vicon", ["stream", "--object", "x" * 24], "at most 23 bytes"),
    ("hil-vicon", ["stream", "--loss", "2"], "probability"),
    ("hil-vicon", ["stream", "--duration", "0"], "--duration"),
    ("hil-vicon", ["stream", "--bind", "8.8.8.8", "--duration", "0.01"], "error"),
    ("hil-vicon", ["listen", "--port", "70000"], "port"),
    ("hil-vicon", ["listen", "--count", "0"], "--count"),
    ("hil-vicon", ["listen", "--bind", "not-an-ip", "--timeout", "0"], "error"),
    ("hil-vicon", ["listen", "--allow", "not-an-ip", "--timeout", "0"], "not-an-ip"),
    ("hil-vicon", ["listen", "--pos-bound-m", "0"], "--pos-bound-m"),
    ("hil-vicon", ["dance"], "invalid choice"),
]

# ---------------------------------------------------------------- hil-sweep
SWEEP: list[Case] = [
    ("hil-sweep", ["{d}/missing.toml"], "no such spec file"),
    ("hil-sweep", ["{d}"], "spec"),
    ("hil-sweep", ["{d}/cfg_binary.toml"], "not UTF-8"),
    ("hil-sweep", ["{d}/sweep_unknown.toml"], "robot.nope"),
    ("hil-sweep", ["{d}/sweep_range.toml"], "vicon.loss"),
    ("hil-sweep", ["{d}/sweep_cross.toml"], "dac.ring_slots"),
    ("hil-sweep", ["{d}/sweep_types.toml"], "duration_s"),
    ("hil-sweep", ["{d}/sweep_not_table.toml"], "sweep"),
    ("hil-sweep", ["{d}/sweep_ok.toml", "--workers", "0", "--dry-run"], "--workers"),
    ("hil-sweep", ["{d}/sweep_ok.toml", "--set", "sim.seed=1.5"], "sim.seed"),
    ("hil-sweep", ["{d}/sweep_ok.toml", "--scheduler", "tcp://x:1"], "--scheduler"),
    ("hil-sweep", ["{d}/sweep_ok.toml", "--engine", "spark"], "--engine"),
    ("hil-sweep", ["{d}/sweep_name_up.toml", "--dry-run"], "sweep.name"),
    ("hil-sweep", ["{d}/sweep_name_abs.toml", "--dry-run"], "sweep.name"),
    ("hil-sweep", ["{d}/sweep_inf.toml", "--dry-run"], "must be finite"),
    ("hil-sweep", ["{d}/sweep_nan_dist.toml", "--dry-run"], "finite numbers"),
    ("hil-sweep", ["{d}/sweep_neg_sd.toml", "--dry-run"], "sd >= 0"),
    ("hil-sweep", ["{d}/sweep_nan_flight.toml", "--dry-run"], "finite"),
    ("hil-sweep", ["{d}/sweep_too_big.toml", "--dry-run"], "at most 20000"),
    ("hil-sweep", ["{d}/sweep_ok.toml", "--set", "sim.seed=1\nsim.dt_s=0"], "one line"),
]

# ---------------------------------------------------------------- hil-run (never flies)
RUN: list[Case] = [
    ("hil-run", ["--flight", "hover", "--set", "dac.ring_slots=10000000000"], "dac.ring_slots"),
    ("hil-run", ["--flight", "hover", "--set", 'dac.backend="nope"'], "nope"),
    ("hil-run", ["--flight", "hover", "--set", "vicon.occlusion_frames=0"],
     "vicon.occlusion_frames"),
    ("hil-run", ["--flight", "hover", "--duration", "inf"], "--duration"),
    ("hil-run", ["--flight", "hover", "--duration", "61"], "max_flight_s"),
    ("hil-run", ["--flight", "hover", "--inject", "flyaway@1:dur=-1"], "flyaway_s"),
    ("hil-run", ["--flight", "hover", "--inject", "tilt@1:dur=1:dur=2"], "twice"),
    ("hil-run", ["--flight", "nope"], "unknown flight"),
    ("hil-run", ["--flight", "{d}/flight_1ns.toml"], "segment_times_s[0]"),
    ("hil-run", ["--flight", "hover", "--estimates", "{d}/est_nan.json"], "thrust_offset"),
    ("hil-run", ["--flight", "hover", "--inject", "stall@4.5:ticks=9000"], "after the flight"),
    ("hil-run", ["--flight", "hover", "--inject", "teleport@7"], "never fire"),
    ("hil-run", ["--flight", "hover", "--inject", "flood@1:rate=1e300"], "rate"),
    ("hil-run", ["--flight", "hover", "--json", "{d}"], "is a directory"),
    ("hil-run", ["--flight", "hover", "--log", "/no/such/dir/x.npz"], "does not exist"),
    ("hil-run", ["--flight", "hover", "--world-report", "{d}"], "is a directory"),
    ("hil-run", ["--flight", "hover", "--log-key", "{d}/no.key"], "--log-key"),
    ("hil-run", ["--flight", "hover", "--log", "{d}/r.npz", "--log-key", "{d}/no.key"],
     "--log-key"),
    ("hil-run", ["--flight", "hover", "--log", "{d}/r.npz", "--log-key", "{d}/good.npy"],
     "--log-key"),
    ("hil-run", ["--config", "{d}/cfg_binary.toml"], "not UTF-8"),
    ("hil-run", ["--dac", "nope"], "--dac"),
    ("hil-run", ["--world", "moon"], "--world"),
    ("hil-run", ["--flight", "hover", "--world", "lockstep"], "hil-sim --flight hover"),
    ("hil-run", ["--world", "lockstep", "--dac", "null"], "no output the lockstep world"),
    ("hil-run", ["--mavlink", "garbage"], "--mavlink"),
    ("hil-run", ["--mavlink", ""], "--mavlink"),
    ("hil-run", ["--log-dir", "{d}/good.npy"], "is a file, not a folder"),
    ("hil-run", ["--mavlink-key", "{d}/no.key"], "--mavlink-key"),
    ("hil-run", ["--log-dir", "{d}/new/logs", "--mavlink-key", "{d}/no.key"], "--mavlink-key"),
    ("hil-run", ["--mavlink-key", "{d}"], "--mavlink-key"),
    ("hil-run", ["--flight", "hover", "--estimates", "{d}"], "estimates"),
    ("hil-run", ["--flight", "hover", "--set", "sim.seed=1\nsim.dt_s=0"], "one line"),
    ("hil-run", ["--log-dir", "/proc/no/such"], "--log-dir"),
    ("hil-run", ["--set", 'mavlink.params_file="{d}"'], "is a directory"),
    ("hil-run", ["--mavlink", "udpout:127.0.0.1:99999"], "port"),
    ("hil-run", ["--mavlink", "udpout:127.0.0.1:0"], "port"),
    ("hil-run", ["--mavlink", "udpout:no.such.host.invalid:14550"], "resolve"),
    ("hil-run", ["--mavlink", "udpin:1.2.3.4.5:14550"], "resolve"),
    ("hil-run", ["--mavlink", "tcp:127.0.0.1"], "--mavlink"),
    ("hil-run", ["--mavlink", "/dev/ttyNOPE"], "--mavlink"),
    ("hil-run", ["--mavlink", "udpout:127.0.0.1:14550", "--mavlink-key", "{d}/missing.key"],
     "missing.key"),
]

# ---------------------------------------------------------------- hil-bench
BENCH: list[Case] = [
    ("hil-bench", ["--json", "{d}"], "is a directory"),
    ("hil-bench", ["--skip", "nope"], "--skip"),
    ("hil-bench", ["--channel", "up"], "--channel"),
    ("hil-bench", ["--io-loopback", "--set", "sim.seed=1.5"], "sim.seed"),
    ("hil-bench", ["--io-loopback", "--set", "sim.seed=1\nsim.dt_s=0"], "one line"),
    ("hil-bench", ["--io-loopback", "--config", "{d}/missing.toml"], "missing.toml"),
    ("hil-bench", ["--io-loopback", "--config", "{d}/cfg_binary.toml"], "not UTF-8"),
    ("hil-bench", ["--io-loopback", "--set", 'dac.backend="nope"'], "nope"),
    ("hil-bench", ["--io-loopback", "--json", "{d}"], "is a directory"),
]

MAINS = {"hil-sim": "sim", "hil-log": "log", "hil-replay": "replay", "hil-vicon": "vicon",
         "hil-sweep": "sweep", "hil-bench": "bench"}
OFFLINE = SIM + LOG + REPLAY + VICON + SWEEP + BENCH


def _write_files(d: Path) -> None:
    """Every bad file the table names, written once."""
    (d / "flight_binary.toml").write_bytes(b"\xff\xfe\x00\x01 waypoints")
    (d / "flight_not_toml.toml").write_text("waypoints_m = [[0, 0, 0.1]\n")
    good = ("waypoints_m = [[0.0, 0.0, 0.10], [0.05, 0.0, 0.10]]\nsegment_times_s = [1.0]\n"
            "hover_before_s = 0.5\nhover_after_s = 0.5\n")
    (d / "flight_unknown_key.toml").write_text(good + "speed_m_s = 1.0\n")
    (d / "flight_1e9_hover.toml").write_text(good.replace("hover_before_s = 0.5",
                                                          "hover_before_s = 1e9"))
    (d / "flight_1ns.toml").write_text(good.replace("[1.0]", "[1e-9]"))
    (d / "flight_outside.toml").write_text(good.replace("[0.05, 0.0, 0.10]", "[0.5, 0.0, 0.10]"))
    (d / "flight_infeasible.toml").write_text(good.replace("[1.0]", "[0.002]"))
    many = ", ".join(["[0.0, 0.0, 0.1]"] * 300)
    (d / "flight_many.toml").write_text(f"waypoints_m = [{many}]\nsegment_times_s = [1.0]\n"
                                        "hover_before_s = 0.5\nhover_after_s = 0.5\n")
    (d / "cfg_binary.toml").write_bytes(b"\x00\xff\xfe garbage")
    (d / "cfg_deep.toml").write_text("x = " + "[" * 4000 + "]" * 4000 + "\n")
    (d / "cfg_unknown.toml").write_text("[robot]\ncolour = \"red\"\n")
    (d / "cfg_type.toml").write_text("[sim]\nseed = \"one\"\n")
    est = {"thrust_offset_m_s2": 0.3, "eps_x_rad": 0.0, "eps_y_rad": 0.0,
           "torque_offset_N_m": [0.0, 0.0, 0.0]}
    (d / "est_list.json").write_text("[]")
    (d / "est_nan.json").write_text(json.dumps({"robobee-1": {**est, "thrust_offset_m_s2":
                                                              float("nan")}}))
    (d / "est_short.json").write_text(json.dumps({"robobee-1": {**est,
                                                                "torque_offset_N_m": [0.0]}}))
    (d / "est_binary.json").write_bytes(b"\xff\xfe{")
    good_log = corrupt_logs.write_good(d / "good.npy").read_bytes()
    for i, make in enumerate(corrupt_logs.CORRUPT.values()):
        (d / f"log_{i:02d}.npy").write_bytes(make(good_log))
    _write_recordings(d)
    sweep = '[sweep]\nname = "t"\nflights = ["hover"]\nduration_s = 1.0\n'
    (d / "sweep_ok.toml").write_text(sweep)
    one = '[sweep]\nflights = ["hover"]\n'
    (d / "sweep_name_up.toml").write_text('[sweep]\nname = "../up"\nflights = ["hover"]\n')
    (d / "sweep_name_abs.toml").write_text('[sweep]\nname = "/etc/x"\nflights = ["hover"]\n')
    (d / "sweep_inf.toml").write_text(one + '[grid]\n"vicon.latency_s" = { from = 0.002, '
                                      'to = inf, step = 0.002 }\n')
    (d / "sweep_nan_dist.toml").write_text(one + '[random]\n"vicon.latency_s" = { uniform '
                                           '= [nan, 0.01] }\n')
    (d / "sweep_neg_sd.toml").write_text(one + '[random]\n"vicon.latency_s" = { normal = '
                                         '[0.004, -1.0] }\n')
    (d / "flight_nan.toml").write_text(good.replace("[0.05, 0.0, 0.10]", "[0.05, 0.0, nan]"))
    (d / "sweep_nan_flight.toml").write_text(f'[sweep]\nflights = ["{d}/flight_nan.toml"]\n')
    (d / "sweep_too_big.toml").write_text(one + '[grid]\n"sim.seed" = { from = 1, to = '
                                          '20001 }\n')
    (d / "sweep_unknown.toml").write_text(sweep + '[grid]\n"robot.nope" = [1]\n')
    (d / "sweep_range.toml").write_text(sweep + '[grid]\n"vicon.loss" = [0.1, 1.5]\n')
    (d / "sweep_cross.toml").write_text(sweep + '[grid]\n"dac.ring_slots" = [8, 1024]\n')
    (d / "sweep_types.toml").write_text(sweep.replace("duration_s = 1.0", 'duration_s = "x"'))
    (d / "sweep_not_table.toml").write_text("sweep = 3\n")


def _write_recordings(d: Path) -> None:
    rows = np.zeros((10, LOG_N))
    meta = np.frombuffer(b'{"format": "x"}', np.uint8)
    arrays = {"rows": rows, "rec_tick": np.zeros(0, np.int64), "rec_len": np.zeros(0, np.int64),
              "rec_bytes": np.zeros((0, 1), np.uint8), "events": np.zeros((0, 4), np.int64)}
    (d / "rec_empty.npz").write_bytes(b"")
    (d / "rec_random.npz").write_bytes(np.random.default_rng(7).bytes(5000))
    np.savez(d / "rec_ok.npz", meta=meta, **arrays)
    ok = (d / "rec_ok.npz").read_bytes()
    (d / "rec_truncated.npz").write_bytes(ok[: len(ok) // 2])
    flipped = bytearray(ok)
    flipped[len(ok) // 3] ^= 0x10  # inside a member: its CRC-32 no longer matches
    (d / "rec_flipped.npz").write_bytes(bytes(flipped))
    np.savez(d / "rec_no_meta.npz", **arrays)
    np.savez(d / "rec_meta_list.npz", meta=np.frombuffer(b"[1, 2]", np.uint8), **arrays)
    np.savez(d / "rec_pickle.npz", meta=np.array([{"a": 1}], dtype=object), **arrays)
    # a member whose header claims 10^12 rows in a few bytes: must not be allocated
    with zipfile.ZipFile(d / "rec_huge_shape.npz", "w") as z:
        hdr = (b"{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, "
               + str(LOG_N).encode() + b"), }")
        hdr = hdr.ljust(118) + b"\n"
        z.writestr("rows.npy", b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr
                   + bytes(64))
        z.writestr("meta.npy", (d / "rec_ok.npz").read_bytes()[:0] or b"")


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bad")
    _write_files(d)
    return d


def _argv(argv: list[str], d: Path) -> list[str]:
    return [a.replace("{d}", str(d)) for a in argv]


def _call(main: Callable[[list[str]], int], argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's --help / one-line error path
        return int(exc.code or 0)


@pytest.fixture
def shm_made(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The shared-memory segments this process creates while the test runs (another run
    on the machine has its own: a listing of /dev/shm would count them too)."""
    from multiprocessing import shared_memory

    made: list[str] = []
    real = shared_memory.SharedMemory.__init__

    def init(self, name=None, create=False, size=0, *args, **kwargs):
        real(self, name, create, size, *args, **kwargs)
        if create:
            made.append(self.name)

    monkeypatch.setattr(shared_memory.SharedMemory, "__init__", init)
    return made


def _left_behind(made: list[str]) -> list[str]:
    return [n for n in made if os.path.exists(os.path.join("/dev/shm", n.lstrip("/")))]


def _check(cmd: str, rc: int, err: str, says: str) -> None:
    assert rc == 2, f"{cmd}: exit {rc}: {err}"
    lines = err.splitlines()
    assert len(lines) == 1, f"{cmd}: {len(lines)} lines on stderr: {err!r}"
    assert "Traceback" not in err and "internal error" not in err, err
    assert lines[0].startswith(cmd), err
    assert says in lines[0], f"{says!r} not in {lines[0]!r}"


def test_the_table_has_at_least_300_cases() -> None:
    assert len(OFFLINE) + len(RUN) >= 300, len(OFFLINE) + len(RUN)


@pytest.mark.rt  # hil-run's main is in the table (refused before it flies, but its main)
@pytest.mark.parametrize("cmd, argv, says", OFFLINE,
                         ids=[f"{c} {' '.join(a)}"[:90] for c, a, _ in OFFLINE])
def test_bad_input_is_one_line_and_exit_2(files: Path, capsys: pytest.CaptureFixture[str],
                                          tmp_path: Path, cmd: str, argv: list[str],
                                          says: str) -> None:
    import importlib

    command = importlib.import_module(f"hil.cli.{MAINS[cmd]}").main
    extra = FLY if cmd == "hil-sim" and argv[:1] != ["--flight"] else (
        ["--estimates", "none", "--quiet"] if cmd == "hil-sim" else [])
    if cmd == "hil-sweep":
        extra = ["--out", str(tmp_path / "out"), "--quiet"]
    before = set(os.listdir(tmp_path))
    rc = _call(command, [*extra, *_argv(argv, files)])  # the case last: it wins
    _check(cmd, rc, capsys.readouterr().err, says)
    assert set(os.listdir(tmp_path)) == before, "a refused command wrote a file"


@pytest.mark.rt  # hil.cli.run.main: none of these fly, but the rule is by name
@pytest.mark.parametrize("cmd, argv, says", RUN, ids=[" ".join(a)[:90] for _, a, _ in RUN])
def test_hil_run_refuses_before_it_flies(files: Path, capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path, cmd: str, argv: list[str],
                                         says: str, shm_made: list[str]) -> None:
    from hil.cli import run as hil_run

    tmp_before, cwd_before = set(os.listdir(tmp_path)), set(os.listdir("."))
    rc = _call(hil_run.main, [*_argv(argv, files), "--quiet", "--estimates", "none"]
               if "--estimates" not in argv else [*_argv(argv, files), "--quiet"])
    _check(cmd, rc, capsys.readouterr().err, says)
    assert not _left_behind(shm_made), "shared memory left behind"
    assert set(os.listdir(tmp_path)) == tmp_before
    # a refused daemon start makes no log folder (the shipped "flights" in the cwd)
    assert set(os.listdir(".")) == cwd_before, set(os.listdir(".")) - cwd_before


@pytest.mark.rt
def test_hil_run_with_the_vicon_port_in_use_is_one_line(capsys: pytest.CaptureFixture[str],
                                                        shm_made: list[str]) -> None:
    """Issue #16: a Vicon port already in use was an OSError traceback (later exit 3),
    with shared memory leaked; it is bad input, refused before the world starts."""
    import socket

    from hil.cli import run as hil_run

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        rc = _call(hil_run.main, ["--flight", "hover", "--estimates", "none", "--quiet",
                                  "--set", f"vicon.port={port}",
                                  "--set", "executive.preflight_s=0.0"])
    _check("hil-run", rc, capsys.readouterr().err, "Address already in use")
    assert shm_made, "the driver's segment should have been made (and then removed)"
    assert not _left_behind(shm_made), "shared memory left behind"


@pytest.mark.rt
def test_the_daemon_with_the_vicon_port_in_use_is_one_line(capsys: pytest.CaptureFixture[str],
                                                          shm_made: list[str]) -> None:
    """The daemon's version: a rig that failed to configure was closed as if it had
    come up (an internal error, exit 3, over the one-line refusal)."""
    import socket

    from hil.cli import run as hil_run

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        rc = _call(hil_run.main, ["--quiet", "--mavlink", "udpout:127.0.0.1:9",
                                  "--set", f"vicon.port={port}"])
    _check("hil-run", rc, capsys.readouterr().err, "Address already in use")
    assert not _left_behind(shm_made), "shared memory left behind"

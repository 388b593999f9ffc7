"""Rig configuration: shipped TOML defaults, user overlays, and validation.

The shipped ``configs/default.toml`` is the schema and the only source of defaults:
a user file or a ``--set`` override may only touch keys that exist there, with a
value of the same type. Physical sanity (positive mass, non-zero inertia, ...) is
checked by the rules below so that a bad rig file fails with one line naming the key.

Consumers read the full loaded config through typed ``from_config`` constructors
using :func:`section` / :func:`require`: a missing key is a :class:`ConfigError`
naming it, never a silent fallback. Code with no caller's config (tools, tests,
a constructor argument left out) takes the shipped value with :func:`shipped`.
See docs/configuration.md.
"""

from __future__ import annotations

import functools
import ipaddress
import math
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import configs
from hil.core.files import FileRefused, read_text

DEFAULT_CONFIG = configs.path("default.toml")


class ConfigError(ValueError):
    """A configuration problem, with the dotted key it concerns."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"config key '{key}': {message}")
        self.key = key
        self.detail = message


class FileKeyError(ConfigError):
    """A bad key in a file other than a config (a flight, an estimates or a params file):
    one line naming the file and the key."""

    def __init__(self, kind: str, path: str | Path, key: str, message: str) -> None:
        where = f"key '{key}': " if key else ""  # no key: the file as a whole
        ValueError.__init__(self, f"{kind} {path}: {where}{message}")
        self.key = key
        self.detail = message
        self.path = str(path)


class Rule(NamedTuple):
    """One key's rule: ``kind`` and ``bound``, and what the key is (with its unit), which
    the error message quotes so a refused value explains itself."""

    kind: str
    bound: Any
    what: str


BIG = float(2**63 - 1)
PATH_MAX = 4096  # Linux's; a longer path cannot be opened anyway


def _r(lo: float, hi: float, what: str) -> Rule:
    """``lo <= v <= hi`` (a list: every element)."""
    return Rule("range", (float(lo), float(hi)), what)


def _gt(lo: float, hi: float, what: str) -> Rule:
    """``lo < v <= hi``: a gain, a rate, a period that must not be zero."""
    return Rule("above", (float(lo), float(hi)), what)


def _text(lo: int, hi: int, what: str) -> Rule:
    """A string of ``lo..hi`` characters without control characters."""
    return Rule("text", (lo, hi), what)


def _choice(*options: str, what: str = "") -> Rule:
    return Rule("choice", options, what)


def _bool(what: str) -> Rule:
    return Rule("bool", None, what)


# The schema: every key of configs/default.toml has a rule here (tests/core/test_config_
# schema.py holds the two to each other). The type is the shipped value's (an int key
# takes whole numbers only, a float key any finite number, a list its length), the rule
# its range, choice or format. Sizes are bounded by what a machine can hold.
_RULES: dict[str, Rule] = {
    "sim.dt_s": _r(1e-6, 1e-2, "tick period, s"),
    "sim.seed": _r(0, BIG, "noise seed"),
    "sim.robot_seed": _r(0, BIG, "seed of the per-robot unknowns"),
    "sim.actuators": _choice("wrench", "volts"),
    "sim.start": _choice("airborne", "ground"),
    "robot.name": _text(1, 64, "the robot's name, keys the estimates store"),
    "robot.mass_kg": _r(1e-7, 1.0, "kg; a robot, not a planet (1e308 divided by zero)"),
    "robot.inertia_kg_m2": _gt(0, 1.0, "principal inertias, kg m^2"),
    "robot.gravity_m_s2": _gt(0, 100.0, "m/s^2"),
    "robot.thrust_lag_per_s": _gt(0, 1e6, "first-order thrust lag, 1/s"),
    "robot.thrust_max_m_s2": _gt(0, 1000.0, "m/s^2"),
    "robot.torque_max_N_m": _gt(0, 1.0, "N m per axis"),
    "robot.unknowns_from": _choice("seed", "config"),
    "robot.unknowns.eps_x_rad": _r(-0.5, 0.5, "thrust-vector misalignment, rad"),
    "robot.unknowns.eps_y_rad": _r(-0.5, 0.5, "thrust-vector misalignment, rad"),
    "robot.unknowns.torque_offset_N_m": _r(-1.0, 1.0, "N m per axis"),
    "robot.unknowns.thrust_offset_m_s2": _r(-50.0, 50.0, "m/s^2"),
    "robot.unknowns_draw.eps_max_rad": _r(0, 0.5, "rad, drawn uniform +-"),
    "robot.unknowns_draw.torque_offset_frac": _r(0, 1.0, "[lo, hi] fraction of torque_max"),
    "robot.unknowns_draw.thrust_offset_max_m_s2": _r(0, 50.0, "m/s^2, drawn uniform +-"),
    "plant.drag_N_s_m": _r(0, 1.0, "wing drag, N s/m"),
    "plant.tether.stiffness_N_m": _r(0, 1.0, "N/m"),
    "plant.tether.weight_N": _r(0, 1e-3, "N (the robot weighs ~8e-4 N)"),
    "plant.tether.anchor_m": _r(-10.0, 10.0, "m"),
    "plant.tether.arm_m": _r(0, 0.05, "m"),
    "plant.gusts.force_rms_N": _r(0, 1e-3, "N per axis"),
    "plant.gusts.torque_rms_N_m": _r(0, 1e-5, "N m per axis"),
    "plant.truth.mass_scale": _r(0.2, 5.0, "x the nominal mass"),
    "plant.truth.inertia_scale": _r(0.2, 5.0, "x the nominal inertia, per axis"),
    "plant.truth.thrust_lag_scale": _r(0.1, 10.0, "x the nominal thrust lag rate"),
    "plant.truth.mass_draw_frac": _r(0, 0.5, "per-robot uniform +- fraction"),
    "plant.truth.inertia_draw_frac": _r(0, 0.5, "per-robot uniform +- fraction"),
    "plant.truth.thrust_lag_draw_frac": _r(0, 0.5, "per-robot uniform +- fraction"),
    "plant.drag_arm_m": _r(0, 1.0, "m above the centre of mass"),
    "plant.flap_oscillation": _bool("add the flapping oscillation of thrust and torque"),
    "plant.flap_freq_hz": _gt(0, 5000.0, "Hz"),
    "plant.flap_thrust_ripple": _r(0, 1.0, "peak ripple, a fraction of the mean thrust"),
    "plant.flap_torque_ripple_N_m": _r(0, 1.0, "N m"),
    "plant.ground": _bool("ground contact at z = 0"),
    "vicon.bind": Rule("ipv4", None, "receiver bind address"),
    "vicon.port": _r(0, 65535, "UDP port"),
    "vicon.allowlist": Rule("allowlist", None, "source IPs / CIDR networks, comma-separated"),
    "vicon.object": Rule("object", None, "Tracker object name, 1..24 bytes UTF-8, no NUL"),
    "vicon.pos_bound_m": _gt(0, 1e4, "|x|, |y|, |z| beyond this are rejected, m"),
    "vicon.frame_window": _r(1, 2**31 - 1, "FrameNumber forward window, frames"),
    "vicon.repeat_is_stale": _bool("a bit-identical repeated pose is not fresh"),
    "vicon.kernel_timestamps": _bool("SO_TIMESTAMPNS where available"),
    "vicon.buffer_size": _r(80, 65535, "receive buffer, bytes (header + one object .. a UDP "
                                       "datagram)"),
    "vicon.rate_hz": _r(1, 2000, "camera frame rate, Hz"),
    "vicon.block_size": _r(0, 65507, "Tracker Data Block Size, bytes (a UDP payload)"),
    "vicon.pos_noise_m": _r(0, 1.0, "white position noise std, m"),
    "vicon.pos_bias_m": _r(0, 1.0, "std of the per-object offset, m"),
    "vicon.rot_noise_rad": _r(0, 1.0, "orientation noise std, rad"),
    "vicon.loss": _r(0, 1, "probability"),
    "vicon.duplication": _r(0, 1, "probability"),
    "vicon.reorder": _r(0, 1, "probability"),
    "vicon.occlusion": _r(0, 1, "probability per object per frame"),
    "vicon.occlusion_frames": _r(1, 10000, "burst length, frames"),
    "vicon.occlusion_repeat": _bool("occluded: repeat the last pose"),
    "vicon.latency_s": _r(0, 0.1, "transport latency, s"),
    "vicon.jitter_s": _r(0, 0.1, "extra latency, uniform 0..jitter_s, s"),
    "vicon.n_slots": _r(2, 4096, "emulator release-queue slots"),
    "predictor.enabled": _bool("latency compensation: the laws act on the prediction"),
    "predictor.output_delay_s": _r(0, 0.05, "s, command to thrust on the voltage path"),
    "predictor.attitude_delay_scale": _r(0, 3.0, "x the derived attitude delay"),
    "predictor.position_delay_scale": _r(0, 3.0, "x the derived position delay"),
    "estimator.pos_cutoff_hz": _gt(0, 5000.0, "Hz"),
    "estimator.rot_cutoff_hz": _gt(0, 5000.0, "Hz"),
    "estimator.bridge_gaps": _bool("feed the filters the pose carried on across a gap"),
    "controller.kind": _choice("single_loop", "cascaded"),
    "controller.gamma_floor_m_s2": _gt(0, 100.0, "m/s^2"),
    # the MAVLink-tunable gains: hil.daemon.params' ranges lie within these (tested)
    "controller.cascaded.Kp": _r(0.1, 1e4, "1/s^2"),
    "controller.cascaded.Kd": _r(0.1, 1000, "1/s"),
    "controller.cascaded.K_att": _r(0.1, 1000, "1/s"),
    "controller.cascaded.tilt_max_rad": _r(0.01, 1.5, "rad"),
    "controller.single_loop.Lambda1": _r(0.1, 1000, "1/s"),
    "controller.single_loop.Lambda2": _r(0.1, 1e5, "1/s^2"),
    "controller.single_loop.K_Gamma": _r(0.1, 1000, "1/s"),
    "controller.single_loop.lambda1": _r(0.1, 1000, "1/s"),
    "controller.single_loop.lambda2": _r(0.1, 1e5, "1/s^2"),
    "controller.single_loop.lambda3": _r(0.1, 1e7, "1/s^3"),
    "controller.single_loop.K_tau": _r(0, 1e-5, "N m s"),
    "adaptation.enabled": _bool("adapt the estimates in flight"),
    "adaptation.Upsilon": _r(0, 1e6, "gains for (T_o, eps_x, eps_y)"),
    "adaptation.Psi": _r(0, 1.0, "gains for tau_o"),
    "adaptation.Delta": _r(0, 1e6, "predictor weights"),
    "adaptation.use_sigma": _bool("the paper's Sigma cross term"),
    "adaptation.wtw_min_det": _r(0, 1e6, "det(W^T W) below which the composite term is "
                                         "skipped"),
    "adaptation.min_airborne_s": _r(0, 60, "s"),
    "adaptation.thrust_offset_bound_m_s2": _gt(0, 50.0, "projection bound, m/s^2"),
    "adaptation.eps_bound_rad": _gt(0, 0.5, "projection bound, rad"),
    "adaptation.torque_offset_bound_N_m": _gt(0, 1.0, "projection bound, N m"),
    "safety.stale_pose_s": _r(1e-3, 10.0, "s without an accepted frame"),
    "safety.volume_min_m": _r(-5, 5, "geofence minimum, m"),
    "safety.volume_max_m": _r(-5, 5, "geofence maximum, m"),
    "safety.tilt_max_deg": _r(1, 180, "tilt cut-off, deg"),
    "safety.rate_max_rad_s": _r(1, 1000, "body-rate cut-off, rad/s"),
    "safety.max_flight_s": _r(0.1, 86400.0, "s"),
    "safety.actuator_sat_s": _r(0, 60, "s saturated before a cut-off (0 = off)"),
    "safety.actuator_sat_flags": _choice(
        "rail", "slew", "u_roll", "u_pitch", "u_yaw", "thrust_hi", "thrust_lo", "tau_x",
        "tau_y", "tau_z", "gamma_floor", "dac", what="drive saturation flags"),
    "safety.outputs_safe_V": _gt(0, 1000.0, "V"),
    "safety.outputs_safe_s": _gt(0, 1.0, "s"),
    "safety.post_cutoff_s": _r(0, 1.0, "s"),
    "safety.max_tracking_error_m": _gt(0, 10.0, "m"),
    "safety.tracking_error_s": _r(0, 60, "s (0 = off)"),
    "safety.world_late_max_s": _r(0, 10.0, "s the simulated world may run behind (0 = off)"),
    "safety.world_late_sustained_s": _r(0, 10.0, "s of sustained world lag"),
    "safety.world_late_sustained_for_s": _r(0, 60, "s a sustained lag may last (0 = off)"),
    "faults.teleport_offset_m": _r(-10, 10, "m"),
    "faults.flyaway_force_N": _r(-1, 1, "N"),
    "faults.flyaway_s": _r(0, 86400, "s (0 = until the end)"),
    "faults.tilt_torque_N_m": _r(-1, 1, "N m"),
    "faults.tilt_s": _r(0, 86400, "s (0 = until the end)"),
    "faults.stall_s": _gt(0, 60, "s"),
    "faults.flood_rate_hz": _gt(0, 1e6, "datagrams/s"),
    "faults.flood_s": _r(0, 86400, "s (0 = until the end)"),
    "faults.malformed_rate_hz": _gt(0, 1e6, "datagrams/s"),
    "faults.malformed_s": _r(0, 86400, "s (0 = until the end)"),
    "faults.driver_error_code": _r(1, 2**31 - 1, "the error bits a driver-error fault raises"),
    "limits.tilt_max_rad": _r(0.01, 1.5, "planning limit, rad"),
    "limits.rate_max_rad_s": _r(0.1, 200, "planning limit, rad/s"),
    "drive.flap_freq_hz": _r(10.0, 1000.0, "Hz"),
    "drive.bias_V": _gt(0, 1000.0, "V"),
    "drive.hover_amp_V": _gt(0, 1000.0, "V"),
    "drive.roll_ratio_at_max": _gt(0, 1.0, "u_roll for full roll torque"),
    "drive.pitch_offset_at_max_V": _gt(0, 1000.0, "V"),
    "drive.yaw_ratio_at_max": _gt(0, 1.0, "u_yaw for full yaw torque"),
    "drive.u_roll_max": _gt(0, 1.0, "ratio"),
    "drive.u_pitch_max_V": _gt(0, 1000.0, "V"),
    "drive.u_yaw_max": _gt(0, 1.0, "ratio"),
    "drive.gamma_floor_m_s2": _gt(0, 100.0, "m/s^2"),
    "drive.slew_V_per_s": _gt(0, 1e9, "V/s"),
    "drive.bias_ramp_up_s": _gt(0, 60, "s"),
    "drive.bias_ramp_down_s": _gt(0, 60, "s"),
    "drive.update": _choice("wingbeat", "smooth"),
    "drive.smooth_tau_s": _gt(0, 1.0, "s"),
    "amplifier.gain_V_per_V": _gt(0, 1e4, "V/V"),
    "amplifier.bandwidth_hz": _gt(0, 1e6, "Hz"),
    "amplifier.slew_V_per_s": _gt(0, 1e9, "V/s"),
    "amplifier.rail_V": _gt(0, 1e4, "V"),
    "amplifier.watchdog_timeout_s": _gt(0, 10, "s without a fresh DAC update"),
    "amplifier.watchdog_ramp_V_per_s": _gt(0, 1e9, "V/s"),
    "dac.backend": _text(1, 64, "a DAC backend's name (the registry checks it)"),
    "dac.range_V": _r(-1000, 1000, "[lo, hi] output range, V"),
    "dac.resolution_bits": _r(1, 32, "bits"),
    "dac.max_rate_hz": _gt(0, 1e9, "Hz"),
    # sizes are bounded by what a machine holds: the ring lives in shared memory
    "dac.ring_slots": _r(4, 1 << 20, "samples"),
    "actuation.spread_frac": _r(0, 0.5, "per-robot factors 1 +- spread"),
    "actuation.factors": _gt(0, 10.0, "actuator-map factors"),
    "actuation.bias_gate_frac": _r(0, 1.0, "fraction of the bias"),
    "executive.strategy": _choice("auto", "spin", "hybrid", "sleep"),
    "executive.margin_us": _r(0, 1e6, "us"),
    "executive.placement": _choice("auto", "none"),
    "executive.cpus": _r(0, 1023, "CPU numbers (CPU_SETSIZE)"),
    "executive.fifo_priority": _r(0, 99, "SCHED_FIFO priority, 0 = SCHED_OTHER"),
    "executive.mlockall": _bool("lock the process's memory"),
    "executive.gc_freeze": _bool("freeze the garbage collector in flight"),
    "executive.timer_slack_ns": _r(0, 1e9, "ns (0 = the default)"),
    "executive.world_strategy": _choice("spin", "hybrid", "sleep"),
    "executive.preflight_s": _r(0, 60, "s (0 = skip)"),
    "executive.overload_policy": _choice("skip", "count"),
    "executive.overload_max_hold_s": _r(0, 1.0, "s"),
    "executive.overload_window_s": _r(0, 1000, "s"),
    "executive.overload_waveform_error": _r(0, 1, "fraction"),
    "executive.overload_max_count": _r(0, BIG, "overruns (0 = unlimited)"),
    "can.interface": _text(1, 32, "python-can interface"),
    "can.channel": _text(1, 64, "bus channel"),
    "can.bitrate": _r(10_000, 1_000_000, "bit/s (classic CAN)"),
    "can.fd": _bool("CAN FD"),
    "can.rate_hz": _r(1, 10_000, "SETPOINT frames/s"),
    "can.watchdog_s": _gt(0, 10, "s"),
    "can.heartbeat_s": _gt(0, 10, "s"),
    "can.heartbeat_timeout_s": _gt(0, 10, "s"),
    "can.max_seq_gap": _r(1, 15, "frames (SEQ is 4 bits)"),
    "can.tx_error_limit": _r(1, 10_000, "consecutive failed sends"),
    "can.bus_error_limit": _r(1, 1_000_000, "error frames"),
    "can.poll_s": _gt(0, 1.0, "s"),
    "nidaq.device": _text(1, 64, "NI-DAQmx device name"),
    "nidaq.channels": _text(1, 128, "NI-DAQmx physical channel (bias, left, right)"),
    "nidaq.terminal_config": _choice("default", "RSE", "differential", "pseudo-differential"),
    "nidaq.timing": _choice("hw_single_point", "on_demand", "write_ahead"),
    "nidaq.write_ahead_samples": _r(2, 10_000, "samples per channel written ahead"),
    "nidaq.watchdog_s": _r(0, 100, "s without the host before the card's outputs go safe "
                                   "(0 = not armed)"),
    "comedi.device": _text(1, PATH_MAX, "the Comedi device file"),
    "comedi.subdevice": _r(-1, 255, "analog-output subdevice; -1 = the board's first"),
    "comedi.channels": _r(0, 65535, "channel per drive output (CR_CHAN is 16 bits)"),
    "comedi.range": _r(0, 255, "range index (CR_RANGE is 8 bits)"),
    "comedi.aref": _choice("ground", "common", "diff", "other"),
    "comedi.loopback_input": _r(-1, 65535, "AI channel wired back (hil-bench --io-loopback); "
                                           "-1 = none"),
    "comedi.loopback_subdevice": _r(-1, 255, "analog-input subdevice; -1 = the board's first"),
    "comedi.loopback_range": _r(0, 255, "range index (CR_RANGE is 8 bits)"),
    "comedi.loopback_aref": _choice("ground", "common", "diff", "other"),
    "nidaq.loopback_input": _text(0, 128, "NI-DAQmx physical AI channel wired back "
                                          "(hil-bench --io-loopback); \"\" = none"),
    "nidaq.loopback_range_V": _r(-1000, 1000, "[lo, hi] that input's range, V"),
    "nidaq.loopback_terminal_config": _choice("default", "RSE", "differential",
                                              "pseudo-differential"),
    "scope.bind": Rule("ipv4", None, "the scope server's bind address"),
    "scope.port": _r(0, 65535, "TCP port (0: any free one)"),
    "scope.rate_hz": _gt(0, 10000.0, "messages per topic per second"),
    "scope.scene_rate_hz": _gt(0, 100.0, "3-D view updates per second"),
    "scope.full_rate": _text(0, 1024, "comma-separated topics sent every tick"),
    "scope.backlog": _r(16, 65536, "messages queued per client"),
    "mavlink.url": _text(1, 256, "pymavlink connection string"),
    "mavlink.sysid": _r(1, 255, "MAVLink system id"),
    "mavlink.compid": _r(1, 255, "MAVLink component id"),
    "mavlink.telemetry_hz": _r(0.1, 1000.0, "Hz"),
    "mavlink.heartbeat_hz": _r(0.1, 100.0, "Hz"),
    "mavlink.prearm_tilt_deg": _r(0.5, 90.0, "deg: arming refused beyond this tilt"),
    "mavlink.signing_key": _text(0, PATH_MAX, "key file path, \"\" = signing off"),
    "mavlink.params_file": _text(0, PATH_MAX, "MAV_CMD_PREFLIGHT_STORAGE file path"),
    "mavlink.mission_timeout_s": _gt(0, 60, "s per MISSION_REQUEST_INT"),
    "mavlink.mission_retries": _r(0, 100, "retries"),
    "mavlink.mission_speed_m_s": _r(0.01, 2.0, "m/s"),
    "mavlink.mission_segment_min_s": _r(0.05, 60, "s"),
    "mavlink.mission_hover_s": _r(0, 60, "s"),
    "mavlink.land_speed_m_s": _r(0.005, 0.5, "m/s"),
    "recorder.directory": _text(1, PATH_MAX, "log directory"),
    "recorder.flush_s": _r(1e-3, 1.0, "s"),
    "recorder.fsync": _bool("fsync each flush"),
    "recorder.ring_rows": _r(64, 1 << 20, "rows; sizes the daemon's log ring"),
    "recorder.on_failure": _choice("continue", "land",
                                   what="what the daemon does when a flight log fails"),
}


def _check_rule(name: str, rule: Rule, v: Any) -> None:
    """One value (or list element) against its rule; ConfigError naming it."""
    kind, bound, what = rule
    about = f" ({what})" if what else ""
    if kind in ("range", "above"):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(name, f"expected a number{about}, got {v!r}")
        if not math.isfinite(v):
            raise ConfigError(name, f"must be finite{about}, got {v}")
        lo, hi = bound
        if kind == "range" and not lo <= v <= hi:
            raise ConfigError(name, f"must be in [{lo:g}, {hi:g}]{about}, got {v}")
        if kind == "above" and not lo < v <= hi:
            raise ConfigError(name, f"must be in ({lo:g}, {hi:g}]{about}, got {v}")
    elif kind == "choice":
        if v not in bound:
            raise ConfigError(name, f"must be one of {', '.join(bound)}; got {v!r}")
    elif kind == "text":
        lo, hi = bound
        if not isinstance(v, str) or not lo <= len(v) <= hi:
            raise ConfigError(name, f"must be a string of {lo}..{hi} characters{about}, "
                              f"got {v!r:.80}")
        if any(ord(ch) < 32 or ord(ch) == 127 for ch in v):
            raise ConfigError(name, f"must not hold control characters{about}, got {v!r:.80}")
    elif kind == "ipv4":
        try:
            ipaddress.IPv4Address(v)
        except (ValueError, TypeError):
            raise ConfigError(name, f"must be an IPv4 address{about}, got {v!r:.80}") from None
    elif kind == "allowlist":  # parsed now, not at the first datagram
        from hil.core.net import allowlist_array

        if not isinstance(v, str) or len(v) > PATH_MAX:
            raise ConfigError(name, f"must be a string of at most {PATH_MAX} characters")
        try:
            allowlist_array(v)
        except ValueError as exc:
            raise ConfigError(name, str(exc)) from None
    elif kind == "object":
        raw = v.encode("utf-8") if isinstance(v, str) else b""
        if not 1 <= len(raw) <= 24 or b"\x00" in raw:
            raise ConfigError(name, f"must be 1..24 bytes of UTF-8 without NUL (Tracker's "
                              f"ItemName), got {v!r:.80}")
    elif kind != "bool":
        raise AssertionError(f"rule kind {kind!r} of {name}")


MAX_TOML_BYTES = 4 << 20  # a config or flight file is a few KiB; never read a disk image


def rule(dotted: str) -> Rule:
    """The schema's rule of a config key (KeyError for a key the schema lacks)."""
    return _RULES[dotted]


def rules() -> dict[str, Rule]:
    """The whole schema, dotted key -> rule (a copy)."""
    return dict(_RULES)


def check_key(dotted: str, value: Any, name: str | None = None) -> None:
    """``value`` against ``dotted``'s rule, element-wise for a list; a ConfigError naming
    ``name`` (default: the key) when it fails. For files that hold config quantities
    outside a config (estimates, MAVLink parameters)."""
    r = _RULES[dotted]
    label = name or dotted
    if isinstance(value, list):
        for i, v in enumerate(value):
            _check_rule(f"{label}[{i}]", r, v)
    else:
        _check_rule(label, r, value)


def load_toml(path: str | Path, kind: str = "config") -> dict[str, Any]:
    """Read one TOML file, turning every way it can be unreadable into a one-line
    ConfigError naming the file (not found, not a regular file, too big, not UTF-8, not
    TOML, nested past the parser's depth); read bounded (``hil.core.files``)."""
    p = Path(path)
    try:
        text = read_text(p, kind, MAX_TOML_BYTES)
        return tomllib.loads(text)
    except FileRefused as exc:
        raise ConfigError(str(p), exc.reason) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), f"not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(str(p), "not valid TOML (nested too deeply)") from None


def _same_type(key: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if isinstance(default, int):  # a count, a seed, a size: a whole number, never truncated
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected a whole number, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if isinstance(default, list) and default and all(isinstance(d, str) for d in default):
        # a list of names (e.g. safety.actuator_sat_flags) takes any number of them
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(key, f"expected a list of strings, got {value!r}")
        return value
    if isinstance(default, list) and not default:
        # an empty default (e.g. executive.cpus) takes a list of whole numbers of any length
        if not isinstance(value, list) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ConfigError(key, f"expected a list of whole numbers, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, list) or len(value) != len(default):
            raise ConfigError(key, f"expected a list of {len(default)} values, got {value!r}")
        pairs = enumerate(zip(default, value, strict=True))
        return [_same_type(f"{key}[{i}]", d, v) for i, (d, v) in pairs]
    raise ConfigError(key, f"unsupported value {value!r}")


def plain_copy(value: Any) -> Any:
    """A copy of TOML/JSON-shaped data (dicts, lists, scalars): what ``copy.deepcopy``
    gives for a config, several times faster (a sweep copies one per run)."""
    if isinstance(value, dict):
        return {k: plain_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain_copy(v) for v in value]
    return value


def overlay(base: dict[str, Any], extra: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return ``base`` updated by ``extra``; unknown keys and type changes are errors."""
    out = plain_copy(base)
    for k, v in extra.items():
        key = f"{prefix}{k}"
        if k not in out:
            raise ConfigError(key, "unknown key")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise ConfigError(key, "expected a table")
            out[k] = overlay(out[k], v, prefix=f"{key}.")
        else:
            out[k] = _same_type(key, out[k], v)
    return out


def parse_override(text: str) -> dict[str, Any]:
    """Turn ``a.b.c=VALUE`` (VALUE in TOML syntax, bare words as strings) into a nested dict."""
    bad = next((c for c in text if ord(c) < 0x20 and c != "\t" or ord(c) == 0x7f), None)
    if bad is not None:  # a newline once hid a second line, and the value it refused
        raise ConfigError(text.split("=", 1)[0].strip()[:60] or "--set",
                          f"an override is one line: it holds the control character "
                          f"{bad!r} (newline, NUL, ...)")
    if "=" not in text:
        raise ConfigError(text, "override must look like section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {raw.strip()}")
        value = parsed["v"] if set(parsed) == {"v"} else raw.strip()
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return nested({key: value})


def nested(values: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a.b.c": v, ...}`` as the nested dict ``overlay`` takes."""
    out: dict[str, Any] = {}
    for dotted, value in values.items():
        cur = out
        parts = dotted.split(".")
        for part in parts[:-1]:
            cur = cur.setdefault(part, {})
        cur[parts[-1]] = value
    return out


def get(cfg: Mapping[str, Any], dotted: str) -> Any:
    """Value at a dotted key."""
    cur: Any = cfg
    for part in dotted.split("."):
        cur = cur[part]
    return cur


_MISSING = ("missing from the config (every key is in configs/default.toml: "
            "build the config with hil.core.config.load_config())")
_UNCHECKED = ("a config read by the rig must be a RigConfig, which only load_config(), "
              "validate() and RigConfig.replace() make (every key checked): got {kind}")


def _out(value: Any, name: str) -> Any:
    """What a checked config hands out: a read-only view of a table, a copy of a list
    (so a caller's edit cannot reach the checked value), a scalar as it is."""
    if isinstance(value, dict):
        return Section._of(value, name)
    if isinstance(value, list):
        return plain_copy(value)
    return value


class _CheckedView(Mapping[str, Any]):
    """Read-only mapping over checked data; made only from inside this module."""

    __slots__ = ("_data", "_name")
    _data: dict[str, Any]
    _name: str

    def __init__(self, *_args: Any, **_kw: Any) -> None:
        raise TypeError(_UNCHECKED.format(kind=f"a {type(self).__name__} built by hand"))

    @classmethod
    def _of(cls, data: dict[str, Any], name: str = ""):  # noqa: ANN206 - the subclass
        obj = object.__new__(cls)
        object.__setattr__(obj, "_data", data)
        object.__setattr__(obj, "_name", name)
        return obj

    def _dotted(self, key: str) -> str:
        return f"{self._name}.{key}" if self._name else key

    def __getitem__(self, key: str) -> Any:
        try:
            v = self._data[key]
        except (KeyError, TypeError):
            raise ConfigError(self._dotted(str(key)), _MISSING) from None
        return _out(v, self._dotted(key))

    def get(self, key: str, default: Any = None) -> Any:
        return self[key] if key in self._data else default

    def __contains__(self, key: object) -> bool:
        return key in self._data

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __setattr__(self, name: str, value: Any) -> None:
        raise TypeError(f"a checked config is read-only ({type(self).__name__}): "
                        "change it with RigConfig.replace()")

    def __copy__(self):  # noqa: ANN204 - read-only: a copy is the same object
        return self

    def __deepcopy__(self, memo: dict):  # noqa: ANN204
        return self

    def __reduce__(self):  # noqa: ANN204 - pickled to a sweep's workers and back
        return (type(self)._of, (self._data, self._name))

    def plain(self) -> dict[str, Any]:
        """A mutable copy as plain dicts and lists (JSON, TOML, a test's edit to validate
        again)."""
        return plain_copy(self._data)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name or 'config'}: {len(self._data)} keys)"


class Section(_CheckedView):
    """A read-only table of a RigConfig (``cfg["vicon"]``, ``section(cfg, "robot")``):
    every value in it has passed the schema; a missing key names its dotted path."""

    __slots__ = ()


class RigConfig(_CheckedView):
    """The rig's configuration, parsed and checked once at the edge: every key of the
    schema present with the shipped value's type, within its rule, and the rules between
    keys holding. ``section`` and ``require`` read nothing else, so no module sees an
    unchecked value; it is read-only (tables as Section views, lists as copies) and
    changed only through ``replace``, which checks what changed."""

    __slots__ = ()

    def replace(self, values: Mapping[str, Any]) -> RigConfig:
        """This config with each dotted key of ``values`` set: the keys' types and rules,
        then the rules between keys, checked; shares the unchanged tables (a sweep makes
        thousands)."""
        data = with_values(self._data, {k: plain_copy(v) for k, v in values.items()})
        return RigConfig._of(validate_changed(data, values))


def _checked(cfg: Any, what: str) -> _CheckedView:
    if not isinstance(cfg, _CheckedView):
        raise TypeError(_UNCHECKED.format(kind=type(cfg).__name__) + f" (reading {what})")
    return cfg


def require(cfg: Mapping[str, Any], dotted: str) -> Any:
    """Value at a dotted key of a checked config (a RigConfig or one of its sections); a
    missing key is a ConfigError naming it, an unchecked dict a TypeError."""
    cur: Any = _checked(cfg, dotted)
    for part in dotted.split("."):
        if not isinstance(cur, _CheckedView) or part not in cur:
            raise ConfigError(dotted, _MISSING)
        cur = cur[part]
    return cur


def section(cfg: Mapping[str, Any], name: str) -> Section:
    """The table ``name`` (dotted for a subtable) of a checked config, read-only."""
    table = require(cfg, name)
    if not isinstance(table, Section):
        raise ConfigError(name, "expected a table")
    return table


@functools.cache
def _shipped() -> RigConfig:
    return load_config()


def shipped(dotted: str | None = None) -> Any:
    """The shipped default (``configs/default.toml``) at a dotted key, or the whole shipped
    config, for callers without a config (tools, tests, a constructor argument left out).
    Read-only, like every RigConfig: ``shipped().replace({...})`` for a variant."""
    return _shipped() if dotted is None else require(_shipped(), dotted)


def shipped_if_none(value: Any, dotted: str) -> Any:
    """``value``, or the shipped default at ``dotted`` when it is None (a constructor
    argument left out by a tool or a test)."""
    return shipped(dotted) if value is None else value


_CROSS: list[Callable[[Mapping[str, Any]], None]] = []


def _cross(fn: Callable[[Mapping[str, Any]], None]) -> Callable[[Mapping[str, Any]], None]:
    """Register a rule between keys (each refuses with one line naming the key to change)."""
    _CROSS.append(fn)
    return fn


def _ordered(cfg: Mapping[str, Any], key: str, strict: bool, what: str) -> None:
    lo, hi = get(cfg, key)
    if not (lo < hi if strict else lo <= hi):
        raise ConfigError(key, f"{what}: needs [lo, hi] with lo {'<' if strict else '<='} hi, "
                          f"got {[lo, hi]}")


@_cross
def _draw_range(cfg: Mapping[str, Any]) -> None:
    _ordered(cfg, "robot.unknowns_draw.torque_offset_frac", False, "a draw range")


@_cross
def _dac_range(cfg: Mapping[str, Any]) -> None:
    _ordered(cfg, "dac.range_V", True, "the DAC's output range")


@_cross
def _geofence(cfg: Mapping[str, Any]) -> None:
    vmin, vmax = get(cfg, "safety.volume_min_m"), get(cfg, "safety.volume_max_m")
    for i, (lo, hi) in enumerate(zip(vmin, vmax, strict=True)):
        if not lo < hi:
            raise ConfigError(f"safety.volume_min_m[{i}]", f"must be below safety.volume_max_m"
                              f"[{i}] (an empty geofence), got {lo} >= {hi}")


@_cross
def _hurwitz(cfg: Mapping[str, Any]) -> None:
    sl = get(cfg, "controller.single_loop")
    if not sl["lambda1"] * sl["lambda2"] > sl["lambda3"]:
        raise ConfigError("controller.single_loop.lambda3", "needs lambda1 * lambda2 > lambda3 "
                          "(s^3 + l1 s^2 + l2 s + l3 Hurwitz), got "
                          f"{sl['lambda1']} * {sl['lambda2']} <= {sl['lambda3']}")


@_cross
def _planning_below_cutoffs(cfg: Mapping[str, Any]) -> None:
    if not get(cfg, "limits.tilt_max_rad") < math.radians(get(cfg, "safety.tilt_max_deg")):
        raise ConfigError("limits.tilt_max_rad", "the planning limit must be below the tilt "
                          "cut-off safety.tilt_max_deg (a planned flight would trip it)")
    if not get(cfg, "limits.rate_max_rad_s") < get(cfg, "safety.rate_max_rad_s"):
        raise ConfigError("limits.rate_max_rad_s", "the planning limit must be below the "
                          "rate cut-off safety.rate_max_rad_s (a planned flight would trip it)")


@_cross
def _below_nyquist(cfg: Mapping[str, Any]) -> None:
    nyquist = 0.5 / get(cfg, "sim.dt_s")
    for key in ("plant.flap_freq_hz", "estimator.pos_cutoff_hz", "estimator.rot_cutoff_hz"):
        if not get(cfg, key) < nyquist:
            raise ConfigError(key, f"must be below the tick's Nyquist rate 0.5 / sim.dt_s = "
                              f"{nyquist:g} Hz, got {get(cfg, key)}")


@_cross
def _ticks_per_wingbeat(cfg: Mapping[str, Any]) -> None:
    dt = get(cfg, "sim.dt_s")
    beat = round(1.0 / (get(cfg, "drive.flap_freq_hz") * dt))
    if beat < 8:
        raise ConfigError("drive.flap_freq_hz", f"leaves {beat} ticks per wingbeat at "
                          f"sim.dt_s = {dt:g} s (needs >= 8)")


@_cross
def _vicon_rates(cfg: Mapping[str, Any]) -> None:
    dt = get(cfg, "sim.dt_s")
    if not get(cfg, "vicon.rate_hz") <= 1.0 / dt:
        raise ConfigError("vicon.rate_hz", f"more frames than ticks (1 / sim.dt_s = "
                          f"{1.0 / dt:g} Hz)")
    if get(cfg, "vicon.block_size") > get(cfg, "vicon.buffer_size"):
        raise ConfigError("vicon.buffer_size", f"is smaller than vicon.block_size = "
                          f"{get(cfg, 'vicon.block_size')}: every datagram would be cut short")
    in_flight = (get(cfg, "vicon.latency_s") + get(cfg, "vicon.jitter_s")) * get(
        cfg, "vicon.rate_hz")
    need = 2 * math.ceil(in_flight + 2)  # with duplicates and a held (reordered) one
    if get(cfg, "vicon.n_slots") < need:
        raise ConfigError("vicon.n_slots", f"the emulator's queue must hold the datagrams in "
                          f"flight ((latency_s + jitter_s) * rate_hz = {in_flight:.3g}): needs "
                          f">= {need}, got {get(cfg, 'vicon.n_slots')}")


@_cross
def _dac_vs_ticks(cfg: Mapping[str, Any]) -> None:
    dt = get(cfg, "sim.dt_s")
    wd_ticks = get(cfg, "amplifier.watchdog_timeout_s") / dt
    if not wd_ticks >= 2:
        raise ConfigError("amplifier.watchdog_timeout_s", f"is under two ticks (sim.dt_s = "
                          f"{dt:g} s): the amplifier would trip between updates")
    if get(cfg, "dac.ring_slots") < wd_ticks:
        raise ConfigError("dac.ring_slots", f"holds {get(cfg, 'dac.ring_slots')} ticks, fewer "
                          f"than the amplifier's watchdog ({math.ceil(wd_ticks)} ticks of "
                          "sim.dt_s): a reader late by less than the watchdog would lose samples")
    if not get(cfg, "dac.max_rate_hz") >= 1.0 / dt - 1e-6:
        raise ConfigError("dac.max_rate_hz", f"is below the tick rate 1 / sim.dt_s = "
                          f"{1.0 / dt:g} Hz: the DAC cannot take one sample per tick")


@_cross
def _recorder_ring(cfg: Mapping[str, Any]) -> None:
    need = math.ceil(2 * get(cfg, "recorder.flush_s") / get(cfg, "sim.dt_s"))
    if get(cfg, "recorder.ring_rows") < need:
        raise ConfigError("recorder.ring_rows", f"must hold two flush periods of ticks (2 * "
                          f"recorder.flush_s / sim.dt_s = {need}), got "
                          f"{get(cfg, 'recorder.ring_rows')}: rows would be dropped every flush")


@_cross
def _pacing_margin(cfg: Mapping[str, Any]) -> None:
    period_us = get(cfg, "sim.dt_s") * 1e6
    if not get(cfg, "executive.margin_us") < period_us:
        raise ConfigError("executive.margin_us", f"must be under the tick period "
                          f"({period_us:g} us), got {get(cfg, 'executive.margin_us')}")


@_cross
def _can_periods(cfg: Mapping[str, Any]) -> None:
    if not get(cfg, "can.heartbeat_timeout_s") > get(cfg, "can.heartbeat_s"):
        raise ConfigError("can.heartbeat_timeout_s", "must be longer than can.heartbeat_s (the "
                          "host would time out between two STATUS frames)")
    if not get(cfg, "can.watchdog_s") > 1.0 / get(cfg, "can.rate_hz"):
        raise ConfigError("can.watchdog_s", "must be longer than one SETPOINT period "
                          "(1 / can.rate_hz): the board would trip between frames")


@_cross
def _post_cutoff(cfg: Mapping[str, Any]) -> None:
    if not get(cfg, "safety.post_cutoff_s") >= get(cfg, "safety.outputs_safe_s"):
        raise ConfigError("safety.post_cutoff_s", "must be >= safety.outputs_safe_s: lockstep "
                          "would stop the world before the outputs-safe check is due")


@functools.cache
def _defaults() -> dict[str, Any]:
    """configs/default.toml as read: the schema's shape (never handed out, never changed)."""
    return load_toml(DEFAULT_CONFIG)


def _conform(default: dict[str, Any], cfg: Any, prefix: str) -> dict[str, Any]:
    """A fresh copy of ``cfg`` with the shipped config's shape: every key present, none
    unknown, each value of the shipped value's type; a ConfigError naming the first that
    is not."""
    if not isinstance(cfg, Mapping):
        raise ConfigError(prefix.rstrip(".") or "config", "expected a table")
    for k in cfg:
        if k not in default:
            raise ConfigError(f"{prefix}{k}", "unknown key")
    out: dict[str, Any] = {}
    for k, d in default.items():
        key = f"{prefix}{k}"
        if k not in cfg:
            raise ConfigError(key, _MISSING)
        v = cfg[k]
        out[k] = (_conform(d, v, f"{key}.") if isinstance(d, dict)
                  else plain_copy(_same_type(key, d, v)))
    return out


def validate(cfg: Mapping[str, Any]) -> RigConfig:
    """Parse and check a whole config once: its shape (every key, none unknown, the
    shipped types), every key against its rule (range, choice, format), then the rules
    between keys; the checked, read-only RigConfig (a copy: later edits to ``cfg`` do
    not reach it)."""
    if isinstance(cfg, RigConfig):
        return cfg
    data = _conform(_defaults(), cfg, "")
    for key, rule in _RULES.items():
        value = get(data, key)
        if isinstance(value, list):
            for i, v in enumerate(value):
                _check_rule(f"{key}[{i}]", rule, v)
        else:
            _check_rule(key, rule, value)
    return RigConfig._of(_check_cross(data))


def _check_cross(cfg: dict[str, Any]) -> dict[str, Any]:
    """The rules between keys; ``cfg`` unchanged when they pass."""
    for rule in _CROSS:
        try:
            rule(cfg)
        except (KeyError, TypeError):  # a partial config: its consumers name what is missing
            continue
    return cfg


def with_values(base: dict[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with each dotted key of ``values`` set, type-checked as ``overlay`` does,
    copying only the tables on each key's path: the rest is shared with ``base``, so
    treat the result (and ``base``) as read-only. For many configs from one (a sweep's
    runs), with ``validate_changed``."""
    out = dict(base)
    for dotted, value in values.items():
        parts = dotted.split(".")
        cur, src = out, base
        for i, part in enumerate(parts[:-1]):
            sub = src.get(part) if isinstance(src, dict) else None
            if not isinstance(sub, dict):
                raise ConfigError(".".join(parts[:i + 1]), "unknown key" if sub is None
                                  else "expected a table")
            if cur.get(part) is sub:  # not yet copied on this path
                cur[part] = dict(sub)
            cur, src = cur[part], sub
        leaf = parts[-1]
        if leaf not in src:
            raise ConfigError(dotted, "unknown key")
        if isinstance(src[leaf], dict):
            raise ConfigError(dotted, "is a table, not a value")
        cur[leaf] = _same_type(dotted, src[leaf], value)
    return out


def validate_changed(cfg: dict[str, Any], keys: Iterable[str]) -> dict[str, Any]:
    """``validate`` for a config that differs from an already validated one only at
    ``keys``: those keys' rules, then every rule between keys (a sweep resolves one
    config per run: the same checks, without re-reading the hundreds of keys that did
    not change)."""
    for key in keys:
        if key in _RULES:
            check_key(key, get(cfg, key))
    return _check_cross(cfg)


def load_config(
    user_files: list[str | Path] | None = None, overrides: list[str] | None = None
) -> RigConfig:
    """Defaults, then each user file, then each ``key=value`` override; checked once
    (``validate``) into the RigConfig the rig reads."""
    cfg = plain_copy(_defaults())
    for f in user_files or []:
        cfg = overlay(cfg, load_toml(f))
    for o in overrides or []:
        cfg = overlay(cfg, parse_override(o))
    return validate(cfg)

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

import copy
import functools
import math
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import configs

DEFAULT_CONFIG = configs.path("default.toml")


class ConfigError(ValueError):
    """A configuration problem, with the dotted key it concerns."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"config key '{key}': {message}")
        self.key = key


# Physical sanity rules: dotted key -> (kind, bound). Lists are checked element-wise.
_RULES: dict[str, tuple[str, float | tuple[float, float]]] = {
    "sim.dt_s": ("range", (1e-6, 1e-2)),
    "sim.seed": ("range", (0.0, float(2**63 - 1))),
    "sim.robot_seed": ("range", (0.0, float(2**63 - 1))),
    "robot.mass_kg": ("range", (1e-7, 1.0)),  # a robot, not a planet (1e308 divided by zero)
    "robot.inertia_kg_m2": ("positive", 0.0),
    "robot.gravity_m_s2": ("positive", 0.0),
    "robot.thrust_lag_per_s": ("positive", 0.0),
    "robot.thrust_max_m_s2": ("positive", 0.0),
    "robot.torque_max_N_m": ("positive", 0.0),
    "plant.drag_N_s_m": ("nonneg", 0.0),
    "plant.drag_arm_m": ("nonneg", 0.0),
    "plant.flap_freq_hz": ("positive", 0.0),
    "vicon.port": ("range", (0.0, 65535.0)),
    "vicon.pos_bound_m": ("positive", 0.0),
    "vicon.rate_hz": ("range", (1.0, 2000.0)),
    "vicon.frame_window": ("range", (1.0, float(2**31 - 1))),
    "vicon.occlusion_frames": ("range", (1.0, 10000.0)),
    "vicon.block_size": ("range", (0.0, 65507.0)),  # a UDP payload
    "vicon.latency_s": ("range", (0.0, 0.1)),
    "vicon.jitter_s": ("range", (0.0, 0.1)),
    "vicon.pos_noise_m": ("nonneg", 0.0),
    "vicon.pos_bias_m": ("nonneg", 0.0),
    "vicon.rot_noise_rad": ("nonneg", 0.0),
    "vicon.loss": ("range", (0.0, 1.0)),
    "vicon.duplication": ("range", (0.0, 1.0)),
    "vicon.reorder": ("range", (0.0, 1.0)),
    "vicon.occlusion": ("range", (0.0, 1.0)),
    "drive.flap_freq_hz": ("range", (10.0, 1000.0)),
    "drive.bias_V": ("positive", 0.0),
    "drive.hover_amp_V": ("positive", 0.0),
    "drive.slew_V_per_s": ("positive", 0.0),
    "drive.bias_ramp_up_s": ("positive", 0.0),
    "drive.bias_ramp_down_s": ("positive", 0.0),
    "drive.smooth_tau_s": ("positive", 0.0),
    "amplifier.gain_V_per_V": ("positive", 0.0),
    "amplifier.bandwidth_hz": ("positive", 0.0),
    "amplifier.slew_V_per_s": ("positive", 0.0),
    "amplifier.rail_V": ("positive", 0.0),
    "amplifier.watchdog_timeout_s": ("positive", 0.0),
    "dac.resolution_bits": ("range", (1.0, 32.0)),
    "dac.max_rate_hz": ("positive", 0.0),
    # sizes are bounded by what a machine holds: the ring lives in shared memory
    "dac.ring_slots": ("range", (4.0, float(1 << 20))),
    "actuation.spread_frac": ("range", (0.0, 0.5)),
    "executive.margin_us": ("nonneg", 0.0),
    "executive.fifo_priority": ("range", (0.0, 99.0)),
    "executive.overload_waveform_error": ("range", (0.0, 1.0)),
    "executive.overload_max_hold_s": ("range", (0.0, 1.0)),
    "executive.overload_window_s": ("range", (0.0, 1000.0)),
    "executive.overload_max_count": ("nonneg", 0.0),
    "executive.preflight_s": ("range", (0.0, 60.0)),
    "recorder.ring_rows": ("range", (64.0, float(1 << 20))),  # sizes the daemon's log ring
    "recorder.flush_s": ("range", (1e-3, 1.0)),
    "safety.stale_pose_s": ("range", (1e-3, 10.0)),
    "safety.max_flight_s": ("range", (0.1, 86400.0)),
    "mavlink.telemetry_hz": ("range", (0.1, 1000.0)),
    "mavlink.prearm_tilt_deg": ("range", (0.5, 90.0)),
    "mavlink.heartbeat_hz": ("range", (0.1, 100.0)),
    "controller.cascaded.Kp": ("positive", 0.0),
    "controller.cascaded.Kd": ("positive", 0.0),
    "controller.cascaded.K_att": ("positive", 0.0),
    "estimator.pos_cutoff_hz": ("positive", 0.0),
    "estimator.rot_cutoff_hz": ("positive", 0.0),
    "controller.gamma_floor_m_s2": ("positive", 0.0),
    "adaptation.Upsilon": ("nonneg", 0.0),
    "adaptation.Psi": ("nonneg", 0.0),
    "adaptation.Delta": ("nonneg", 0.0),
}

_CHOICES: dict[str, tuple[str, ...]] = {
    "sim.actuators": ("wrench", "volts"),
    "sim.start": ("airborne", "ground"),
    "robot.unknowns_from": ("seed", "config"),
    "controller.kind": ("single_loop", "cascaded"),
    "drive.update": ("wingbeat", "smooth"),
    "executive.strategy": ("auto", "spin", "hybrid", "sleep"),
    "executive.world_strategy": ("spin", "hybrid", "sleep"),
    "executive.placement": ("auto", "none"),
    "executive.overload_policy": ("skip", "count"),
}


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read one TOML file, turning parse errors into one-line ConfigErrors."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(str(p), "file not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), f"not valid TOML ({exc})") from None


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


def overlay(base: dict[str, Any], extra: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return ``base`` updated by ``extra``; unknown keys and type changes are errors."""
    out = copy.deepcopy(base)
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
    if "=" not in text:
        raise ConfigError(text, "override must look like section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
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


def get(cfg: dict[str, Any], dotted: str) -> Any:
    """Value at a dotted key."""
    cur: Any = cfg
    for part in dotted.split("."):
        cur = cur[part]
    return cur


_MISSING = ("missing from the config (every key is in configs/default.toml: "
            "build the config with hil.core.config.load_config())")


def require(cfg: Mapping[str, Any], dotted: str) -> Any:
    """Value at a dotted key of a full config; a missing key is a ConfigError naming it."""
    cur: Any = cfg
    for part in dotted.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            raise ConfigError(dotted, _MISSING)
        cur = cur[part]
    return cur


class Section(Mapping[str, Any]):
    """Read-only view of one table whose item access names the dotted key when missing."""

    def __init__(self, data: Mapping[str, Any], name: str) -> None:
        self._data, self._name = data, name

    def __getitem__(self, key: str) -> Any:
        if key not in self._data:
            raise ConfigError(f"{self._name}.{key}", _MISSING)
        v = self._data[key]
        return Section(v, f"{self._name}.{key}") if isinstance(v, Mapping) else v

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)


def section(cfg: Mapping[str, Any], name: str) -> Section:
    """The table ``name`` (dotted for a subtable) of a full config, read strictly."""
    table = require(cfg, name)
    if not isinstance(table, Mapping):
        raise ConfigError(name, "expected a table")
    return Section(table, name)


@functools.cache
def _shipped() -> dict[str, Any]:
    return load_config()


def shipped(dotted: str | None = None) -> Any:
    """The shipped default (``configs/default.toml``) at a dotted key, or the whole shipped
    config, for callers without a config (tools, tests, a constructor argument left out).
    A fresh copy each call."""
    return copy.deepcopy(_shipped() if dotted is None else require(_shipped(), dotted))


def shipped_if_none(value: Any, dotted: str) -> Any:
    """``value``, or the shipped default at ``dotted`` when it is None (a constructor
    argument left out by a tool or a test)."""
    return shipped(dotted) if value is None else value


def validate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check physical sanity and choices; return ``cfg`` unchanged when it passes."""
    for key, (kind, bound) in _RULES.items():
        try:
            value = get(cfg, key)
        except KeyError:
            continue
        for i, v in enumerate(value if isinstance(value, list) else [value]):
            name = f"{key}[{i}]" if isinstance(value, list) else key
            if not math.isfinite(v):
                raise ConfigError(name, f"must be finite, got {v}")
            if kind == "positive" and not v > 0:
                raise ConfigError(name, f"must be > 0, got {v}")
            if kind == "nonneg" and v < 0:
                raise ConfigError(name, f"must be >= 0, got {v}")
            if kind == "range":
                lo, hi = bound  # type: ignore[misc]
                if not lo <= v <= hi:
                    raise ConfigError(name, f"must be in [{lo}, {hi}], got {v}")
    vic = cfg["vicon"] if isinstance(cfg, dict) and "vicon" in cfg else None
    if isinstance(vic, dict) and "allowlist" in vic:  # parsed now, not at the first datagram
        allow = vic["allowlist"]
        from hil.core.net import allowlist_array

        try:
            allowlist_array(allow)
        except ValueError as exc:
            raise ConfigError("vicon.allowlist", str(exc)) from None
    for key, choices in _CHOICES.items():
        try:
            value = get(cfg, key)
        except KeyError:
            continue
        if value not in choices:
            raise ConfigError(key, f"must be one of {', '.join(choices)}; got {value!r}")
    return cfg


def load_config(
    user_files: list[str | Path] | None = None, overrides: list[str] | None = None
) -> dict[str, Any]:
    """Defaults, then each user file, then each ``key=value`` override; validated."""
    cfg = load_toml(DEFAULT_CONFIG)
    for f in user_files or []:
        cfg = overlay(cfg, load_toml(f))
    for o in overrides or []:
        cfg = overlay(cfg, parse_override(o))
    return validate(cfg)

"""The MAVLink parameter table: ≤16-character names ↔ dotted config keys, with ranges.

Why a table and not "every config key": a ground station shows a flat list of
float parameters with ≤16-character names; only gains and limits that are safe to
change while the daemon runs belong there, each with a range wide enough for tuning
and narrow enough that a slipped digit is refused rather than flown. Cross-parameter
rules (the lateral sliding polynomial must stay Hurwitz, a geofence minimum below its
maximum) are checked too, so one PARAM_SET cannot make the controller unstable.

Values travel as MAV_PARAM_TYPE_REAL32, so a value is stored as the float32 the ground
station sent (``6e-8`` arrives as ``5.99999985e-08``); the range check applies to that.

=================  =======================================  ===================  =======
name               config key                               range                unit
=================  =======================================  ===================  =======
SL_ALT_L1          controller.single_loop.Lambda1           [0.1, 1000]          1/s
SL_ALT_L2          controller.single_loop.Lambda2           [0.1, 1e5]           1/s^2
SL_K_GAMMA         controller.single_loop.K_Gamma           [0.1, 1000]          1/s
SL_LAMBDA1         controller.single_loop.lambda1           [0.1, 1000]          1/s
SL_LAMBDA2         controller.single_loop.lambda2           [0.1, 1e5]           1/s^2
SL_LAMBDA3         controller.single_loop.lambda3           [0.1, 1e7]           1/s^3
SL_KTAU_X/Y/Z      controller.single_loop.K_tau[0..2]       [0, 1e-5]            N m s
CA_KP              controller.cascaded.Kp                   [0.1, 1e4]           1/s^2
CA_KD              controller.cascaded.Kd                   [0.1, 1000]          1/s
CA_K_ATT           controller.cascaded.K_att                [0.1, 1000]          1/s
CA_TILT_MAX        controller.cascaded.tilt_max_rad         [0.01, 1.2]          rad
SAF_STALE_S        safety.stale_pose_s                      [0.002, 1]           s
SAF_TILT_DEG       safety.tilt_max_deg                      [1, 90]              deg
SAF_RATE_MAX       safety.rate_max_rad_s                    [1, 200]             rad/s
SAF_MAX_FLT_S      safety.max_flight_s                      [0.1, 3600]          s
SAF_VMIN_X/Y/Z     safety.volume_min_m[0..2]                [-5, 5]              m
SAF_VMAX_X/Y/Z     safety.volume_max_m[0..2]                [-5, 5]              m
LIM_TILT_RAD       limits.tilt_max_rad                      [0.01, 1.5]          rad
LIM_RATE_MAX       limits.rate_max_rad_s                    [0.1, 200]           rad/s
MIS_SPEED          mavlink.mission_speed_m_s                [0.01, 2]            m/s
MIS_SEG_MIN_S      mavlink.mission_segment_min_s            [0.05, 60]           s
MIS_HOVER_S        mavlink.mission_hover_s                  [0, 60]              s
LND_SPEED          mavlink.land_speed_m_s                   [0.005, 0.5]         m/s
=================  =======================================  ===================  =======

Cross rules: SL_LAMBDA1·SL_LAMBDA2 > SL_LAMBDA3 (s³ + λ1 s² + λ2 s + λ3 Hurwitz);
SAF_VMIN_* < SAF_VMAX_* per axis. The ``mavlink.*`` keys are the daemon's own
``[mavlink]`` section. The table holds no values: they come from the loaded config
(configs/default.toml and its overlays).

Persistence (MAV_CMD_PREFLIGHT_STORAGE): :func:`save` writes a TOML overlay of the
dotted keys, which ``hil-run --config FILE`` (any :func:`hil.core.config.load_config` user
file) loads back; :func:`load_file` reads it into parameter values, checking each
(:class:`ParamsFileError`, one line naming the file and the key, for anything else).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core.config import (
    ConfigError,
    FileKeyError,
    RigConfig,
    load_toml,
    nested,
    require,
    shipped,
)

MAX_NAME = 16  # MAVLink param_id is char[16], not necessarily NUL-terminated


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its MAVLink name, where it lives in the config, and its range."""

    name: str
    key: str  # dotted config key
    index: int | None  # element of a list-valued key, else None
    lo: float
    hi: float
    unit: str
    doc: str


def _p(name: str, key: str, lo: float, hi: float, unit: str, doc: str,
       index: int | None = None) -> ParamSpec:
    assert len(name) <= MAX_NAME, name
    return ParamSpec(name, key, index, lo, hi, unit, doc)


_SL = "controller.single_loop."
_CA = "controller.cascaded."
PARAMS: tuple[ParamSpec, ...] = (
    _p("SL_ALT_L1", _SL + "Lambda1", 0.1, 1000.0, "1/s", "altitude surface s^2+L1 s+L2"),
    _p("SL_ALT_L2", _SL + "Lambda2", 0.1, 1e5, "1/s^2", "altitude surface"),
    _p("SL_K_GAMMA", _SL + "K_Gamma", 0.1, 1000.0, "1/s", "altitude gain"),
    _p("SL_LAMBDA1", _SL + "lambda1", 0.1, 1000.0, "1/s", "lateral s^3+l1 s^2+l2 s+l3"),
    _p("SL_LAMBDA2", _SL + "lambda2", 0.1, 1e5, "1/s^2", "lateral surface"),
    _p("SL_LAMBDA3", _SL + "lambda3", 0.1, 1e7, "1/s^3", "lateral surface"),
    _p("SL_KTAU_X", _SL + "K_tau", 0.0, 1e-5, "N m s", "torque gain x", 0),
    _p("SL_KTAU_Y", _SL + "K_tau", 0.0, 1e-5, "N m s", "torque gain y", 1),
    _p("SL_KTAU_Z", _SL + "K_tau", 0.0, 1e-5, "N m s", "torque gain z", 2),
    _p("CA_KP", _CA + "Kp", 0.1, 1e4, "1/s^2", "cascaded lateral P"),
    _p("CA_KD", _CA + "Kd", 0.1, 1000.0, "1/s", "cascaded lateral D"),
    _p("CA_K_ATT", _CA + "K_att", 0.1, 1000.0, "1/s", "cascaded attitude loop"),
    _p("CA_TILT_MAX", _CA + "tilt_max_rad", 0.01, 1.2, "rad", "cascaded tilt clamp"),
    _p("SAF_STALE_S", "safety.stale_pose_s", 0.002, 1.0, "s", "stale-pose cut-off"),
    _p("SAF_TILT_DEG", "safety.tilt_max_deg", 1.0, 90.0, "deg", "tilt cut-off"),
    _p("SAF_RATE_MAX", "safety.rate_max_rad_s", 1.0, 200.0, "rad/s", "rate cut-off"),
    _p("SAF_MAX_FLT_S", "safety.max_flight_s", 0.1, 3600.0, "s", "flight-time cut-off"),
    _p("SAF_VMIN_X", "safety.volume_min_m", -5.0, 5.0, "m", "geofence min x", 0),
    _p("SAF_VMIN_Y", "safety.volume_min_m", -5.0, 5.0, "m", "geofence min y", 1),
    _p("SAF_VMIN_Z", "safety.volume_min_m", -5.0, 5.0, "m", "geofence min z", 2),
    _p("SAF_VMAX_X", "safety.volume_max_m", -5.0, 5.0, "m", "geofence max x", 0),
    _p("SAF_VMAX_Y", "safety.volume_max_m", -5.0, 5.0, "m", "geofence max y", 1),
    _p("SAF_VMAX_Z", "safety.volume_max_m", -5.0, 5.0, "m", "geofence max z", 2),
    _p("LIM_TILT_RAD", "limits.tilt_max_rad", 0.01, 1.5, "rad", "planning tilt limit"),
    _p("LIM_RATE_MAX", "limits.rate_max_rad_s", 0.1, 200.0, "rad/s", "planning rate"),
    _p("MIS_SPEED", "mavlink.mission_speed_m_s", 0.01, 2.0, "m/s",
       "mission leg speed (segment time = distance / speed)"),
    _p("MIS_SEG_MIN_S", "mavlink.mission_segment_min_s", 0.05, 60.0, "s",
       "shortest mission segment"),
    _p("MIS_HOVER_S", "mavlink.mission_hover_s", 0.0, 60.0, "s",
       "hover before/after a mission when the waypoint's hold (param1) is 0"),
    _p("LND_SPEED", "mavlink.land_speed_m_s", 0.005, 0.5, "m/s", "descent speed"),
)
BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMS}
INDEX: dict[str, int] = {p.name: i for i, p in enumerate(PARAMS)}


def _get(cfg: Mapping[str, Any], dotted: str) -> Any:
    cur: Any = cfg
    for part in dotted.split("."):
        cur = cur[part]
    return cur


def initial_values(cfg: Mapping[str, Any] | None) -> dict[str, float]:
    """Parameter values from a full loaded config (None: the shipped configs/default.toml).

    A key the config lacks is a ``ConfigError`` naming it: the table has no defaults.
    """
    c = shipped() if cfg is None else cfg
    out: dict[str, float] = {}
    for p in PARAMS:
        v = require(c, p.key)
        out[p.name] = float(v[p.index] if p.index is not None else v)
    return out


def normalize_name(raw: str | bytes) -> str:
    """param_id as sent (bytes or str, maybe NUL-padded) → table name (case-sensitive)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0].strip()


def check_value(name: str, value: float, current: Mapping[str, float]) -> tuple[bool, str]:
    """Whether ``name = value`` may be applied given the other ``current`` values, and why not."""
    spec = BY_NAME.get(name)
    if spec is None:
        return False, f"unknown parameter {name}"
    if not math.isfinite(value):
        return False, f"{name}: value must be finite"
    if not spec.lo <= value <= spec.hi:
        return False, f"{name}={value:.6g} outside [{spec.lo:g}, {spec.hi:g}] {spec.unit}"
    new = dict(current)
    new[name] = value
    l1, l2, l3 = new["SL_LAMBDA1"], new["SL_LAMBDA2"], new["SL_LAMBDA3"]
    if name in ("SL_LAMBDA1", "SL_LAMBDA2", "SL_LAMBDA3") and not l1 * l2 > l3:
        return False, f"{name}: needs SL_LAMBDA1*SL_LAMBDA2 > SL_LAMBDA3 (Hurwitz)"
    for ax in "XYZ":
        lo, hi = new[f"SAF_VMIN_{ax}"], new[f"SAF_VMAX_{ax}"]
        if name in (f"SAF_VMIN_{ax}", f"SAF_VMAX_{ax}") and not lo < hi:
            return False, f"{name}: needs SAF_VMIN_{ax} < SAF_VMAX_{ax}"
    # the config schema's rules too (hil.core.config): a planned flight must not trip
    if name in ("LIM_TILT_RAD", "SAF_TILT_DEG") and not (
            new["LIM_TILT_RAD"] < math.radians(new["SAF_TILT_DEG"])):
        return False, f"{name}: needs LIM_TILT_RAD below SAF_TILT_DEG (in rad)"
    if name in ("LIM_RATE_MAX", "SAF_RATE_MAX") and not new["LIM_RATE_MAX"] < new["SAF_RATE_MAX"]:
        return False, f"{name}: needs LIM_RATE_MAX < SAF_RATE_MAX"
    return True, "ok"


def to_flat(values: Mapping[str, float], base_cfg: Mapping[str, Any] | None = None
            ) -> dict[str, Any]:
    """The dotted config keys for ``values`` (list keys rebuilt whole from ``base_cfg``)."""
    flat: dict[str, Any] = {}
    for p in PARAMS:
        if p.name not in values:
            continue
        v = float(values[p.name])
        if p.index is None:
            flat[p.key] = v
        else:
            if p.key not in flat:
                try:
                    flat[p.key] = [float(x) for x in _get(base_cfg or {}, p.key)]
                except (KeyError, TypeError, ConfigError):
                    n = 1 + max(q.index or 0 for q in PARAMS if q.key == p.key)
                    flat[p.key] = [0.0] * n
            flat[p.key][p.index] = v
    return flat


def to_overlay(values: Mapping[str, float], base_cfg: Mapping[str, Any] | None = None
               ) -> dict[str, Any]:
    """Nested dict of the dotted keys for ``values`` (a config overlay's shape)."""
    return nested(to_flat(values, base_cfg))


def apply_to_config(cfg: RigConfig, values: Mapping[str, float]) -> RigConfig:
    """``cfg`` with the parameter values written to their keys, through the config's own
    rules (``RigConfig.replace``: a ConfigError names a value they refuse)."""
    return cfg.replace(to_flat(values, cfg))


def _toml_value(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def _toml_lines(d: Mapping[str, Any], prefix: str = "") -> list[str]:
    lines: list[str] = []
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in d.items() if isinstance(v, dict)}
    if scalars and prefix:
        lines.append(f"[{prefix}]")
    for k, v in scalars.items():
        lines.append(f"{k} = {_toml_value(v)}")
    if scalars:
        lines.append("")
    for k, v in tables.items():
        lines.extend(_toml_lines(v, f"{prefix}.{k}" if prefix else k))
    return lines


def save(path: str | Path, values: Mapping[str, float],
         base_cfg: Mapping[str, Any] | None = None) -> Path:
    """Write ``values`` as a TOML config overlay, atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "# hil-run parameters saved by MAV_CMD_PREFLIGHT_STORAGE; a config overlay\n"
    text += "\n".join(_toml_lines(to_overlay(values, base_cfg))) + "\n"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# one name per cross rule of check_value, the one hil.core.config's schema names too
CROSS_BLAME = ("SL_LAMBDA3", "SAF_VMIN_X", "SAF_VMIN_Y", "SAF_VMIN_Z", "LIM_TILT_RAD",
               "LIM_RATE_MAX")


class ParamsFileError(FileKeyError):
    """A bad saved parameter file: one line naming the file and the key."""

    def __init__(self, path: str | Path, key: str, message: str) -> None:
        super().__init__("params file", path, key, message)


def _leaves(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_leaves(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out


def load_file(path: str | Path) -> dict[str, float]:
    """Parameter values of a saved overlay, every one checked before any is used: a key
    that is no parameter's, a value of the wrong type or length, out of its range or
    breaking a cross rule is a :class:`ParamsFileError` naming the file and the key.
    Parameters the file lacks are simply absent."""
    try:
        data = load_toml(path)
    except ConfigError as exc:
        raise ParamsFileError(path, "", exc.detail) from None
    keys = {p.key: [q for q in PARAMS if q.key == p.key] for p in PARAMS}
    out: dict[str, float] = {}
    for dotted, v in _leaves(data):
        specs = keys.get(dotted)
        if specs is None:
            raise ParamsFileError(path, dotted, "not a MAVLink parameter's key")
        listed = specs[0].index is not None
        n = 1 + max(q.index or 0 for q in specs)
        if listed and not (isinstance(v, list) and len(v) == n):
            raise ParamsFileError(path, dotted, f"expected a list of {n} numbers, got {v!r:.80}")
        for spec in specs:
            x = v[spec.index] if listed else v
            label = f"{dotted}[{spec.index}]" if listed else dotted
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ParamsFileError(path, label, f"expected a number, got {x!r:.80}")
            out[spec.name] = float(x)
    def label(name: str) -> str:
        spec = BY_NAME[name]
        return f"{spec.key}[{spec.index}]" if spec.index is not None else spec.key

    for name, x in out.items():  # each value's own range first, then the rules between
        spec = BY_NAME[name]
        if not math.isfinite(x):
            raise ParamsFileError(path, label(name), f"{name}: value must be finite")
        if not spec.lo <= x <= spec.hi:
            raise ParamsFileError(path, label(name), f"{name}={x:.6g} outside "
                                  f"[{spec.lo:g}, {spec.hi:g}] {spec.unit}")
    current = initial_values(None)
    current.update(out)
    for name in CROSS_BLAME:  # the name the config schema blames for the same rule
        ok, why = check_value(name, current[name], current)
        if not ok:
            raise ParamsFileError(path, label(name), why)
    return out

"""The config schema (issue #16, deliver 1): every key of configs/default.toml has a
type and a rule, a value past either end of a range is refused naming the key, and the
rules between keys refuse with one line naming the key to change."""

from __future__ import annotations

import json
import math
import os
from typing import Any

import pytest

from hil.core import config as C


def _leaves(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


SHIPPED = _leaves(C.load_toml(C.DEFAULT_CONFIG))
RULES = C.rules()


def test_every_shipped_key_has_a_rule_and_every_rule_a_key() -> None:
    assert sorted(set(SHIPPED) - set(RULES)) == []  # a new key needs its rule
    assert sorted(set(RULES) - set(SHIPPED)) == []  # a rule for a key that is gone
    for key, rule in RULES.items():
        if rule.kind in ("range", "above"):
            assert rule.what, f"{key}: say what it is (and its unit)"
        if rule.kind == "bool":
            assert isinstance(SHIPPED[key], bool), key


def _outside(key: str, rule: C.Rule) -> list[Any]:
    """Values just past each end of a numeric rule, of the key's own type."""
    lo, hi = rule.bound
    whole = isinstance(SHIPPED[key], int) or (isinstance(SHIPPED[key], list) and all(
        isinstance(v, int) for v in SHIPPED[key]) and SHIPPED[key] != [])
    if key == "executive.cpus":
        whole = True
    if whole:
        below = math.floor(lo) - 1 if rule.kind == "range" else math.floor(lo)
        return [below, math.ceil(hi) + 1]
    step = max(abs(hi), 1.0) * 1e-6
    below = lo - max(abs(lo), 1.0) * 1e-6 if rule.kind == "range" else lo
    return [below, hi + step, math.nan, math.inf]


NUMERIC = [(k, r) for k, r in RULES.items() if r.kind in ("range", "above")]


@pytest.mark.parametrize("key, rule", NUMERIC, ids=[k for k, _ in NUMERIC])
def test_a_value_past_either_end_is_refused_naming_the_key(key: str, rule: C.Rule) -> None:
    shipped = SHIPPED[key]
    for bad in _outside(key, rule):
        value: Any = ([bad] * len(shipped) if shipped else [bad]) if isinstance(
            shipped, list) else bad
        with pytest.raises(C.ConfigError) as e:
            C.validate(C.overlay(C.load_toml(C.DEFAULT_CONFIG), C.nested({key: value})))
        assert key in str(e.value) and "\n" not in str(e.value), (key, bad)


def test_text_choice_and_format_rules() -> None:
    bad = {
        "robot.name": ["", "x" * 65, "bee\n1"],
        "vicon.bind": ["not-an-ip", "::1", "256.1.1.1"],
        "vicon.allowlist": ["not-an-ip", "", "1.2.3.4/99"],
        "vicon.object": ["", "x" * 25, "a\x00b", "ü" * 13],
        "sim.start": ["sideways"],
        "safety.actuator_sat_flags": [["rail", "nope"]],
        "mavlink.url": ["", "u" * 300],
        "recorder.directory": [""],
        "can.channel": ["tab\there"],
    }
    for key, values in bad.items():
        for v in values:
            with pytest.raises(C.ConfigError, match=key.replace(".", r"\.")):
                C.load_config(overrides=[f"{key}={_toml(v)}"])


def _toml(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)  # JSON's string escapes (\uXXXX, \n, \t) are TOML's too
    return repr(v)


def test_a_list_of_names_takes_any_number_of_them() -> None:
    cfg = C.load_config(overrides=['safety.actuator_sat_flags=["rail"]'])
    assert cfg["safety"]["actuator_sat_flags"] == ["rail"]
    assert C.load_config(overrides=["safety.actuator_sat_flags=[]"])


CROSS = [
    (["robot.unknowns_draw.torque_offset_frac=[0.3, 0.1]"],
     "robot.unknowns_draw.torque_offset_frac", "lo <= hi"),
    (["dac.range_V=[3.0, 0.0]"], "dac.range_V", "lo < hi"),
    (["safety.volume_min_m=[0.2, -0.15, -0.02]"], "safety.volume_min_m[0]", "empty geofence"),
    (["safety.volume_max_m=[0.15, 0.15, -0.03]"], "safety.volume_min_m[2]", "empty geofence"),
    (["controller.single_loop.lambda3=1e6"], "controller.single_loop.lambda3", "Hurwitz"),
    (["limits.tilt_max_rad=1.2"], "limits.tilt_max_rad", "safety.tilt_max_deg"),
    (["safety.tilt_max_deg=30.0"], "limits.tilt_max_rad", "safety.tilt_max_deg"),
    (["limits.rate_max_rad_s=50.0"], "limits.rate_max_rad_s", "safety.rate_max_rad_s"),
    (["estimator.pos_cutoff_hz=5000.0"], "estimator.pos_cutoff_hz", "Nyquist"),
    (["plant.flap_freq_hz=5000.0"], "plant.flap_freq_hz", "Nyquist"),
    (["sim.dt_s=1e-3", "drive.flap_freq_hz=200.0"], "drive.flap_freq_hz", "ticks per wingbeat"),
    (["sim.dt_s=1e-3", "vicon.rate_hz=2000.0"], "vicon.rate_hz", "more frames than ticks"),
    (["vicon.buffer_size=100"], "vicon.buffer_size", "block_size"),
    (["vicon.n_slots=4"], "vicon.n_slots", "in flight"),
    (["vicon.latency_s=0.1", "vicon.rate_hz=1000.0"], "vicon.n_slots", "in flight"),
    (["amplifier.watchdog_timeout_s=1e-4"], "amplifier.watchdog_timeout_s", "two ticks"),
    (["dac.ring_slots=16"], "dac.ring_slots", "watchdog"),
    (["dac.max_rate_hz=1000.0"], "dac.max_rate_hz", "tick rate"),
    (["recorder.ring_rows=1000"], "recorder.ring_rows", "two flush periods"),
    (["recorder.ring_rows=10000", "recorder.flush_s=1.0"], "recorder.ring_rows",
     "two flush periods"),
    (["executive.margin_us=100.0"], "executive.margin_us", "tick period"),
    (["can.heartbeat_timeout_s=0.01"], "can.heartbeat_timeout_s", "can.heartbeat_s"),
    (["can.watchdog_s=0.001"], "can.watchdog_s", "SETPOINT period"),
    (["safety.post_cutoff_s=0.001"], "safety.post_cutoff_s", "outputs_safe_s"),
]


@pytest.mark.parametrize("sets, key, says", CROSS, ids=[" ".join(s) for s, _, _ in CROSS])
def test_rules_between_keys_refuse_in_one_line(sets: list[str], key: str, says: str) -> None:
    with pytest.raises(C.ConfigError) as e:
        C.load_config(overrides=sets)
    assert e.value.key == key and says in str(e.value) and "\n" not in str(e.value)


def test_the_cross_rules_pass_at_their_edges() -> None:
    """Each rule's boundary on the allowed side still loads (the rules are not off by one)."""
    C.load_config(overrides=["robot.unknowns_draw.torque_offset_frac=[0.2, 0.2]",
                             "dac.ring_slots=50", "recorder.ring_rows=2000",
                             "safety.post_cutoff_s=0.002", "vicon.n_slots=8",
                             "vicon.buffer_size=512", "executive.margin_us=99.0"])


def test_sat_flag_choices_are_the_supervisors() -> None:
    from hil.runtime.safety import SAT_FLAG_BITS  # the names' owner (layer 2)

    assert sorted(C.rule("safety.actuator_sat_flags").bound) == sorted(SAT_FLAG_BITS)


def test_every_mavlink_parameter_range_lies_within_the_schema() -> None:
    """A value a ground station may set is one the config accepts (one schema)."""
    from hil.daemon.params import PARAMS  # the table's owner (layer 4)

    for p in PARAMS:
        r = C.rule(p.key)
        lo, hi = r.bound
        assert r.kind in ("range", "above"), p.name
        assert (lo <= p.lo if r.kind == "range" else lo < p.lo) and p.hi <= hi, (
            p.name, (p.lo, p.hi), r)


def test_unreadable_toml_files_are_one_line_naming_the_file(tmp_path) -> None:
    cases = {
        "binary.toml": b"\xff\xfe\x00garbage",
        "bad.toml": b"[sim\nseed = ",
        "deep.toml": b"a = " + b"[" * 5000 + b"]" * 5000,
        "big.toml": b"# " + b"x" * (C.MAX_TOML_BYTES + 1),
    }
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(C.ConfigError) as e:
            C.load_config([p])
        assert str(p) in str(e.value) and "\n" not in str(e.value), name
    with pytest.raises(C.ConfigError, match="is a directory, not a regular file"):
        C.load_config([tmp_path])
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    for path, what in ((fifo, "a FIFO"), ("/dev/zero", "a character device")):
        with pytest.raises(C.ConfigError, match=f"is {what}, not a regular file"):
            C.load_config([path])  # refused by name: never read, never waited on
    with pytest.raises(C.ConfigError, match="file not found"):
        C.load_config([tmp_path / "absent.toml"])


def test_replace_shares_all_but_the_path_and_checks_as_overlay_does():
    from hil.core.config import ConfigError, RigConfig, load_config

    base = load_config()
    before = json.dumps(base.plain(), sort_keys=True)
    cfg = base.replace({"sim.seed": 7, "vicon.latency_s": 0.006})
    assert isinstance(cfg, RigConfig)
    assert cfg["sim"]["seed"] == 7 and cfg["vicon"]["latency_s"] == 0.006
    assert json.dumps(base.plain(), sort_keys=True) == before  # the base is untouched
    assert cfg._data["robot"] is base._data["robot"] and cfg._data["sim"] is not base._data["sim"]
    for values, says in [({"sim.nope": 1}, "unknown key"), ({"nope.x": 1}, "unknown key"),
                         ({"sim": 1}, "table"), ({"sim.seed": 1.5}, "whole number")]:
        with pytest.raises(ConfigError, match=says):
            base.replace(values)
    with pytest.raises(ConfigError, match="vicon.latency_s"):  # its rule, as validate's
        base.replace({"vicon.latency_s": -1.0})
    # a rule between keys still holds for a changed key
    with pytest.raises(ConfigError, match="recorder.ring_rows"):
        base.replace({"recorder.ring_rows": 64})


def test_a_checked_config_is_the_only_kind_read_and_it_cannot_be_edited():
    """Deliver 5: parsed and checked once at the edge; a raw dict never reaches a reader,
    a checked one cannot be changed behind its checks, and a list handed out is a copy."""
    from hil.core.config import RigConfig, Section, load_config, require, section, validate

    cfg = load_config()
    raw = cfg.plain()
    for read in (lambda c: require(c, "sim.dt_s"), lambda c: section(c, "robot")):
        with pytest.raises(TypeError, match="must be a RigConfig"):
            read(raw)
    with pytest.raises(TypeError, match="built by hand"):
        RigConfig(raw)
    with pytest.raises(TypeError, match="built by hand"):
        Section(raw["robot"], "robot")
    with pytest.raises(TypeError):
        cfg["sim"]["seed"] = 2  # type: ignore[index]
    with pytest.raises(TypeError, match="read-only"):
        cfg._data = raw  # type: ignore[misc]
    inertia = cfg["robot"]["inertia_kg_m2"]
    inertia[0] = 1e9
    assert require(cfg, "robot.inertia_kg_m2")[0] < 1.0
    # validate is the only door: a whole config, every key, nothing unknown, a copy
    del raw["robot"]["mass_kg"]
    with pytest.raises(C.ConfigError, match="robot.mass_kg': missing"):
        validate(raw)
    raw = cfg.plain()
    raw["robot"]["spare"] = 1
    with pytest.raises(C.ConfigError, match="robot.spare': unknown key"):
        validate(raw)
    raw = cfg.plain()
    raw["robot"]["mass_kg"] = -1.0
    with pytest.raises(C.ConfigError, match="robot.mass_kg"):
        validate(raw)
    raw["robot"]["mass_kg"] = 1e-4
    checked = validate(raw)
    raw["robot"]["mass_kg"] = -1.0
    assert checked["robot"]["mass_kg"] == 1e-4

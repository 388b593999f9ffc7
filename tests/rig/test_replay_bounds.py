"""hil-replay treats a recording as hostile: its sha256 covers everything (arrays,
config, the flight's text, estimates, summary), and every length is checked before a
byte of it reaches the compiled replay (an edited rec_len once wrote past a 2048-byte
buffer; the sha256 is no signature, so the bounds hold for a re-hashed file too)."""

from __future__ import annotations

import numpy as np
import pytest

import configs
import hil.rig.replay as replay_mod
from hil.core.config import load_config
from hil.rig.replay import FORMAT_V2, RecordingError, recording_digest, replay
from hil.runtime.flightlog import L_T, LOG_N


def _recording(n_dgrams: int = 20, width: int = 64) -> dict:
    cfg = load_config()
    rows = np.zeros((30, LOG_N))
    rows[:, L_T] = np.arange(30) * cfg["sim"]["dt_s"]
    d = {"meta": {"config": cfg, "flight": "hover", "format": FORMAT_V2,
                  "flight_toml": (configs.path("flights", "hover.toml")).read_text(),
                  "flight_name": "hover", "summary": {"rms_cm": {"x": 0.1}}},
         "rows": rows, "rec_tick": np.arange(n_dgrams, dtype=np.int64),
         "rec_len": np.full(n_dgrams, 40, np.int64),
         "rec_bytes": np.zeros((n_dgrams, width), np.uint8),
         "events": np.zeros((0, 4), np.int64)}
    return _sealed(d)


def _sealed(d: dict) -> dict:
    d["meta"]["sha256"] = recording_digest(d, d["meta"])
    return d


@pytest.mark.parametrize("edit, says", [
    (lambda d: d["rec_len"].__setitem__(10, 100_000), "length"),
    (lambda d: d["rec_len"].__setitem__(10, 2**40), "length"),
    (lambda d: d["rec_len"].__setitem__(3, -5), "length"),
    (lambda d: d.__setitem__("rec_len", d["rec_len"][:5]), "disagree"),
    (lambda d: d.__setitem__("rec_bytes", d["rec_bytes"][:4]), "rows for"),
    (lambda d: d.__setitem__("events", np.zeros((2, 3), np.int64)), "events"),
    (lambda d: d["rows"].__setitem__((4, L_T), np.nan), "time"),
])
def test_a_bad_length_is_refused_before_the_compiled_replay(monkeypatch, edit, says):
    def never(*a, **k):
        raise AssertionError("the compiled replay ran on an unchecked recording")

    monkeypatch.setattr(replay_mod, "replay_ticks", never)
    data = _recording()
    edit(data)
    with pytest.raises(RecordingError, match=says):
        replay(_sealed(data))


def test_a_sound_recording_replays():
    _, rep = replay(_recording())
    assert rep.message  # it ran to the comparison (not identical: the rows are made up)


@pytest.mark.parametrize("edit", [
    lambda d: d["meta"]["config"]["vicon"].__setitem__("latency_s", 0.005),
    lambda d: d["meta"]["summary"]["rms_cm"].__setitem__("x", 0.0),
    lambda d: d["meta"].__setitem__("flight_toml", d["meta"]["flight_toml"] + "\n# x"),
    lambda d: d["rec_bytes"].__setitem__((3, 7), 1),
    lambda d: d["rows"].__setitem__((5, 2), 1.0),
], ids=["config", "summary", "flight", "datagram", "row"])
def test_any_edit_is_caught_before_anything_runs(monkeypatch, edit):
    def never(*a, **k):
        raise AssertionError("the compiled replay ran on a tampered recording")

    monkeypatch.setattr(replay_mod, "replay_ticks", never)
    data = _recording()
    edit(data)
    _, rep = replay(data)
    assert not rep.identical and rep.message.startswith("TAMPERED")


def test_the_recording_flies_its_own_flight_when_the_file_moved():
    data = _recording()
    data["meta"]["flight"] = "/no/longer/there.toml"
    _, rep = replay(_sealed(data))
    assert not rep.message.startswith("TAMPERED")  # it ran from the embedded text

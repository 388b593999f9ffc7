"""hil-replay treats a recording as hostile: every length is checked before a byte of it
reaches the compiled replay (an edited rec_len once wrote past a 2048-byte buffer)."""

from __future__ import annotations

import numpy as np
import pytest

import hil.rig.replay as replay_mod
from hil.core.config import load_config
from hil.rig.replay import RecordingError, replay
from hil.runtime.flightlog import L_T, LOG_N


def _recording(n_dgrams: int = 20, width: int = 64) -> dict:
    cfg = load_config()
    rows = np.zeros((30, LOG_N))
    rows[:, L_T] = np.arange(30) * cfg["sim"]["dt_s"]
    return {"meta": {"config": cfg, "flight": "hover"}, "rows": rows,
            "rec_tick": np.arange(n_dgrams, dtype=np.int64),
            "rec_len": np.full(n_dgrams, 40, np.int64),
            "rec_bytes": np.zeros((n_dgrams, width), np.uint8),
            "events": np.zeros((0, 4), np.int64)}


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
        replay(data)


def test_a_sound_recording_replays():
    _, rep = replay(_recording())
    assert rep.message  # it ran to the comparison (not identical: the rows are made up)

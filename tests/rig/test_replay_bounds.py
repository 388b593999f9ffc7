"""hil-replay treats a recording as hostile: its sha256 covers everything (arrays,
config, the flight's text, estimates, summary), and every length is checked before a
byte of it reaches the compiled replay (an edited rec_len once wrote past a 2048-byte
buffer; the sha256 is no signature, so the bounds hold for a re-hashed file too)."""

from __future__ import annotations

import numpy as np
import pytest

import hil.rig.replay as replay_mod
from hil.rig.replay import RecordingError, replay
from hil.runtime.flightlog import L_T, LOG_N
from tests.support.recordings import recording as _recording
from tests.support.recordings import saved as _saved
from tests.support.recordings import sealed as _sealed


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


def test_a_saved_recording_loads_back_exactly(tmp_path):
    from hil.rig.replay import load_recording

    d, p = _saved(tmp_path)
    back = load_recording(p)
    for k in ("rows", "rec_tick", "rec_len", "rec_bytes", "events"):
        assert back[k].dtype == d[k].dtype and back[k].shape == d[k].shape, k
        assert back[k].tobytes() == d[k].tobytes(), k
    _, rep = replay(back)
    assert not rep.message.startswith("TAMPERED"), rep.message


@pytest.mark.parametrize("edit, says", [
    (lambda d: d["meta"].__setitem__("config", [1, 2]), "not a table"),
    (lambda d: d["meta"]["config"]["dac"].__setitem__("ring_slots", 10**10), "dac.ring_slots"),
    (lambda d: d["meta"]["config"]["sim"].pop("seed"), "sim.seed"),
    (lambda d: d["meta"]["config"]["sim"].__setitem__("nope", 1), "nope"),
    (lambda d: d["meta"].__setitem__("estimates", {"eps_x_rad": 9}), "estimates"),
    (lambda d: d["meta"].__setitem__("summary", {"duration_s": -1.0}), "not a length"),
    (lambda d: d["meta"].__setitem__("summary", {"duration_s": "long"}), "duration"),
    (lambda d: d["meta"].__setitem__("flight_toml", "[" * 5000), "embedded flight"),
    (lambda d: d["meta"].__setitem__("flight_toml", 7), "flight_toml"),
])
def test_a_rehashed_hostile_meta_is_refused_in_one_line(monkeypatch, edit, says):
    """The sha256 is no signature: an edited meta re-sealed gets past it, and is then held
    to the same schema as any input (it used to reach build_runtime: KeyError, MemoryError)."""
    def never(*a, **k):
        raise AssertionError("the compiled replay ran on an unchecked recording")

    monkeypatch.setattr(replay_mod, "replay_ticks", never)
    data = _recording()
    edit(data)
    with pytest.raises(RecordingError) as e:
        replay(_sealed(data))
    assert says in str(e.value) and "\n" not in str(e.value), str(e.value)


REC_FUZZ = 300  # seeded; each case that loads is replayed (~10 ms); ~5 s here
REC_FUZZ_S = 40.0


def test_fuzzed_recordings_are_refused_cleanly_or_replay(tmp_path):
    """Damaged bytes of a saved recording: load_recording refuses them in one line
    (RecordingError), or what loads replays to a verdict (identical, differs, tampered)
    or is refused by replay's own checks; never another exception, never a crash."""
    from hil.rig.replay import load_recording
    from tests.support import fuzz

    _, good_path = _saved(tmp_path)
    good = good_path.read_bytes()
    rng = np.random.default_rng(1616)
    p = tmp_path / "fuzz.npz"
    refused = replayed = 0
    for i in fuzz.cases(REC_FUZZ, REC_FUZZ_S):
        p.write_bytes(fuzz.mutate_bytes(rng, good))
        try:
            data = load_recording(p)
            _, rep = replay(data)
        except RecordingError as e:
            assert str(e) and "\n" not in str(e), (i, str(e))
            refused += 1
            continue
        assert rep.message, i
        replayed += 1
    print(f"recording fuzz, bytes: {refused} refused, {replayed} replayed")
    assert refused > 100, (refused, replayed)


def _edit_arrays(rng: np.random.Generator, d: dict) -> None:
    """One hostile edit of a recording's content (what a re-sealing attacker can do)."""
    import json

    from tests.support import fuzz

    k = int(rng.integers(6))
    if k == 0:
        d["rec_len"][int(rng.integers(len(d["rec_len"])))] = int(rng.choice(
            [-1, 0, 41, 64, 65, 2048, 10**6, 2**40, -2**62]))
    elif k == 1:
        d["rec_tick"][int(rng.integers(len(d["rec_tick"])))] = int(rng.integers(-10**9, 10**9))
    elif k == 2:
        d["rows"][int(rng.integers(len(d["rows"]))), int(rng.integers(LOG_N))] = float(
            rng.choice([np.nan, np.inf, -1e308, 1e9, 0.0]))
    elif k == 3:
        d["events"] = rng.integers(-5, 40, size=(int(rng.integers(0, 4)), 4)).astype(np.int64)
    elif k == 4:
        d["rec_bytes"] = rng.integers(0, 256, size=d["rec_bytes"].shape, dtype=np.uint8)
    else:
        text = fuzz.mutate_text(rng, json.dumps(d["meta"], indent=1))
        try:
            d["meta"] = json.loads(text)
        except ValueError:
            pass


REC_EDITS = 200  # seeded; most replay (~5 ms each)


def test_fuzzed_recording_contents_are_refused_cleanly_or_replay():
    """Edited content, half of it re-sealed (the sha256 is no signature): every case is
    refused in one line or replays to a verdict, and the compiled replay never reads out
    of bounds (it would crash the process, not fail an assertion)."""
    import copy

    from tests.support import fuzz

    base = _recording()
    rng = np.random.default_rng(16)
    refused = tampered = replayed = 0
    for i in fuzz.cases(REC_EDITS, REC_FUZZ_S):
        d = copy.deepcopy(base)
        _edit_arrays(rng, d)
        if i % 2 and isinstance(d["meta"], dict):
            _sealed(d)
        if not isinstance(d["meta"], dict):
            continue
        try:
            _, rep = replay(d)
        except RecordingError as e:
            assert "\n" not in str(e), str(e)
            refused += 1
            continue
        tampered += rep.message.startswith("TAMPERED")
        replayed += not rep.message.startswith("TAMPERED")
    print(f"recording fuzz, content: {refused} refused, {tampered} tampered, {replayed} replayed")
    assert refused > 3 and tampered > 10 and replayed > 10, (refused, tampered, replayed)

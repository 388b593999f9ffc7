"""Recordings whose every byte counts (#25 item 4): the v3 digest covers the format, the
arrays and the canonical metadata, stored in that one form; duplicate keys are refused;
replay recomputes what the summary claims; a lab key signs. Every one-bit flip of a
whole saved recording is refused or leaves its content exactly as written."""

from __future__ import annotations

import io
import json
import os
import zipfile

import numpy as np
import pytest

from hil.rig.recording_seal import FORMAT_V3, canonical, content_digest, digest_v3
from hil.rig.replay import FORMAT_V2, RecordingError, load_recording, replay
from tests.support.recordings import replayable, saved

ARRAYS = ("rows", "rec_tick", "rec_len", "rec_bytes", "events")


def _rewrite_meta(path, raw: bytes) -> None:
    """The file with its meta member's bytes replaced (everything else as it was)."""
    with np.load(path) as z:
        members = {k: z[k] for k in ARRAYS}
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(raw, np.uint8), **members)
    path.write_bytes(buf.getvalue())


def _meta_bytes(path) -> bytes:
    with np.load(path) as z:
        return bytes(z["meta"])


@pytest.fixture
def good(tmp_path):
    d, p = saved(tmp_path, replayable())
    _, rep = replay(load_recording(p))
    assert rep.identical and rep.claims == [], rep.message
    return d, p


def test_a_saved_recording_is_v3_in_canonical_form(good):
    _, p = good
    raw = _meta_bytes(p)
    meta = json.loads(raw)
    assert meta["format"] == FORMAT_V3 and raw == canonical(meta)


def test_a_duplicate_key_placed_first_is_refused(good):
    _, p = good
    raw = _meta_bytes(p)
    _rewrite_meta(p, b'{"config":{"sim":{}},' + raw[1:])  # a second "config", first
    with pytest.raises(RecordingError, match="the key 'config' twice"):
        load_recording(p)


@pytest.mark.parametrize("edit", [
    lambda raw: raw.replace(b'","', b'", "', 1),  # a space: parses the same
    lambda raw: json.dumps(json.loads(raw), sort_keys=False).encode(),  # keys reordered
    lambda raw: raw + b"\n",
], ids=["space", "order", "newline"])
def test_an_edit_that_parses_the_same_is_refused(good, edit):
    _, p = good
    _rewrite_meta(p, edit(_meta_bytes(p)))
    with pytest.raises(RecordingError, match="canonical form"):
        load_recording(p)


def _resealed(p, change) -> dict:
    """Load, change the metadata, recompute the unkeyed digest as anyone can."""
    data = load_recording(p)
    change(data["meta"])
    data["meta"]["sha256"] = digest_v3(tuple(data[k] for k in ARRAYS), data["meta"])
    return data


@pytest.mark.parametrize("claim, change", [
    ("ticks", lambda m: m["summary"].__setitem__("ticks", 99)),
    ("digest", lambda m: m["summary"].__setitem__("digest", "0" * 64)),
    ("datagrams.recorded", lambda m: m["summary"]["datagrams"].__setitem__("recorded", 1)),
    ("sim_s", lambda m: m["summary"].__setitem__("sim_s", 1.0)),
    ("cutoff", lambda m: m["summary"].__setitem__("cutoff", {"cause": "kill"})),
])
def test_a_resealed_claim_that_replay_recomputes_is_named(good, claim, change):
    _, p = good
    _, rep = replay(_resealed(p, change))
    assert not rep.identical and any(c.startswith(claim) for c in rep.claims), rep.claims
    assert "claims differ" in rep.message


def test_an_older_format_is_refused_unless_forced(good):
    _, p = good
    data = load_recording(p)
    data["meta"]["format"] = "robobee-hil realtime recording v1"
    data["meta"]["sha256"] = content_digest(*(data[k] for k in ARRAYS))  # v1: arrays only
    with pytest.raises(RecordingError, match="v1"):
        replay(data)
    _, rep = replay(data, force=True)
    assert rep.message


def test_a_v2_recording_still_replays(good):
    from hil.rig.replay import recording_digest

    _, p = good
    data = load_recording(p)
    data["meta"]["format"] = FORMAT_V2
    data["meta"]["sha256"] = recording_digest(data, data["meta"])
    _, rep = replay(data)
    assert rep.identical, rep.message


def test_a_signed_recording_checks_with_its_key_only(tmp_path):
    key, other = os.urandom(32), os.urandom(32)
    _, p = saved(tmp_path, replayable(), key=key)
    data = load_recording(p)
    _, rep = replay(data, key=key)
    assert rep.identical and rep.signature == "verified"
    _, rep = replay(load_recording(p), key=other)
    assert not rep.identical and "signature" in rep.message
    _, rep = replay(load_recording(p))
    assert rep.identical and rep.signature == "not checked" and "not checked" in rep.message
    # a re-hashed edit keeps the old signature: refused with the key
    resealed = _resealed(p, lambda m: m["config"]["sim"].__setitem__("seed", 7))
    _, rep = replay(resealed, key=key)
    assert rep.message.startswith("TAMPERED")


def test_a_key_given_for_an_unsigned_recording_is_refused(good):
    _, p = good
    with pytest.raises(RecordingError, match="not signed"):
        replay(load_recording(p), key=os.urandom(32))


def test_every_bit_flip_of_a_whole_file_is_refused_or_changes_nothing(good, tmp_path):
    """One bit flipped at every offset of a saved recording (about 18 KB): the file is
    refused, or the flip was in bytes that carry no content (a zip timestamp) and what
    loads is exactly what was written, so replay's verdict cannot be about other rows
    or metadata."""
    from hil.rig.replay import _digest_ok

    d, p = good
    data0 = p.read_bytes()
    want = load_recording(p)
    q = tmp_path / "flip.npz"
    refused = same = 0
    for off in range(len(data0)):
        b = bytearray(data0)
        b[off] ^= 1 << (off % 8)
        q.write_bytes(bytes(b))
        try:
            got = load_recording(q)
        except RecordingError as e:
            assert "\n" not in str(e)
            refused += 1
            continue
        if not _digest_ok(got, got["meta"]):
            refused += 1  # replay says TAMPERED and replays nothing
            continue
        assert got["meta"] == want["meta"], off
        for k in ARRAYS:
            assert got[k].dtype == want[k].dtype and got[k].tobytes() == want[k].tobytes(), off
        same += 1
    print(f"{len(data0)} flips: {refused} refused, {same} left the content unchanged")
    assert refused > 0.9 * len(data0)
    with zipfile.ZipFile(p) as z:
        assert sorted(z.namelist()) == sorted(f"{k}.npy" for k in (*ARRAYS, "meta"))

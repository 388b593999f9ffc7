"""Flight recorder: always np.load-readable, survives SIGKILL up to its last flush."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
import warnings
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import pytest

from hil.core import recorder
from hil.runtime.flightlog import L_CUTOFF, L_T, LOG_DTYPE, LOG_N
from tests.support import REPO, corrupt_logs

WRITER = r"""
import sys, time
import numpy as np
from hil.core.recorder import Recorder
r = Recorder(sys.argv[1], width=4, flush_s=0.05, meta={"flight": "crash"})
i = 0
t_end = time.monotonic() + 20.0       # bounded even if nobody kills us
while time.monotonic() < t_end:
    if r.append(np.full(4, float(i))):
        i += 1
    if i % 200 == 0:
        time.sleep(0.001)
    if i == 3000:
        r.flush()
        print("go", flush=True)
        i += 1
        r.append(np.full(4, 3000.0))
"""


@pytest.mark.rt
def test_sigkill_leaves_a_loadable_log(tmp_path: Path) -> None:
    path = tmp_path / "crash.npy"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            env=env, cwd=REPO)
    try:
        r, _, _ = select.select([proc.stdout], [], [], 60.0)
        assert r, "writer did not start"
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(0.4)  # several flush periods of recording after the forced flush
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(10.0) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
    arr = np.load(path)  # ONE numpy call
    assert arr.ndim == 2 and arr.shape[1] == 4
    n = len(arr)
    assert n >= 3000  # everything up to the last flush before the kill
    np.testing.assert_array_equal(arr[:, 0], np.arange(n, dtype=float))
    np.testing.assert_array_equal(arr[:, 3], arr[:, 0])
    full = recorder.load(path)
    assert len(full) >= n
    np.testing.assert_array_equal(full[:, 0], np.arange(len(full), dtype=float))
    side = recorder.read_sidecar(path)
    assert side is not None and side["closed"] is False and side["meta"]["flight"] == "crash"
    from hil.cli import log as hil_log  # the CLI reads it too (its own tests: tests/cli)

    assert hil_log.main(["info", str(path)]) == 0


def test_clean_close_structured_log(tmp_path: Path) -> None:
    path = recorder.flight_log_path(tmp_path, "traj 1s")
    assert path.name.endswith("-traj_1s.npy")
    rows = np.zeros((500, LOG_N))
    rows[:, L_T] = np.arange(500) * 1e-4
    rows[400:, L_CUTOFF] = 9  # kill
    with recorder.Recorder(path, LOG_N, dtype=LOG_DTYPE, ring_rows=128, flush_s=0.01,
                           fsync=True, meta={"flight": "traj_1s"}) as rec:
        for r in rows:  # ring smaller than the log: the writer must keep up
            while not rec.append(r):
                time.sleep(0.001)
                rec.ctr[recorder.C_DROPPED] -= 1  # retried, not lost
    log = np.load(path)
    assert log.dtype == LOG_DTYPE and len(log) == 500
    np.testing.assert_array_equal(log["t"], rows[:, L_T])
    assert recorder.read_sidecar(path)["closed"] is True
    assert recorder.flight_log_path(tmp_path, "traj 1s") != path  # unique per flight


def test_full_ring_drops_and_counts(tmp_path: Path) -> None:
    rec = recorder.Recorder(tmp_path / "drop.npy", 2, ring_rows=8, flush_s=1.0)
    try:
        assert rec.append_many(np.ones((20, 2))) == 8
        assert rec.dropped == 12
        assert rec.flush() == 8
        assert len(np.load(tmp_path / "drop.npy")) == 8
    finally:
        rec.close()
    assert recorder.read_sidecar(tmp_path / "drop.npy")["dropped"] == 12


def test_compiled_ring_push(tmp_path: Path) -> None:
    rec = recorder.Recorder(tmp_path / "njit.npy", 3, ring_rows=4, flush_s=1.0)
    try:
        row = np.array([1.0, 2.0, 3.0])
        assert [recorder.ring_push(rec.ring, rec.ctr, row * i) for i in range(6)] == [
            True] * 4 + [False] * 2
        rec.flush()
    finally:
        rec.close()
    np.testing.assert_array_equal(np.load(tmp_path / "njit.npy")[:, 0], [0, 1, 2, 3])


def test_a_new_flight_in_a_shared_ring_starts_with_its_own_first_row(tmp_path: Path) -> None:
    """The daemon's ring outlives its flights: after a cut-off the loop goes on pushing
    the latched ticks after that flight's file closed (until the ring is full, then it
    drops them). The next flight's recorder, opened at the ring index the loop marked
    when it took the new reference, holds exactly the new flight's rows, with no drop
    of the previous flight counted against it."""
    ring, ctr = np.zeros((8, 2)), np.zeros(3, np.int64)
    first = recorder.Recorder(tmp_path / "a.npy", 2, ring=ring, ctr=ctr, flush_s=1.0)
    for i in range(5):
        assert recorder.ring_push(ring, ctr, np.array([i, 1.0]))
    first.close()
    for i in range(5, 20):  # the cut-off's latched ticks: nobody drains them
        recorder.ring_push(ring, ctr, np.array([i, 1.0]))
    assert ctr[recorder.C_DROPPED] > 0 and ctr[recorder.C_HEAD] - ctr[recorder.C_TAIL] == 8
    start = int(ctr[recorder.C_HEAD])  # what the loop marks with the new reference
    second = recorder.Recorder(tmp_path / "b.npy", 2, ring=ring, ctr=ctr, start=start,
                               flush_s=1.0)
    for i in range(100, 110):  # more than the ring held: it is free again from start
        assert recorder.ring_push(ring, ctr, np.array([i, 2.0]))
        if i == 105:
            second.flush()
    second.close()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy")[:, 0], range(5))
    b = np.load(tmp_path / "b.npy")
    np.testing.assert_array_equal(b[:, 0], range(100, 110))
    assert np.all(b[:, 1] == 2.0)
    assert recorder.read_sidecar(tmp_path / "b.npy")["dropped"] == 0
    # a start before what an earlier recorder took, or past the head, is clamped
    third = recorder.Recorder(tmp_path / "c.npy", 2, ring=ring, ctr=ctr, start=0)
    third.close()
    assert third.rows_written == 0
    with pytest.raises(ValueError, match="ring handed in"):
        recorder.Recorder(tmp_path / "d.npy", 2, start=0)


def test_load_recovers_rows_after_last_header(tmp_path: Path) -> None:
    path = tmp_path / "tail.npy"
    rec = recorder.Recorder(path, 2, flush_s=1.0)
    rec.append_many(np.arange(10.0).reshape(5, 2))
    rec.flush()
    rec.close()
    with open(path, "ab") as f:  # as if killed between the data write and the header
        f.write(np.array([[10.0, 11.0]]).tobytes() + b"\x00\x01")  # + a torn row
    assert len(np.load(path)) == 5
    with pytest.warns(recorder.RecorderWarning) as got:
        full = recorder.load(path)
    np.testing.assert_array_equal(full, np.arange(12.0).reshape(6, 2))
    said = " | ".join(str(w.message) for w in got)
    assert "1 complete rows after the last checksummed flush" in said and "torn" in said


def test_every_flush_publishes_a_checksum_np_load_ignores(tmp_path: Path) -> None:
    """The running CRC is in the header from the first flush on (a killed writer's file
    verifies), np.load reads the file as before, and a clean file loads without a note."""
    path = tmp_path / "sum.npy"
    rec = recorder.Recorder(path, 3, flush_s=1.0)
    try:
        rec.append_many(np.arange(12.0).reshape(4, 3))
        rec.flush()
        mid = recorder.read(path)  # the writer is still open: as after a SIGKILL
        assert (mid.checksum, mid.counted, mid.notes) == ("verified", 4, [])
        head = path.read_bytes()[:recorder.HEADER_BYTES]
        assert b"# hil-recorder/3 rows=00000000000000000004 crc32=" in head
        assert head.endswith(b" state=o\n")
        rec.append_many(np.arange(6.0).reshape(2, 3))
    finally:
        rec.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RecorderWarning for a clean file
        full = recorder.load(path)
    np.testing.assert_array_equal(full, np.load(path))
    assert len(full) == 6 and recorder.read(path).checksum == "verified"


def test_corrupt_files_are_refused_in_one_line(tmp_path: Path) -> None:
    """Each of the broken kinds (tests/support/corrupt_logs.py) raises CorruptLog, one
    line, before a row is returned: nothing else, nothing loaded silently."""
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    assert recorder.read(tmp_path / "good.npy").checksum == "verified"
    cases = corrupt_logs.build(tmp_path, corrupt_logs.CORRUPT, good)
    for name, p in cases.items():
        with pytest.raises(recorder.CorruptLog) as e:
            recorder.read(p)
        assert str(e.value) and "\n" not in str(e.value), name
    assert len(cases) >= 30


def test_torn_files_recover_every_complete_row_and_say_so(tmp_path: Path) -> None:
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    for name, p in corrupt_logs.build(tmp_path, corrupt_logs.TORN, good).items():
        _, n, k = corrupt_logs.TORN[name]
        got = recorder.read(p)
        want = corrupt_logs.expected_rows(n, k)
        np.testing.assert_array_equal(got.rows.view(np.float64).reshape(-1, LOG_N), want,
                                      err_msg=name)
        assert got.notes, name  # never silent about what the checksum does not cover
        if n < corrupt_logs.ROWS:
            assert got.missing == corrupt_logs.ROWS - n and got.checksum == "unverifiable"
            assert f"recovered {n} of the {corrupt_logs.ROWS} rows" in got.notes[0]
        else:
            assert got.checksum == "verified" and got.recovered == k
        with pytest.raises(recorder.CorruptLog) if n < corrupt_logs.ROWS else nullcontext():
            recorder.read(p, recover=False)  # cut short cannot be read as counted


def _legacy_v2(path: Path, rows: np.ndarray) -> Path:
    """A log as hil-recorder/2 wrote it: a .npy 1.0 header with the checksum comment
    right after the dictionary, then padding."""
    import zlib

    a = rows.view(LOG_DTYPE).reshape(-1)
    crc = zlib.crc32(a.tobytes(), recorder.crc_seed(a.dtype, (), "hil-recorder/2"))
    d = (f"{{'descr': {np.lib.format.dtype_to_descr(a.dtype)!r}, 'fortran_order': False, "
         f"'shape': ({len(a)},), }} # hil-recorder/2 rows={len(a)} crc32={crc:08x}")
    body_len = recorder.HEADER_BYTES - 10
    path.write_bytes(b"\x93NUMPY\x01\x00" + body_len.to_bytes(2, "little")
                     + (d.ljust(body_len - 1) + "\n").encode("latin-1") + a.tobytes())
    return path


def test_a_hil_recorder_2_log_still_verifies_and_its_edits_are_caught(tmp_path: Path) -> None:
    rows = corrupt_logs.good_rows()
    p = _legacy_v2(tmp_path / "v2.npy", rows)
    got = recorder.read(p)
    assert (got.checksum, got.state, got.unverified()) == ("verified", None, [])
    np.testing.assert_array_equal(got.rows, np.load(p))
    data = bytearray(p.read_bytes())
    data[recorder.HEADER_BYTES + 3] ^= 1
    p.write_bytes(bytes(data))
    with pytest.raises(recorder.CorruptLog, match="checksum mismatch"):
        recorder.read(p)


def test_a_log_without_a_checksum_loads_with_a_note(tmp_path: Path) -> None:
    """Logs written before checksums (and plain np.save files) still load, with a note."""
    path = tmp_path / "old.npy"
    rows = corrupt_logs.good_rows()
    np.save(path, rows.view(LOG_DTYPE).reshape(-1))
    got = recorder.read(path)
    assert got.checksum == "absent" and "no checksum" in got.notes[0]
    np.testing.assert_array_equal(got.rows, np.load(path))



FUZZ_CASES = 2000  # seeded; ~1.5 s here, and bounded by FUZZ_SECONDS on a slow machine
FUZZ_SECONDS = 20.0


def _mutate(rng: np.random.Generator, good: bytes) -> bytes:
    """One random damage: bit flips, an overwritten run, a cut, an insertion, a header
    byte, or random bytes, anywhere (the header is a tenth of the file, so half the
    mutations aim at it)."""
    b = bytearray(good)
    kind = int(rng.integers(6))
    at_header = rng.random() < 0.5
    pos = int(rng.integers(recorder.HEADER_BYTES if at_header else len(b)))
    if kind == 0:
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    elif kind == 1:
        n = int(rng.integers(1, 64))
        b[pos:pos + n] = rng.bytes(n)[:len(b) - pos]
    elif kind == 2:
        del b[pos:]
    elif kind == 3:
        b[pos:pos] = rng.bytes(int(rng.integers(1, 40)))
    elif kind == 4:
        b[pos] = int(rng.choice(list(b"0123456789(),'[]: #\n")))
    else:
        b = bytearray(rng.bytes(int(rng.integers(0, 3000))))
    return bytes(b)


def test_fuzzed_logs_are_refused_cleanly_or_loaded_valid(tmp_path: Path) -> None:
    """Seeded damage to a good log: read() either raises CorruptLog (or OSError) or
    returns rows it can vouch for. A load with no note must be the good log bit for bit
    (the CRC let nothing through); one with notes must name what is unverified. Never
    any other exception, never more memory than the file."""
    good_path = corrupt_logs.write_good(tmp_path / "good.npy")
    good = good_path.read_bytes()
    want = recorder.read(good_path).rows
    rng = np.random.default_rng(1616)
    p = tmp_path / "fuzz.npy"
    refused = clean = noted = 0
    t_end = time.monotonic() + FUZZ_SECONDS
    for i in range(FUZZ_CASES):
        if time.monotonic() > t_end:
            break
        data = _mutate(rng, good)
        p.write_bytes(data)
        try:
            got = recorder.read(p)
        except recorder.CorruptLog as e:
            assert str(e) and "\n" not in str(e), i
            refused += 1
            continue
        assert got.rows.nbytes <= len(data), i
        if got.notes:
            noted += 1
            assert got.checksum in ("unverifiable", "absent") or got.recovered or got.torn_bytes
        else:
            clean += 1
            assert got.checksum == "verified"
            assert got.rows.tobytes() == want.tobytes(), i  # nothing altered got through
    print(f"fuzz: {refused} refused, {clean} clean, {noted} with notes")
    assert refused + clean + noted >= min(FUZZ_CASES, 100)
    assert refused > 0 and noted > 0  # both sides of the property were exercised


def _field_at() -> int:
    """Where the header's fixed checksum field starts."""
    return recorder.HEADER_BYTES - 1 - recorder.FIELD_BYTES


def test_the_checksum_field_cannot_be_edited_away(tmp_path: Path) -> None:
    """Every byte of the fixed field, and the header's version, changed one at a time:
    the file is refused or still verified for the original rows, never read as a file
    without a checksum (which would only warn)."""
    good = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    want = recorder.read(tmp_path / "good.npy").rows.tobytes()
    p = tmp_path / "edit.npy"
    at = _field_at()
    offsets = [6, 7, *range(at - 2, recorder.HEADER_BYTES)]  # version, padding, field, \n
    for off in offsets:
        for new in (b" ", b"#", b"0", b"f", b"x", b"\x00"):
            if good[off:off + 1] == new:
                continue
            p.write_bytes(good[:off] + new + good[off + 1:])
            try:
                got = recorder.read(p)
            except recorder.CorruptLog:
                continue
            assert got.checksum == "verified" and got.rows.tobytes() == want, (off, new)


def test_the_field_sits_where_the_reader_requires_it(tmp_path: Path) -> None:
    data = corrupt_logs.write_good(tmp_path / "good.npy").read_bytes()
    assert data[:8] == recorder.MAGIC and data[6] == 2  # .npy version 2.0: this recorder's
    field = data[_field_at():recorder.HEADER_BYTES - 1].decode()
    assert field.startswith("# hil-recorder/3 rows=") and field.endswith("state=c")
    assert np.load(tmp_path / "good.npy").shape == (corrupt_logs.ROWS,)  # numpy reads it


def test_a_writer_that_closes_says_closed_and_one_killed_says_open(tmp_path: Path) -> None:
    r = recorder.Recorder(tmp_path / "a.npy", width=2, flush_s=0.05)
    r.append(np.ones(2))
    r.flush()
    assert recorder.read(r.path).state == "open"  # as a killed writer leaves it
    r.close()
    got = recorder.read(r.path)
    assert got.state == "closed" and got.unverified() == [] and len(got.rows) == 1


@pytest.mark.rt  # mounts a tmpfs (a subprocess)
def test_a_full_disk_mid_flight_marks_the_file_failed(small_disk: Path) -> None:
    """The disk fills while the recorder writes: its thread stops without a traceback,
    says why, and the file's own header says failed (so no reader calls it verified),
    while every row it counts still verifies."""
    r = recorder.Recorder(small_disk / "f.npy", width=LOG_N, flush_s=0.01)
    row = np.arange(LOG_N, dtype=np.float64)
    t_end = time.monotonic() + 20.0
    while r.failed is None and time.monotonic() < t_end:
        r.append(row)
        if r.ctr[recorder.C_HEAD] % 64 == 0:
            time.sleep(0.001)
    assert r.failed is not None and "No space left" in r.failed
    r.close()
    got = recorder.read(r.path)
    assert got.state == "failed"
    assert any("writer failed" in u for u in got.unverified())
    assert 0 < got.counted <= len(got.rows)
    np.testing.assert_array_equal(got.rows[:got.counted].view(np.float64).reshape(-1, LOG_N),
                                  np.tile(row, (got.counted, 1)))


def test_every_bit_flip_of_a_small_log_is_refused_or_verifies_unchanged(tmp_path: Path) -> None:
    """One bit flipped at every offset of a small log (header and its 8 rows) and at
    3000 random offsets of a 200-row one: the
    checksum refuses it, or (a flip in the header's padding, which numpy ignores) it
    verifies with the very rows written. No flip reads as verified with other rows, and
    none turns the check off (a legacy read without a checksum)."""
    small = recorder.write_array(tmp_path / "small.npy",
                                 corrupt_logs.good_rows()[:8].view(LOG_DTYPE).reshape(-1))
    large = corrupt_logs.write_good(tmp_path / "good.npy")
    rng = np.random.default_rng(25)
    for path, offsets in ((small, None), (large, 3000)):
        _flip_each(tmp_path, path.read_bytes(), offsets, rng)


def _flip_each(tmp_path: Path, good: bytes, offsets: int | None,
               rng: np.random.Generator) -> None:
    """Flip one bit at every offset (``offsets`` None) or at that many random ones."""
    (tmp_path / "ref.npy").write_bytes(good)
    want = recorder.read(tmp_path / "ref.npy").rows.tobytes()
    p = tmp_path / "flip.npy"
    refused = unverified = same = 0
    where = range(len(good)) if offsets is None else rng.integers(len(good), size=offsets)
    for off in (int(o) for o in where):
        b = bytearray(good)
        b[off] ^= 1 << (off % 8)
        p.write_bytes(bytes(b))
        try:
            got = recorder.read(p)
        except recorder.CorruptLog:
            refused += 1
            continue
        if got.unverified():  # e.g. a dtype edited to longer rows: "cut short", which
            unverified += 1   # the tools refuse without --force
            continue
        assert got.checksum == "verified" and got.rows.tobytes() == want, off
        same += 1
    print(f"{len(where)} flips of a {len(good)}-byte log: {refused} refused, {unverified} "
          f"unverified (refused without --force), {same} in padding, verified unchanged")
    # every flip in the rows is caught, and most in the header
    assert refused >= (len(good) - recorder.HEADER_BYTES if offsets is None else 0.9 * offsets)

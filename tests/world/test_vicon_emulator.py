"""Vicon Tracker emulator: schedule, impairment statistics, noise, determinism, lockstep use."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from numba import njit

from drivers.mocap import vicon_wire as w
from firmware_sim import vicon_emulator as ve

RATE = 500.0
DT = 1e-4  # the kernel's tick


@njit
def run_lockstep(st, n_ticks, dt, pos, rot, vis, rec_fn, rec_ft, rec_t, rec_hash, buf):
    """The kernel's use: capture + release every tick, from nopython code."""
    k = 0
    for i in range(n_ticks):
        t = i * dt
        ve.capture(st, t, pos, rot, vis)
        while True:
            n = ve.release(st, t, buf)
            if n <= 0:
                break
            if k < rec_fn.shape[0]:
                rec_fn[k] = np.int64(st.info[ve.EF_LAST_FRAME_NUMBER])
                rec_ft[k] = st.info[ve.EF_LAST_FRAME_S]
                rec_t[k] = t
                h = np.uint64(1469598103934665603)
                for b in range(n):
                    h = (h ^ np.uint64(buf[b])) * np.uint64(1099511628211)
                rec_hash[k] = h
            k += 1
    return k


def static_pose(n_obj=1):
    pos = np.tile(np.array([0.1, -0.2, 0.3]), (n_obj, 1))
    rot = np.zeros((n_obj, 3, 3))
    for i in range(n_obj):
        w.euler_xyz_to_matrix(0.2, -0.1, 0.5, rot[i])
    return pos, rot, np.ones(n_obj, dtype=np.bool_)


def run(st, seconds, n_obj=1, dt=DT):
    pos, rot, vis = static_pose(n_obj)
    n_ticks = int(round(seconds / dt))
    cap = int(seconds * st.params[ve.EP_RATE_HZ] * 3) + 16
    fn, ft, t = np.zeros(cap, np.int64), np.zeros(cap), np.zeros(cap)
    hashes = np.zeros(cap, np.uint64)
    buf = np.zeros(2048, np.uint8)
    k = run_lockstep(st, n_ticks, dt, pos, rot, vis, fn, ft, t, hashes, buf)
    assert k <= cap
    return fn[:k], ft[:k], t[:k], hashes[:k]


def binomial_ok(count, n, p, sigmas=5.0):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd + 1


@njit
def lockstep_through_bytes(st, n_ticks, dt, pos, rot, vis, want, out_log):
    """Emulator -> bytes -> parser inside one nopython loop, as the hil-sim kernel does."""
    buf = np.zeros(2048, np.uint8)
    state = np.zeros(w.N_STATE, np.int64)
    state[w.VS_WINDOW] = w.DEFAULT_WINDOW
    counters = np.zeros(w.N_COUNTERS, np.int64)
    out = np.zeros(w.OUT_SIZE)
    k = 0
    for i in range(n_ticks):
        t = i * dt
        ve.capture(st, t, pos, rot, vis)
        while True:
            n = ve.release(st, t, buf)
            if n <= 0:
                break
            if w.parse_datagram(buf, n, True, want, state, 10.0, counters, out) == w.ACCEPTED:
                out_log[k, :] = out
                k += 1
    return k


def test_lockstep_kernel_path_through_bytes_in_nopython():
    st = ve.make_emulator(["bee"], seed=3, pos_noise_m=0.0, pos_bias_m=0.0, rot_noise_rad=0.0,
                          loss=0.2, latency_s=0.0)  # fmt: skip
    pos, rot, vis = static_pose()
    log = np.zeros((600, w.OUT_SIZE))
    k = lockstep_through_bytes(st, 10000, DT, pos, rot, vis, w.name_bytes("bee"), log)
    assert k == 500 - ve.stats_dict(st)["lost"]
    np.testing.assert_allclose(log[:k, 0:3], np.tile(pos[0], (k, 1)), atol=1e-15)
    np.testing.assert_allclose(log[:k, 3:12], np.tile(rot[0].ravel(), (k, 1)), atol=1e-12)


def test_clean_stream_one_datagram_per_frame_in_order_at_the_rate():
    st = ve.make_emulator(["bee"], seed=2, latency_s=0.0)
    fn, ft, t, _ = run(st, 1.0)
    assert len(fn) == 500
    np.testing.assert_array_equal(fn, np.arange(500))
    np.testing.assert_allclose(ft, np.arange(500) / RATE, atol=1e-12)
    np.testing.assert_allclose(t, ft, atol=1e-9)  # zero latency: released on its own tick


def test_same_seed_same_bytes_other_seed_other_bytes():
    kw = dict(loss=0.1, duplication=0.05, reorder=0.05, occlusion=0.05, latency_s=0.004,
              jitter_s=0.001)  # fmt: skip
    a = run(ve.make_emulator(["bee", "wand"], seed=9, **kw), 0.5, n_obj=2)
    b = run(ve.make_emulator(["bee", "wand"], seed=9, **kw), 0.5, n_obj=2)
    c = run(ve.make_emulator(["bee", "wand"], seed=10, **kw), 0.5, n_obj=2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(a[3]) != len(c[3]) or not np.array_equal(a[3], c[3])


def test_loss_duplication_reorder_rates_within_binomial_tolerance():
    p_loss, p_dup, p_reo = 0.1, 0.05, 0.04
    st = ve.make_emulator(["bee"], seed=4, loss=p_loss, duplication=p_dup, reorder=p_reo,
                          latency_s=0.003, jitter_s=0.0005)  # fmt: skip
    fn, ft, t, _ = run(st, 20.0)
    assert ve.stats_dict(st)["frames"] == 10000
    n = 9990  # frames old enough that everything sent for them has been released
    fn = fn[fn < n]
    # What a receiver sees, counted from the released stream itself:
    distinct = len(np.unique(fn))
    lost = n - distinct
    assert binomial_ok(lost, n, p_loss), lost
    dups = len(fn) - distinct
    assert binomial_ok(dups, distinct, p_dup), dups
    overtaken = int(np.sum(fn < np.maximum.accumulate(fn)))  # arrived after a newer frame
    # A held-back datagram is overtaken unless its successor was lost too (a duplicate of
    # a held one also arrives late).
    expected = p_reo / (1 + p_reo) * (1 - p_loss) * (1 + p_dup)
    assert binomial_ok(overtaken, distinct, expected), overtaken


def test_latency_is_fixed_plus_bounded_jitter():
    lat, jit = 0.004, 0.0015
    st = ve.make_emulator(["bee"], seed=5, latency_s=lat, jitter_s=jit)
    fn, ft, t, _ = run(st, 4.0, dt=1e-5)
    delay = t - ft
    assert delay.min() >= lat - 1e-9
    assert delay.max() <= lat + jit + 1e-5 + 1e-9
    assert abs(delay.mean() - (lat + jit / 2 + 0.5e-5)) < 0.1 * jit  # uniform jitter
    assert delay.std() > 0.2 * jit  # it really jitters
    assert np.all(np.diff(fn) > 0)  # jitter < frame period: no reordering by itself


def test_reordered_datagram_is_overtaken_and_parser_rejects_it():
    st = ve.make_emulator(["bee"], seed=6, reorder=0.2, latency_s=0.0)
    fn, *_ = run(st, 2.0)
    assert sorted(fn.tolist()) == list(range(1000))
    late = np.sum(fn < np.maximum.accumulate(fn))
    held = ve.stats_dict(st)["reordered"]
    assert late == held  # no loss: every held datagram is overtaken by its successor
    assert binomial_ok(held, 1000 - held, 0.2)  # p among those whose predecessor was not held
    statuses, *_ = _decoded_poses(ve.make_emulator(["bee"], seed=6, reorder=0.2, latency_s=0.0),
                                  2.0)
    assert np.sum(statuses == -w.REJ_FRAME_ORDER) == held  # same seed, same decisions


def _decoded_poses(st, seconds, stale=False):
    pos, rot, vis = static_pose()
    buf = np.zeros(2048, np.uint8)
    state, counters, out = w.new_state(repeat_is_stale=stale), w.new_counters(), np.zeros(12)
    statuses, outs = [], []
    for i in range(int(round(seconds / DT))):
        t = i * DT
        ve.capture(st, t, pos, rot, vis)
        while (n := ve.release(st, t, buf)) > 0:
            s = w.parse_datagram(buf, n, True, w.name_bytes("bee"), state, 10.0, counters, out)
            statuses.append(s)
            if s == w.ACCEPTED:
                outs.append(out.copy())
    return np.array(statuses), np.array(outs), pos[0], rot[0]


def test_position_noise_bias_and_orientation_noise():
    st = ve.make_emulator(["bee"], seed=7, pos_noise_m=2e-5, pos_bias_m=1.5e-4,
                          rot_noise_rad=1e-3, latency_s=0.0)  # fmt: skip
    statuses, outs, p_true, R_true = _decoded_poses(st, 4.0)
    assert np.all(statuses == w.ACCEPTED) and len(outs) == 2000
    err = outs[:, 0:3] - p_true
    np.testing.assert_allclose(err.mean(axis=0), st.bias[0], atol=5 * 2e-5 / math.sqrt(2000))
    np.testing.assert_allclose(err.std(axis=0), 2e-5, rtol=0.1)
    # Orientation: angle of R_true^T R_meas ~ Rayleigh-ish with per-axis sigma 1e-3.
    R = outs[:, 3:12].reshape(-1, 3, 3)
    rel = np.einsum("ji,njk->nik", R_true, R)
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert 1.2e-3 < ang.mean() < 2.0e-3  # mean of chi(3) * sigma = 1.596 sigma
    assert ang.max() < 6e-3


def test_occlusion_omits_object_or_repeats_last_pose():
    st = ve.make_emulator(["bee"], seed=8, occlusion=0.1, occlusion_frames=3)
    statuses, *_ = _decoded_poses(st, 4.0)
    absent = np.sum(statuses == w.OBJECT_ABSENT)
    assert absent == ve.stats_dict(st)["occluded"] > 0
    assert 0.1 < absent / len(statuses) < 0.35  # onsets ~10 % of free frames, 3 frames each
    st2 = ve.make_emulator(["bee"], seed=8, occlusion=0.1, occlusion_frames=3,
                           occlusion_repeat=True)  # fmt: skip
    statuses2, *_ = _decoded_poses(st2, 4.0, stale=True)
    np.testing.assert_array_equal(statuses2 == w.POSE_REPEATED, statuses == w.OBJECT_ABSENT)


def test_frame_numbers_wrap_and_parser_follows():
    st = ve.make_emulator(["bee"], first_frame=2**32 - 3, latency_s=0.0)
    fn, *_ = run(st, 0.02)
    np.testing.assert_array_equal(fn, [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 2, 3, 4, 5, 6])
    statuses, *_ = _decoded_poses(ve.make_emulator(["bee"], first_frame=2**32 - 50,
                                                   latency_s=0.0), 0.5)
    assert np.all(statuses == w.ACCEPTED)


def test_datagram_layout_is_tracker_format_with_padding():
    st = ve.make_emulator(["bee", "wand"], block_size=256, pos_noise_m=0, pos_bias_m=0,
                          rot_noise_rad=0, latency_s=0.0)  # fmt: skip
    pos, rot, vis = static_pose(2)
    buf = np.zeros(512, np.uint8)
    ve.capture(st, 0.0, pos, rot, vis)
    n = ve.release(st, 0.0, buf)
    data = buf[:n].tobytes()
    assert n == 256 and data[155:] == b"\0" * (256 - 155)
    assert struct.unpack_from("<IB", data) == (0, 2)
    item = struct.unpack_from("<BH24s6d", data, 5)
    assert item[:3] == (0, 72, b"bee".ljust(24, b"\0"))
    assert item[3:6] == pytest.approx((100.0, -200.0, 300.0))
    assert item[6:9] == pytest.approx((0.2, -0.1, 0.5))


def test_late_capture_skips_frames_and_ring_full_is_counted():
    st = ve.make_emulator(["bee"])
    pos, rot, vis = static_pose()
    assert ve.capture(st, 0.0, pos, rot, vis) == 1
    assert ve.capture(st, 0.0005, pos, rot, vis) == 0  # not due yet
    assert ve.capture(st, 0.0101, pos, rot, vis) == 1  # frames 1..4 missed
    assert ve.stats_dict(st)["skipped"] == 4
    small = ve.make_emulator(["bee"], n_slots=4, latency_s=1.0)
    for i in range(6):
        ve.capture(small, i / RATE, pos, rot, vis)
    assert ve.stats_dict(small)["ring_full"] == 2


def test_scripted_motions():
    pos, R = np.zeros(3), np.zeros((3, 3))
    for t in np.linspace(0, 4, 17):
        ve.scripted_pose(ve.MOTION_CIRCLE, t, 0.1, 4.0, 0.2, pos, R)
        assert math.hypot(pos[0], pos[1]) == pytest.approx(0.1) and pos[2] == 0.2
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        ve.scripted_pose(ve.MOTION_FIGURE8, t, 0.1, 4.0, 0.2, pos, R)
        assert abs(pos[0]) <= 0.1 + 1e-12 and abs(pos[1]) <= 0.05 + 1e-12
        ve.scripted_pose(ve.MOTION_HOVER, t, 0.1, 4.0, 0.2, pos, R)
        assert abs(pos[2] - 0.2) <= 0.001 + 1e-12 and pos[0] == 0.0
    with pytest.raises(ValueError, match="unknown motion"):
        ve.scripted_pose_fn("loop")


def test_bad_settings_fail_with_one_line():
    for kw in ({"loss": 1.5}, {"rate_hz": 0.0}, {"jitter_s": -1.0}, {"block_size": 64}):
        with pytest.raises(ValueError) as exc:
            ve.make_emulator(["bee"], **kw)
        assert "\n" not in str(exc.value)


def test_a_sender_that_sleeps_past_its_end_reports_the_frames_it_missed():
    """Every frame slot of a run is captured or counted skipped, also those a late wake
    carried past the sender's end (nothing captures them any more)."""
    st = ve.make_emulator(["bee"], seed=2, rate_hz=200.0, latency_s=0.0)
    pos, rot, vis = np.zeros((1, 3)), np.eye(3)[None].copy(), np.ones(1, np.bool_)
    assert ve.capture(st, 0.0, pos, rot, vis) == 1  # frame 0
    assert ve.capture(st, 0.052, pos, rot, vis) == 1  # woke late: frames 1..9 skipped
    skipped = ve.stats_dict(st)["skipped"]
    assert skipped == 9
    assert ve.skip_frames_before(st, 0.2) == 29  # frames 11..39; 40 is at the end itself
    assert ve.skip_frames_before(st, 0.2) == 0
    s = ve.stats_dict(st)
    assert s["frames"] + s["skipped"] == 40

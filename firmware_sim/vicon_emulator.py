"""Vicon Tracker emulator: true poses in, Tracker-format datagrams out, on a schedule.

One compiled core serves both ways of running: the lockstep kernel calls ``capture`` and
``release`` from its own ``@njit`` loop with simulated time, and ``RealTimeSender`` calls
the same functions with wall-clock time and puts the bytes on a UDP socket. All state
lives in the preallocated arrays of an ``EmulatorState`` (a NamedTuple, which numba
passes as a tuple of arrays), and every random draw comes from its own seeded
xoshiro256** stream, so the same seed gives the same bytes and changing, say, the loss
rate does not change the noise sequence.

Per camera frame k (time ``t0 + k / rate``): each object's pose gets a per-object bias
plus white position noise and a small body-frame rotation noise; an object may be
occluded (a burst of ``occlusion_frames`` frames, omitted or repeated with its last
pose); the whole datagram may be lost; what is sent is released at
``t_k + latency + U(0, jitter)``, a reordered one ``reorder_hold`` later (so its successor
overtakes it; the successor of a held datagram is never held, so that every held one
really is overtaken unless its successor is lost: the held fraction is p / (1 + p)), and
a duplicate right after its original. Jitter larger than the frame period reorders by
itself.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from drivers.mocap.vicon_wire import (
    HEADER_SIZE,
    OBJECT_ITEM_SIZE,
    encode_datagram,
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    name_bytes,
)
from hil.core.config import shipped
from hil.core.fields import Layout
from hil.core.rng import new_stream, normal, uniform

# ---- parameter indices (EmulatorState.params, float64) ---------------------------------
EMULATOR_PARAMS = Layout("EP_", (
    ("rate_hz", 1),
    ("pos_noise_m", 1),
    ("rot_noise_rad", 1),
    ("loss", 1),
    ("dup", 1),
    ("reorder", 1),
    ("reorder_hold_s", 1),
    ("occlusion", 1),
    ("latency_s", 1),
    ("jitter_s", 1),
    ("t0_s", 1),
), size=12)
EP_RATE_HZ = EMULATOR_PARAMS.RATE_HZ
EP_POS_NOISE_M = EMULATOR_PARAMS.POS_NOISE_M
EP_ROT_NOISE_RAD = EMULATOR_PARAMS.ROT_NOISE_RAD
EP_LOSS = EMULATOR_PARAMS.LOSS
EP_DUP = EMULATOR_PARAMS.DUP
EP_REORDER = EMULATOR_PARAMS.REORDER
EP_REORDER_HOLD_S = EMULATOR_PARAMS.REORDER_HOLD_S
EP_OCCLUSION = EMULATOR_PARAMS.OCCLUSION
EP_LATENCY_S = EMULATOR_PARAMS.LATENCY_S
EP_JITTER_S = EMULATOR_PARAMS.JITTER_S
EP_T0_S = EMULATOR_PARAMS.T0_S
N_PARAMS = EMULATOR_PARAMS.size
# ---- integer state (EmulatorState.ints) -------------------------------------------------
EMULATOR_INTS = Layout("EI_", (
    ("next_k", 1, "index of the next camera frame"),
    ("first_frame", 1, "FrameNumber of camera frame 0 (wraps mod 2**32 on the wire)"),
    ("block_size", 1),
    ("seq", 1, "queue insertion counter (tie-break: equal release times go out in order)"),
    ("occl_frames", 1, "occlusion burst length in frames"),
    ("occl_repeat", 1, "1: an occluded object is repeated with its last pose, 0: omitted"),
    ("prev_held", 1, "1 if the last queued datagram was held back (its successor is not)"),
), size=8)
EI_NEXT_K = EMULATOR_INTS.NEXT_K
EI_FIRST_FRAME = EMULATOR_INTS.FIRST_FRAME
EI_BLOCK_SIZE = EMULATOR_INTS.BLOCK_SIZE
EI_SEQ = EMULATOR_INTS.SEQ
EI_OCCL_FRAMES = EMULATOR_INTS.OCCL_FRAMES
EI_OCCL_REPEAT = EMULATOR_INTS.OCCL_REPEAT
EI_PREV_HELD = EMULATOR_INTS.PREV_HELD
N_INTS = EMULATOR_INTS.size
# ---- statistics (EmulatorState.stats, int64) --------------------------------------------
EMULATOR_STATS = Layout("EC_", (
    ("frames", 1, "camera frames produced"),
    ("lost", 1, "datagrams dropped by the loss model"),
    ("duplicated", 1, "extra copies queued"),
    ("reordered", 1, "datagrams held back so that the next one overtakes them"),
    ("occluded", 1, "object-frames occluded"),
    ("queued", 1, "datagrams put in the ring (originals + duplicates)"),
    ("released", 1, "datagrams handed out by release()"),
    ("ring_full", 1, "datagrams dropped because the ring had no free slot"),
    ("skipped", 1, "camera frames skipped because capture() was called late"),
    ("encode_fail", 1, "frames that did not fit the block size (configuration error)"),
))
EC_FRAMES = EMULATOR_STATS.FRAMES
EC_LOST = EMULATOR_STATS.LOST
EC_DUPLICATED = EMULATOR_STATS.DUPLICATED
EC_REORDERED = EMULATOR_STATS.REORDERED
EC_OCCLUDED = EMULATOR_STATS.OCCLUDED
EC_QUEUED = EMULATOR_STATS.QUEUED
EC_RELEASED = EMULATOR_STATS.RELEASED
EC_RING_FULL = EMULATOR_STATS.RING_FULL
EC_SKIPPED = EMULATOR_STATS.SKIPPED
EC_ENCODE_FAIL = EMULATOR_STATS.ENCODE_FAIL
N_STATS = EMULATOR_STATS.size
STAT_NAMES = EMULATOR_STATS.names()
# ---- info of the last released datagram (EmulatorState.info, float64) ------------------
EMULATOR_INFO = Layout("EF_", (
    ("last_release_s", 1, "its scheduled release time"),
    ("last_frame_s", 1, "its camera-frame time (so latency = release - frame)"),
    ("last_frame_number", 1),
), size=4)
EF_LAST_RELEASE_S = EMULATOR_INFO.LAST_RELEASE_S
EF_LAST_FRAME_S = EMULATOR_INFO.LAST_FRAME_S
EF_LAST_FRAME_NUMBER = EMULATOR_INFO.LAST_FRAME_NUMBER
N_INFO = EMULATOR_INFO.size
# ---- random streams ---------------------------------------------------------------------
RNG_NOISE, RNG_LOSS, RNG_DUP, RNG_REORDER, RNG_JITTER, RNG_OCCL, RNG_BIAS = range(7)
N_STREAMS = 7
EPS_T = 1e-9  # a tick at exactly t_k counts as reaching it despite rounding

MOTION_HOVER = 0
MOTION_CIRCLE = 1
MOTION_FIGURE8 = 2
MOTIONS = {"hover": MOTION_HOVER, "circle": MOTION_CIRCLE, "figure8": MOTION_FIGURE8}


class EmulatorState(NamedTuple):
    """All emulator state, preallocated; numba sees it as a tuple of arrays."""

    params: np.ndarray  # float64[N_PARAMS]
    ints: np.ndarray  # int64[N_INTS]
    stats: np.ndarray  # int64[N_STATS]
    info: np.ndarray  # float64[N_INFO]
    rng: np.ndarray  # uint64[N_STREAMS, 4]
    names: np.ndarray  # uint8[n_obj, 24]
    bias: np.ndarray  # float64[n_obj, 3] constant per-object position error (m)
    last_pose: np.ndarray  # float64[n_obj, 6] last pose sent (for repeat-on-occlusion)
    have_last: np.ndarray  # bool[n_obj]
    occl_left: np.ndarray  # int64[n_obj] remaining frames of the current occlusion
    poses: np.ndarray  # float64[n_obj, 6] scratch: this frame's wire poses
    present: np.ndarray  # bool[n_obj] scratch
    rtmp: np.ndarray  # float64[2, 3, 3] scratch rotations
    etmp: np.ndarray  # float64[3] scratch Euler angles
    slot_buf: np.ndarray  # uint8[n_slots, slot_bytes] queued datagrams
    slot_len: np.ndarray  # int64[n_slots], 0 = free
    slot_release: np.ndarray  # float64[n_slots]
    slot_frame_t: np.ndarray  # float64[n_slots]
    slot_frame_no: np.ndarray  # int64[n_slots]
    slot_seq: np.ndarray  # int64[n_slots]


def make_emulator(
    names: Sequence[str],
    *,
    rate_hz: float | None = None,
    block_size: int | None = None,
    pos_noise_m: float | None = None,
    pos_bias_m: float | None = None,
    rot_noise_rad: float | None = None,
    loss: float | None = None,
    duplication: float | None = None,
    reorder: float | None = None,
    reorder_hold_s: float | None = None,
    occlusion: float | None = None,
    occlusion_frames: int | None = None,
    occlusion_repeat: bool | None = None,
    latency_s: float | None = None,
    jitter_s: float | None = None,
    seed: int | None = None,
    first_frame: int = 0,
    t0_s: float = 0.0,
    n_slots: int | None = None,
) -> EmulatorState:
    """Build an emulator for the named objects; one-line ValueError on a bad setting.

    A setting left out (None) is the shipped ``[vicon]`` one (configs/default.toml:
    500 Hz, ~0.15 mm static error ``pos_bias_m`` drawn once per object, < 0.025 mm
    jitter ``pos_noise_m`` std, 4 ms latency, ...); ``seed`` left out is ``sim.seed``.
    Rates are probabilities per frame (occlusion: per object, onset of a burst).
    ``reorder_hold_s`` defaults to 1.5 frame periods.
    """
    vic = shipped("vicon")
    rate_hz = vic["rate_hz"] if rate_hz is None else rate_hz
    block_size = vic["block_size"] if block_size is None else block_size
    pos_noise_m = vic["pos_noise_m"] if pos_noise_m is None else pos_noise_m
    pos_bias_m = vic["pos_bias_m"] if pos_bias_m is None else pos_bias_m
    rot_noise_rad = vic["rot_noise_rad"] if rot_noise_rad is None else rot_noise_rad
    loss = vic["loss"] if loss is None else loss
    duplication = vic["duplication"] if duplication is None else duplication
    reorder = vic["reorder"] if reorder is None else reorder
    occlusion = vic["occlusion"] if occlusion is None else occlusion
    occlusion_frames = vic["occlusion_frames"] if occlusion_frames is None else occlusion_frames
    occlusion_repeat = vic["occlusion_repeat"] if occlusion_repeat is None else occlusion_repeat
    latency_s = vic["latency_s"] if latency_s is None else latency_s
    jitter_s = vic["jitter_s"] if jitter_s is None else jitter_s
    n_slots = vic["n_slots"] if n_slots is None else n_slots
    seed = shipped("sim.seed") if seed is None else seed
    if not names:
        raise ValueError("at least one object name is required")
    if not 1.0 <= rate_hz <= 10000.0:
        raise ValueError(f"rate_hz must be in [1, 10000], got {rate_hz}")
    for label, p in (
        ("loss", loss),
        ("duplication", duplication),
        ("reorder", reorder),
        ("occlusion", occlusion),
    ):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{label} must be a probability in [0, 1], got {p}")
    for label, v in (
        ("pos_noise_m", pos_noise_m),
        ("pos_bias_m", pos_bias_m),
        ("rot_noise_rad", rot_noise_rad),
        ("latency_s", latency_s),
        ("jitter_s", jitter_s),
    ):
        if not (v >= 0.0 and np.isfinite(v)):
            raise ValueError(f"{label} must be finite and >= 0, got {v}")
    if occlusion_frames < 1:
        raise ValueError(f"occlusion_frames must be >= 1, got {occlusion_frames}")
    if n_slots < 2:
        raise ValueError(f"n_slots must be >= 2, got {n_slots}")
    n_obj = len(names)
    needed = HEADER_SIZE + OBJECT_ITEM_SIZE * n_obj
    if n_obj > 255:
        raise ValueError(f"at most 255 objects per datagram, got {n_obj}")
    if block_size > 0 and needed > block_size:
        raise ValueError(
            f"{n_obj} objects need {needed} bytes, more than block_size {block_size}"
        )
    hold = 1.5 / rate_hz if reorder_hold_s is None else float(reorder_hold_s)
    params = np.zeros(N_PARAMS)
    params[EP_RATE_HZ] = rate_hz
    params[EP_POS_NOISE_M] = pos_noise_m
    params[EP_ROT_NOISE_RAD] = rot_noise_rad
    params[EP_LOSS] = loss
    params[EP_DUP] = duplication
    params[EP_REORDER] = reorder
    params[EP_REORDER_HOLD_S] = hold
    params[EP_OCCLUSION] = occlusion
    params[EP_LATENCY_S] = latency_s
    params[EP_JITTER_S] = jitter_s
    params[EP_T0_S] = t0_s
    ints = np.zeros(N_INTS, dtype=np.int64)
    ints[EI_FIRST_FRAME] = int(first_frame) & 0xFFFFFFFF
    ints[EI_BLOCK_SIZE] = block_size
    ints[EI_OCCL_FRAMES] = occlusion_frames
    ints[EI_OCCL_REPEAT] = 1 if occlusion_repeat else 0
    rng = np.stack([new_stream(seed, 0x71C0 + i) for i in range(N_STREAMS)])
    bias = np.zeros((n_obj, 3))
    for i in range(n_obj):  # setup-time draws, from their own stream
        for j in range(3):
            bias[i, j] = pos_bias_m * _normal_py(rng[RNG_BIAS])
    slot_bytes = max(block_size, needed)
    return EmulatorState(
        params=params,
        ints=ints,
        stats=np.zeros(N_STATS, dtype=np.int64),
        info=np.full(N_INFO, np.nan),
        rng=rng,
        names=np.stack([name_bytes(n) for n in names]),
        bias=bias,
        last_pose=np.zeros((n_obj, 6)),
        have_last=np.zeros(n_obj, dtype=np.bool_),
        occl_left=np.zeros(n_obj, dtype=np.int64),
        poses=np.zeros((n_obj, 6)),
        present=np.zeros(n_obj, dtype=np.bool_),
        rtmp=np.zeros((2, 3, 3)),
        etmp=np.zeros(3),
        slot_buf=np.zeros((n_slots, slot_bytes), dtype=np.uint8),
        slot_len=np.zeros(n_slots, dtype=np.int64),
        slot_release=np.zeros(n_slots),
        slot_frame_t=np.zeros(n_slots),
        slot_frame_no=np.zeros(n_slots, dtype=np.int64),
        slot_seq=np.zeros(n_slots, dtype=np.int64),
    )


_CONFIG_KEYS = (
    "rate_hz", "block_size", "pos_noise_m", "pos_bias_m", "rot_noise_rad", "loss",
    "duplication", "reorder", "occlusion", "occlusion_frames", "occlusion_repeat",
    "latency_s", "jitter_s", "n_slots",
)  # fmt: skip


def emulator_from_config(
    section: Mapping[str, Any], seed: int, names: Sequence[str] | None = None,
    t0_s: float = 0.0,
) -> EmulatorState:
    """Emulator from the ``[vicon]`` table of a loaded config (receiver keys ignored).

    Every emulator key must be there (a missing one is a ``ConfigError`` naming it);
    ``names`` defaults to the table's ``object``; ``seed`` is the run's noise seed.
    """
    v = section
    kw = {k: v[k] for k in _CONFIG_KEYS}
    if names is None:
        names = [v["object"]]
    return make_emulator(names, seed=seed, t0_s=t0_s, **kw)


def _normal_py(s: np.ndarray) -> float:
    return float(normal(s))


def stats_dict(st: EmulatorState) -> dict[str, int]:
    """Emulator statistics by name."""
    return {name: int(st.stats[i]) for i, name in enumerate(STAT_NAMES)}


# ---- compiled core ----------------------------------------------------------------------
@njit(cache=True)
def frame_time(st: EmulatorState, k: int) -> float:
    """Time of camera frame ``k`` (computed, not accumulated, so ticks line up exactly)."""
    return st.params[EP_T0_S] + k / st.params[EP_RATE_HZ]


@njit(cache=True)
def next_frame_time(st: EmulatorState) -> float:
    """Time of the next camera frame ``capture`` will produce."""
    return frame_time(st, st.ints[EI_NEXT_K])


@njit(cache=True)
def next_release_time(st: EmulatorState) -> float:
    """Earliest release time in the ring (``inf`` when empty): when a sender should wake."""
    best = np.inf
    for i in range(st.slot_len.shape[0]):
        if st.slot_len[i] > 0 and st.slot_release[i] < best:
            best = st.slot_release[i]
    return best


@njit(cache=True)
def _free_slot(st):
    for i in range(st.slot_len.shape[0]):
        if st.slot_len[i] == 0:
            return i
    return -1


@njit(cache=True)
def _noisy_poses(st, pos, rot):
    """Fill ``st.poses`` (wire poses) from the true poses plus bias and noise."""
    sig_p = st.params[EP_POS_NOISE_M]
    sig_r = st.params[EP_ROT_NOISE_RAD]
    noise = st.rng[RNG_NOISE]
    Rn = st.rtmp[0]
    Rm = st.rtmp[1]
    for i in range(st.poses.shape[0]):
        for j in range(3):
            st.poses[i, j] = pos[i, j] + st.bias[i, j] + sig_p * normal(noise)
        d0 = sig_r * normal(noise)
        d1 = sig_r * normal(noise)
        d2 = sig_r * normal(noise)
        euler_xyz_to_matrix(d0, d1, d2, Rn)
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += rot[i, a, c] * Rn[c, b]
                Rm[a, b] = acc
        matrix_to_euler_xyz(Rm, st.etmp)
        for j in range(3):
            st.poses[i, 3 + j] = st.etmp[j]


@njit(cache=True)
def _occlude(st, visible):
    """Decide per object: present (fresh), repeated (last pose) or omitted."""
    p = st.params[EP_OCCLUSION]
    occl = st.rng[RNG_OCCL]
    repeat = st.ints[EI_OCCL_REPEAT] != 0
    for i in range(st.poses.shape[0]):
        u = uniform(occl)  # drawn every frame so the stream stays aligned
        if st.occl_left[i] == 0 and u < p:
            st.occl_left[i] = st.ints[EI_OCCL_FRAMES]
        hidden = st.occl_left[i] > 0 or not visible[i]
        if st.occl_left[i] > 0:
            st.occl_left[i] -= 1
            st.stats[EC_OCCLUDED] += 1
        if hidden:
            if repeat and st.have_last[i]:
                for j in range(6):
                    st.poses[i, j] = st.last_pose[i, j]
                st.present[i] = True
            else:
                st.present[i] = False
        else:
            st.present[i] = True
            st.have_last[i] = True
            for j in range(6):
                st.last_pose[i, j] = st.poses[i, j]


@njit(cache=True)
def _queue(st, slot, t_frame, frame_no, release_t):
    st.slot_release[slot] = release_t
    st.slot_frame_t[slot] = t_frame
    st.slot_frame_no[slot] = frame_no
    st.slot_seq[slot] = st.ints[EI_SEQ]
    st.ints[EI_SEQ] += 1
    st.stats[EC_QUEUED] += 1


@njit(cache=True)
def skip_frames_before(st: EmulatorState, t_s: float) -> int:
    """Count the frames due before ``t_s`` that no capture took as skipped, and return
    how many: a real-time sender that reaches its end after a late wake stops there,
    and the frames it slept through were missed as surely as those a late capture
    skips (so sent + skipped accounts for every frame slot of the run)."""
    k = st.ints[EI_NEXT_K]
    k_end = np.int64(np.ceil((t_s - st.params[EP_T0_S]) * st.params[EP_RATE_HZ] - 1e-6))
    if k_end <= k:
        return 0
    st.stats[EC_SKIPPED] += k_end - k
    st.ints[EI_NEXT_K] = k_end
    return k_end - k


@njit(cache=True)
def capture(
    st: EmulatorState, now_s: float, pos: np.ndarray, rot: np.ndarray, visible: np.ndarray
) -> int:
    """Produce the camera frame due at ``now_s`` from the true poses; return 1 if one was.

    ``pos[i]`` is object i's true position (m), ``rot[i]`` its rotation matrix (3x3),
    ``visible[i]`` false if the scene hides it. Call every tick (lockstep) or whenever
    the sender wakes (real time); a late call skips the frames it missed, as cameras
    would not wait. Returns 0 when no frame is due yet.
    """
    k = st.ints[EI_NEXT_K]
    t_k = frame_time(st, k)
    if now_s + EPS_T < t_k:
        return 0
    k_due = np.int64(np.floor((now_s - st.params[EP_T0_S]) * st.params[EP_RATE_HZ] + 1e-6))
    if k_due > k:
        st.stats[EC_SKIPPED] += k_due - k
        k = k_due
        t_k = frame_time(st, k)
    st.ints[EI_NEXT_K] = k + 1
    st.stats[EC_FRAMES] += 1
    frame_no = (st.ints[EI_FIRST_FRAME] + k) & 0xFFFFFFFF
    _noisy_poses(st, pos, rot)
    _occlude(st, visible)
    # Network decisions: one draw per stream per frame, whatever the outcome.
    u_loss = uniform(st.rng[RNG_LOSS])
    u_dup = uniform(st.rng[RNG_DUP])
    u_reo = uniform(st.rng[RNG_REORDER])
    j1 = uniform(st.rng[RNG_JITTER])
    j2 = uniform(st.rng[RNG_JITTER])
    if u_loss < st.params[EP_LOSS]:
        st.stats[EC_LOST] += 1
        return 1
    slot = _free_slot(st)
    if slot < 0:
        st.stats[EC_RING_FULL] += 1
        return 1
    n = encode_datagram(
        st.slot_buf[slot], frame_no, st.names, st.poses, st.present, st.ints[EI_BLOCK_SIZE]
    )
    if n < 0:
        st.stats[EC_ENCODE_FAIL] += 1
        return 1
    st.slot_len[slot] = n
    rel = t_k + st.params[EP_LATENCY_S] + st.params[EP_JITTER_S] * j1
    held = st.ints[EI_PREV_HELD] == 0 and u_reo < st.params[EP_REORDER]
    st.ints[EI_PREV_HELD] = 1 if held else 0
    if held:
        rel += st.params[EP_REORDER_HOLD_S]
        st.stats[EC_REORDERED] += 1
    _queue(st, slot, t_k, frame_no, rel)
    if u_dup < st.params[EP_DUP]:
        s2 = _free_slot(st)
        if s2 < 0:
            st.stats[EC_RING_FULL] += 1
            return 1
        for b in range(n):
            st.slot_buf[s2, b] = st.slot_buf[slot, b]
        st.slot_len[s2] = n
        # Right after the original, within the jitter band (seq breaks an exact tie).
        rel2 = rel + st.params[EP_JITTER_S] * (1.0 - j1) * j2
        _queue(st, s2, t_k, frame_no, rel2)
        st.stats[EC_DUPLICATED] += 1
    return 1


@njit(cache=True)
def release(st: EmulatorState, now_s: float, out_buf: np.ndarray) -> int:
    """Pop the earliest datagram due by ``now_s`` into ``out_buf``; bytes, or 0 if none.

    Call repeatedly until it returns 0: several can be due at once. Returns -1 (and
    drops the datagram) if ``out_buf`` is too small. ``st.info`` then describes it.
    """
    best = -1
    for i in range(st.slot_len.shape[0]):
        if st.slot_len[i] > 0 and st.slot_release[i] <= now_s + EPS_T:
            if best < 0 or st.slot_release[i] < st.slot_release[best] or (
                st.slot_release[i] == st.slot_release[best]
                and st.slot_seq[i] < st.slot_seq[best]
            ):
                best = i
    if best < 0:
        return 0
    n = st.slot_len[best]
    st.slot_len[best] = 0
    st.info[EF_LAST_RELEASE_S] = st.slot_release[best]
    st.info[EF_LAST_FRAME_S] = st.slot_frame_t[best]
    st.info[EF_LAST_FRAME_NUMBER] = st.slot_frame_no[best]
    if n > out_buf.shape[0]:
        return -1
    for b in range(n):
        out_buf[b] = st.slot_buf[best, b]
    st.stats[EC_RELEASED] += 1
    return n


# ---- scripted motions -------------------------------------------------------------------
@njit(cache=True)
def scripted_pose(
    motion: int,
    t: float,
    radius_m: float,
    period_s: float,
    height_m: float,
    pos_out: np.ndarray,
    rot_out: np.ndarray,
) -> None:
    """True pose at time ``t`` of a scripted motion (for ``hil-vicon stream`` and tests).

    hover: still at (0, 0, height) with a 1 mm vertical bob; circle: radius ``radius_m``
    at ``height_m`` once per ``period_s``, yaw along the tangent; figure8: a Gerono
    lemniscate of half-width ``radius_m`` with a slight bank into the turns.
    """
    w = 2.0 * np.pi / period_s
    roll = 0.0
    if motion == MOTION_CIRCLE:
        pos_out[0] = radius_m * np.cos(w * t)
        pos_out[1] = radius_m * np.sin(w * t)
        pos_out[2] = height_m
        yaw = w * t + 0.5 * np.pi
    elif motion == MOTION_FIGURE8:
        pos_out[0] = radius_m * np.sin(w * t)
        pos_out[1] = 0.5 * radius_m * np.sin(2.0 * w * t)
        pos_out[2] = height_m
        yaw = np.arctan2(radius_m * w * np.cos(2.0 * w * t), radius_m * w * np.cos(w * t))
        roll = 0.1 * np.sin(w * t)
    else:
        pos_out[0] = 0.0
        pos_out[1] = 0.0
        pos_out[2] = height_m + 0.001 * np.sin(w * t)
        yaw = 0.0
    euler_xyz_to_matrix(roll, 0.0, yaw, rot_out)


# ---- real time --------------------------------------------------------------------------
PoseFn = Callable[[float, np.ndarray, np.ndarray, np.ndarray], None]


def scripted_pose_fn(
    motion: str = "hover", radius_m: float = 0.1, period_s: float = 4.0, height_m: float = 0.1
) -> PoseFn:
    """A pose source for ``RealTimeSender``: every object follows ``motion``, 0.2 m apart."""
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; choose from {', '.join(MOTIONS)}")
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s}")
    mid = MOTIONS[motion]

    def fill(t: float, pos: np.ndarray, rot: np.ndarray, visible: np.ndarray) -> None:
        for i in range(pos.shape[0]):
            scripted_pose(mid, t, radius_m, period_s, height_m, pos[i], rot[i])
            pos[i, 1] += 0.2 * i
            visible[i] = True

    return fill


class RealTimeSender:
    """Paces the emulator on the wall clock and sends its datagrams over UDP.

    Sleeps until the next camera frame or release, whichever is first; frame times are
    absolute (``t0 + k / rate``), so late wake-ups delay datagrams but never drift the
    stream. The socket is bound to 127.0.0.1 by default.
    """

    def __init__(
        self,
        st: EmulatorState,
        dest: tuple[str, int],
        pose_fn: PoseFn,
        bind: str | None = "127.0.0.1",
        sock: socket.socket | None = None,
    ) -> None:
        self.st = st
        self.dest = dest
        self.pose_fn = pose_fn
        self.sent = 0
        self.send_errors = 0
        n_obj = st.names.shape[0]
        self._pos = np.zeros((n_obj, 3))
        self._rot = np.zeros((n_obj, 3, 3))
        self._vis = np.ones(n_obj, dtype=np.bool_)
        self._buf = np.zeros(st.slot_buf.shape[1], dtype=np.uint8)
        self._view = memoryview(self._buf)
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if bind is not None:
                sock.bind((bind, 0))
            self._own_sock = True
        else:
            self._own_sock = False
        self.sock = sock
        self._warm_up()

    def _warm_up(self) -> None:
        """Load/compile the core on a scratch copy so the first real frame is on time."""
        scratch = EmulatorState(*(a.copy() for a in self.st))
        t = float(scratch.params[EP_T0_S])
        self.pose_fn(t, self._pos, self._rot, self._vis)
        capture(scratch, t, self._pos, self._rot, self._vis)
        release(scratch, np.inf, self._buf)
        next_release_time(scratch)
        next_frame_time(scratch)

    def run(self, duration_s: float, stop: Callable[[], bool] | None = None) -> int:
        """Stream for ``duration_s`` seconds (then flush what is due); return datagrams sent."""
        st = self.st
        t_start = time.monotonic() - st.params[EP_T0_S]
        end = st.params[EP_T0_S] + duration_s
        ended = False
        while True:
            now = time.monotonic() - t_start
            if now < end:
                self.pose_fn(now, self._pos, self._rot, self._vis)
                capture(st, now, self._pos, self._rot, self._vis)
            elif not ended:
                ended = True
                skip_frames_before(st, end)  # slept through to the end: those are missed
            while True:
                n = release(st, now, self._buf)
                if n <= 0:
                    break
                try:
                    self.sock.sendto(self._view[:n], self.dest)
                    self.sent += 1
                except OSError:
                    self.send_errors += 1
            nxt = next_release_time(st)
            if now < end:
                nxt = min(nxt, next_frame_time(st))
            elif not np.isfinite(nxt):
                return self.sent
            if stop is not None and stop():
                return self.sent
            delay = nxt - (time.monotonic() - t_start)
            if delay > 0:
                time.sleep(delay)

    def close(self) -> None:
        """Close the socket if this sender created it."""
        if self._own_sock:
            self.sock.close()

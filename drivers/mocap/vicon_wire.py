"""Vicon Tracker "UDP Object Stream": compiled encode and validating parse.

The lockstep kernel calls these from inside its own ``@njit`` loop and the real-time
receiver calls them per datagram, so everything here is plain nopython code over
preallocated arrays: no Python object, no allocation, no exception per datagram.
Layout (little-endian, packed; see ``docs/vicon_udp.md``)::

    header  '<IB'        FrameNumber, ItemsInBlock                      5 bytes
    object  '<BH24s6d'   ItemID=0, ItemDataSize=72, name, mm xyz, rad XYZ  75 bytes
    padding zero bytes up to the Tracker "Data Block Size"

Validation order (the first failing check names the reject reason):
source allowed -> header present -> every item header inside the datagram
(``ItemsInBlock`` overrun) -> every item body inside the datagram and an object body at
least 72 bytes (``ItemDataSize`` overrun) -> object by object, in datagram order: its six
values finite, then its |x|, |y|, |z| within the bound -> FrameNumber advancing. Values
of *all* objects are checked, not just the selected one: a datagram carrying garbage is
not trusted.

FrameNumber advance (uint32 serial arithmetic): with ``d = (new - last) mod 2**32`` a
frame is accepted iff ``1 <= d <= window`` (``state[VS_WINDOW]``, default ``2**31 - 1``,
i.e. "newer" is the forward half of the circle, RFC 1982 style). ``d = 0`` is a
duplicate; ``d > window`` is a reordered or replayed older frame. The first valid frame
after ``new_state``/``reset_state`` is always accepted. A Tracker restart (frame numbers
jump backwards) therefore needs ``reset_state``, which the source does on reconnect.
"""

from __future__ import annotations

import sys

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from hil.core.fields import Layout

MAX_EULER_RAD = 2.0 * np.pi  # an angle Tracker could send (its own range is (-pi, pi])

# ---- statuses returned by parse_* (negative = rejected; the value is -REJ_*) ----------
ACCEPTED = 1  # valid frame, object found, ``out`` written
OBJECT_ABSENT = 0  # valid frame without the object (occluded): frame number advances
POSE_REPEATED = 2  # valid frame whose pose is bit-identical to the last (opt-in, see FLAG_)

# ---- counter indices (``counters`` is int64[N_COUNTERS]) -------------------------------
# A reject's counter index is its code (REJ_* are both), so the table starts with the
# accepted count at 0 and the seven reject codes at 1..7.
COUNTERS = Layout("", (
    ("cnt_accepted", 1, "frames accepted with the object present"),
    ("rej_source", 1, "source address not in the allowlist"),
    ("rej_short", 1, "shorter than the 5-byte header"),
    ("rej_items_overrun", 1, "ItemsInBlock promises more item headers than the datagram holds"),
    ("rej_item_size", 1, "ItemDataSize runs past the end (or an object body < 72 bytes)"),
    ("rej_non_finite", 1, "NaN/inf in an object's position or rotation"),
    ("rej_out_of_bound", 1, "|position| beyond pos_bound_m, or an Euler angle beyond 2 pi"),
    ("rej_frame_order", 1, "FrameNumber not advancing: duplicate, reordered, replayed"),
    ("cnt_absent", 1, "valid frames without the selected object"),
    ("cnt_repeated", 1, "valid frames with a repeated (stale) pose, FLAG_REPEAT_IS_STALE only"),
    ("cnt_unknown_items", 1, "items of unknown type skipped by ItemDataSize (not a reject)"),
))
CNT_ACCEPTED = COUNTERS.CNT_ACCEPTED
REJ_SOURCE = COUNTERS.REJ_SOURCE
REJ_SHORT = COUNTERS.REJ_SHORT
REJ_ITEMS_OVERRUN = COUNTERS.REJ_ITEMS_OVERRUN
REJ_ITEM_SIZE = COUNTERS.REJ_ITEM_SIZE
REJ_NON_FINITE = COUNTERS.REJ_NON_FINITE
REJ_OUT_OF_BOUND = COUNTERS.REJ_OUT_OF_BOUND
REJ_FRAME_ORDER = COUNTERS.REJ_FRAME_ORDER
CNT_ABSENT = COUNTERS.CNT_ABSENT
CNT_REPEATED = COUNTERS.CNT_REPEATED
CNT_UNKNOWN_ITEMS = COUNTERS.CNT_UNKNOWN_ITEMS
N_COUNTERS = COUNTERS.size

REJECT_CODES = (
    REJ_SOURCE,
    REJ_SHORT,
    REJ_ITEMS_OVERRUN,
    REJ_ITEM_SIZE,
    REJ_NON_FINITE,
    REJ_OUT_OF_BOUND,
    REJ_FRAME_ORDER,
)
# REJECT_NAMES[i] names REJECT_CODES[i]; also ``REJECT_NAMES[code - 1]``.
REJECT_NAMES = (
    "source",
    "short_header",
    "items_overrun",
    "item_size_overrun",
    "non_finite",
    "out_of_bound",
    "frame_not_advancing",
)

# ---- parser state (``state`` is int64[N_STATE]) ---------------------------------------
PARSER_STATE = Layout("VS_", (
    ("have_last", 1, "1 once a frame has been accepted"),
    ("last_frame", 1, "last accepted FrameNumber (0 .. 2**32-1)"),
    ("window", 1, "forward window for FrameNumber advance"),
    ("flags", 1, "option bits, see FLAG_*"),
    ("have_pose", 1, "1 once ``out`` holds a pose written by the parser"),
    ("last_items", 1, "ItemsInBlock of the last accepted frame (diagnostics)"),
), size=8)
VS_HAVE_LAST = PARSER_STATE.HAVE_LAST
VS_LAST_FRAME = PARSER_STATE.LAST_FRAME
VS_WINDOW = PARSER_STATE.WINDOW
VS_FLAGS = PARSER_STATE.FLAGS
VS_HAVE_POSE = PARSER_STATE.HAVE_POSE
VS_LAST_ITEMS = PARSER_STATE.LAST_ITEMS
N_STATE = PARSER_STATE.size
FLAG_REPEAT_IS_STALE = 1  # report a bit-identical repeated pose as POSE_REPEATED
DEFAULT_WINDOW = 2**31 - 1

HEADER_SIZE = 5
ITEM_HEADER_SIZE = 3
OBJECT_DATA_SIZE = 72
OBJECT_ITEM_SIZE = ITEM_HEADER_SIZE + OBJECT_DATA_SIZE  # 75
NAME_SIZE = 24
ITEM_OBJECT = 0
OUT_SIZE = 12  # out[0:3] position m, out[3:12] rotation matrix row-major
DEFAULT_PORT = 51001
_U32 = 2**32


# ---- bit casts (an intrinsic keeps cache=True working and costs nothing) ---------------
@intrinsic
def _u64_as_f64(typingctx, x):
    sig = types.float64(types.uint64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))

    return sig, codegen


@intrinsic
def _f64_as_u64(typingctx, x):
    sig = types.uint64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.uint64))

    return sig, codegen


def _make_load(target):
    """An intrinsic: unaligned load of a ``target`` at byte ``off`` of a uint8 array.

    One machine load instead of assembling bytes; used on little-endian hosts only,
    where the wire byte order is the native one. Callers have bounds-checked ``off``.
    """

    @intrinsic
    def load(typingctx, buf, off):
        sig = target(buf, off)

        def codegen(context, builder, signature, args):
            ary = context.make_array(signature.args[0])(context, builder, args[0])
            ptr = cgutils.pointer_add(builder, ary.data, args[1])
            lltype = context.get_value_type(target)
            return builder.load(builder.bitcast(ptr, lltype.as_pointer()), align=1)

        return sig, codegen

    return load


_load_u16 = _make_load(types.uint16)
_load_u32 = _make_load(types.uint32)
_load_f64 = _make_load(types.float64)


if sys.byteorder == "little":

    @njit(cache=True, inline="always")
    def _rd_u16(buf, off):
        return np.int64(_load_u16(buf, off))

    @njit(cache=True, inline="always")
    def _rd_u32(buf, off):
        return np.int64(_load_u32(buf, off))

    @njit(cache=True, inline="always")
    def _rd_f64(buf, off):
        return _load_f64(buf, off)

else:  # pragma: no cover - portable byte assembly for big-endian hosts

    @njit(cache=True, inline="always")
    def _rd_u16(buf, off):
        return np.int64(buf[off]) | (np.int64(buf[off + 1]) << 8)

    @njit(cache=True, inline="always")
    def _rd_u32(buf, off):
        return (
            np.int64(buf[off])
            | (np.int64(buf[off + 1]) << 8)
            | (np.int64(buf[off + 2]) << 16)
            | (np.int64(buf[off + 3]) << 24)
        )

    @njit(cache=True, inline="always")
    def _rd_f64(buf, off):
        v = np.uint64(0)
        for i in range(8):
            v |= np.uint64(buf[off + i]) << np.uint64(8 * i)
        return _u64_as_f64(v)


@njit(cache=True, inline="always")
def wr_f64(buf, off, x):
    v = _f64_as_u64(x)
    for i in range(8):
        buf[off + i] = np.uint8((v >> np.uint64(8 * i)) & np.uint64(0xFF))


# ---- rotations --------------------------------------------------------------------------
@njit(cache=True)
def euler_xyz_to_matrix(rx: float, ry: float, rz: float, R: np.ndarray) -> None:
    """Write ``R = Rx(rx)·Ry(ry)·Rz(rz)`` (Tracker's intrinsic XYZ) into ``R`` (3x3)."""
    ca, sa = np.cos(rx), np.sin(rx)
    cb, sb = np.cos(ry), np.sin(ry)
    cc, sc = np.cos(rz), np.sin(rz)
    R[0, 0] = cb * cc
    R[0, 1] = -cb * sc
    R[0, 2] = sb
    R[1, 0] = sa * sb * cc + ca * sc
    R[1, 1] = -sa * sb * sc + ca * cc
    R[1, 2] = -sa * cb
    R[2, 0] = -ca * sb * cc + sa * sc
    R[2, 1] = ca * sb * sc + sa * cc
    R[2, 2] = ca * cb


@njit(cache=True)
def matrix_to_euler_xyz(R: np.ndarray, out: np.ndarray) -> None:
    """Inverse of ``euler_xyz_to_matrix``: ``out[0:3] = (rx, ry, rz)``, ry in [-pi/2, pi/2].

    At gimbal lock (|cos ry| ~ 0) rz is set to 0 and rx absorbs the remaining rotation.
    """
    s = R[0, 2]
    if s > 1.0:
        s = 1.0
    elif s < -1.0:
        s = -1.0
    ry = np.arcsin(s)
    if abs(s) < 1.0 - 1e-12:
        rx = np.arctan2(-R[1, 2], R[2, 2])
        rz = np.arctan2(-R[0, 1], R[0, 0])
    else:
        rx = np.arctan2(R[2, 1], R[1, 1])
        rz = 0.0
    out[0] = rx
    out[1] = ry
    out[2] = rz


@njit(cache=True, inline="always")
def _decode_pose(buf, body):
    """The 12 output values (position m, rotation row-major) of the object at ``body``."""
    x = _rd_f64(buf, body + 24) / 1000.0
    y = _rd_f64(buf, body + 32) / 1000.0
    z = _rd_f64(buf, body + 40) / 1000.0
    a = _rd_f64(buf, body + 48)
    b = _rd_f64(buf, body + 56)
    c = _rd_f64(buf, body + 64)
    ca, sa = np.cos(a), np.sin(a)
    cb, sb = np.cos(b), np.sin(b)
    cc, sc = np.cos(c), np.sin(c)
    return (
        x,
        y,
        z,
        cb * cc,
        -cb * sc,
        sb,
        sa * sb * cc + ca * sc,
        -sa * sb * sc + ca * cc,
        -sa * cb,
        -ca * sb * cc + sa * sc,
        ca * sb * sc + sa * cc,
        ca * cb,
    )


@njit(cache=True, inline="always")
def _write_pose(buf, body, out, k):
    """Decode the pose at item body offset ``body`` into ``out[k, 0:12]`` (2-D out)."""
    p = _decode_pose(buf, body)
    for i in range(OUT_SIZE):
        out[k, i] = p[i]


# ---- encode -----------------------------------------------------------------------------
@njit(cache=True)
def encode_datagram(
    buf: np.ndarray,
    frame_number: int,
    names: np.ndarray,
    poses: np.ndarray,
    present: np.ndarray,
    block_size: int,
) -> int:
    """Encode one Tracker frame into ``buf``; return its length, or -1 if it cannot fit.

    ``poses[i] = (x, y, z [m], RotX, RotY, RotZ [rad])``; metres become millimetres on the
    wire. Objects with ``present[i]`` false are omitted, which is how Tracker reports
    occlusion. The datagram is zero-padded to ``block_size`` (no padding if <= 0), and
    -1 is returned if the items exceed the block, ``buf`` or 255 items.
    """
    n_obj = names.shape[0]
    count = 0
    for i in range(n_obj):
        if present[i]:
            count += 1
    used = HEADER_SIZE + OBJECT_ITEM_SIZE * count
    total = used if block_size <= 0 else block_size
    if count > 255 or used > total or total > buf.shape[0]:
        return -1
    fn = np.int64(frame_number) & np.int64(0xFFFFFFFF)
    for i in range(4):
        buf[i] = np.uint8((fn >> (8 * i)) & 0xFF)
    buf[4] = np.uint8(count)
    off = HEADER_SIZE
    for i in range(n_obj):
        if not present[i]:
            continue
        buf[off] = np.uint8(ITEM_OBJECT)
        buf[off + 1] = np.uint8(OBJECT_DATA_SIZE & 0xFF)
        buf[off + 2] = np.uint8(OBJECT_DATA_SIZE >> 8)
        for j in range(NAME_SIZE):
            buf[off + 3 + j] = names[i, j]
        for j in range(3):
            wr_f64(buf, off + 27 + 8 * j, poses[i, j] * 1000.0)
        for j in range(3):
            wr_f64(buf, off + 51 + 8 * j, poses[i, 3 + j])
        off += OBJECT_ITEM_SIZE
    for j in range(off, total):
        buf[j] = np.uint8(0)
    return total


# ---- validate ---------------------------------------------------------------------------
@njit(cache=True)
def _validate(buf, nbytes, source_ok, state, pos_bound_m, counters):
    """Common checks; return (status <= 0 reject code or 1 ok, frame number, n_items)."""
    if not source_ok:
        counters[REJ_SOURCE] += 1
        return -REJ_SOURCE, np.int64(0), np.int64(0)
    n = nbytes
    if n > buf.shape[0]:
        n = buf.shape[0]
    if n < HEADER_SIZE:
        counters[REJ_SHORT] += 1
        return -REJ_SHORT, np.int64(0), np.int64(0)
    frame = _rd_u32(buf, 0)
    n_items = np.int64(buf[4])
    bound_mm = pos_bound_m * 1000.0
    off = HEADER_SIZE
    for _ in range(n_items):
        if off + ITEM_HEADER_SIZE > n:
            counters[REJ_ITEMS_OVERRUN] += 1
            return -REJ_ITEMS_OVERRUN, frame, n_items
        item_id = buf[off]
        size = _rd_u16(buf, off + 1)
        body = off + ITEM_HEADER_SIZE
        if body + size > n or (item_id == ITEM_OBJECT and size < OBJECT_DATA_SIZE):
            counters[REJ_ITEM_SIZE] += 1
            return -REJ_ITEM_SIZE, frame, n_items
        off = body + size
    # Second pass over the (now known in-bounds) objects: values.
    off = HEADER_SIZE
    for _ in range(n_items):
        item_id = buf[off]
        size = _rd_u16(buf, off + 1)
        body = off + ITEM_HEADER_SIZE
        if item_id == ITEM_OBJECT:
            for j in range(6):
                v = _rd_f64(buf, body + NAME_SIZE + 8 * j)
                if not np.isfinite(v):
                    counters[REJ_NON_FINITE] += 1
                    return -REJ_NON_FINITE, frame, n_items
            for j in range(3):
                if abs(_rd_f64(buf, body + NAME_SIZE + 8 * j)) > bound_mm:
                    counters[REJ_OUT_OF_BOUND] += 1
                    return -REJ_OUT_OF_BOUND, frame, n_items
            for j in range(3, 6):  # Tracker's Euler angles lie in (-pi, pi]: 1e308 is junk
                if abs(_rd_f64(buf, body + NAME_SIZE + 8 * j)) > MAX_EULER_RAD:
                    counters[REJ_OUT_OF_BOUND] += 1
                    return -REJ_OUT_OF_BOUND, frame, n_items
        off = body + size
    if state[VS_HAVE_LAST] != 0:
        d = (frame - state[VS_LAST_FRAME]) % _U32
        if d == 0 or d > state[VS_WINDOW]:
            counters[REJ_FRAME_ORDER] += 1
            return -REJ_FRAME_ORDER, frame, n_items
    return np.int64(1), frame, n_items


@njit(cache=True, inline="always")
def _name_matches(buf, name_off, want):
    for j in range(NAME_SIZE):
        w = want[j]
        if buf[name_off + j] != w:
            return False
        if w == 0:
            return True
    return True


@njit(cache=True)
def _advance(state, frame, n_items):
    state[VS_HAVE_LAST] = 1
    state[VS_LAST_FRAME] = frame
    state[VS_LAST_ITEMS] = n_items


# ---- parse ------------------------------------------------------------------------------
@njit(cache=True)
def parse_datagram(
    buf: np.ndarray,
    nbytes: int,
    source_ok: bool,
    want_name: np.ndarray,
    state: np.ndarray,
    pos_bound_m: float,
    counters: np.ndarray,
    out: np.ndarray,
) -> int:
    """Validate one datagram and extract the object named ``want_name`` (uint8[24]).

    Returns ACCEPTED (``out[0:3]`` position m, ``out[3:12]`` rotation row-major),
    OBJECT_ABSENT (valid frame, object occluded; ``out`` untouched), POSE_REPEATED (only
    with FLAG_REPEAT_IS_STALE: bit-identical pose, i.e. Tracker repeating an occluded
    object's last pose) or ``-REJ_*``. A reject touches neither ``out`` nor the
    frame-number state; every outcome is counted in ``counters``.
    """
    status, frame, n_items = _validate(buf, nbytes, source_ok, state, pos_bound_m, counters)
    if status <= 0:
        return status
    off = HEADER_SIZE
    found = -1
    for _ in range(n_items):
        item_id = buf[off]
        size = _rd_u16(buf, off + 1)
        body = off + ITEM_HEADER_SIZE
        if item_id == ITEM_OBJECT:
            if found < 0 and _name_matches(buf, body, want_name):
                found = body
        else:
            counters[CNT_UNKNOWN_ITEMS] += 1
        off = body + size
    _advance(state, frame, n_items)
    if found < 0:
        counters[CNT_ABSENT] += 1
        return OBJECT_ABSENT
    p = _decode_pose(buf, found)
    if (state[VS_FLAGS] & FLAG_REPEAT_IS_STALE) != 0 and state[VS_HAVE_POSE] != 0:
        same = True
        for i in range(OUT_SIZE):
            if p[i] != out[i]:
                same = False
        if same:
            counters[CNT_REPEATED] += 1
            return POSE_REPEATED
    for i in range(OUT_SIZE):
        out[i] = p[i]
    state[VS_HAVE_POSE] = 1
    counters[CNT_ACCEPTED] += 1
    return ACCEPTED


@njit(cache=True)
def parse_datagram_all(
    buf: np.ndarray,
    nbytes: int,
    source_ok: bool,
    state: np.ndarray,
    pos_bound_m: float,
    counters: np.ndarray,
    names_out: np.ndarray,
    out: np.ndarray,
) -> int:
    """Validate one datagram and extract every object (up to ``names_out.shape[0]``).

    Returns the number of objects written (``names_out[k]`` name, ``out[k, 0:12]`` pose as
    in ``parse_datagram``), which is 0 for a valid empty frame, or ``-REJ_*``. For tools
    that do not know the object names in advance (``hil-vicon listen``).
    """
    status, frame, n_items = _validate(buf, nbytes, source_ok, state, pos_bound_m, counters)
    if status <= 0:
        return status
    cap = names_out.shape[0]
    k = 0
    off = HEADER_SIZE
    for _ in range(n_items):
        item_id = buf[off]
        size = _rd_u16(buf, off + 1)
        body = off + ITEM_HEADER_SIZE
        if item_id == ITEM_OBJECT:
            if k < cap:
                for j in range(NAME_SIZE):
                    names_out[k, j] = buf[body + j]
                _write_pose(buf, body, out, k)
                k += 1
        else:
            counters[CNT_UNKNOWN_ITEMS] += 1
        off = body + size
    _advance(state, frame, n_items)
    if k == 0:
        counters[CNT_ABSENT] += 1
    else:
        counters[CNT_ACCEPTED] += 1
    return k


# ---- Python-side helpers (setup time only) ------------------------------------------------
def name_bytes(name: str) -> np.ndarray:
    """Tracker's NUL-padded 24-byte ItemName for ``name`` (UTF-8, 1..24 bytes, no NUL)."""
    raw = name.encode("utf-8")
    if not 1 <= len(raw) <= NAME_SIZE or b"\x00" in raw:
        raise ValueError(f"object name must be 1..{NAME_SIZE} bytes without NUL, got {name!r}")
    out = np.zeros(NAME_SIZE, dtype=np.uint8)
    out[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    return out


def decode_name(raw: np.ndarray | bytes) -> str:
    """Inverse of ``name_bytes``: the bytes before the first NUL, decoded leniently."""
    b = bytes(raw).split(b"\x00", 1)[0]
    return b.decode("utf-8", errors="replace")


def new_state(window: int = DEFAULT_WINDOW, repeat_is_stale: bool = False) -> np.ndarray:
    """Fresh parser state: no frame seen yet; ``window`` frames of forward acceptance."""
    if not 1 <= window <= _U32 - 1:
        raise ValueError(f"frame window must be in [1, 2**32-1], got {window}")
    state = np.zeros(N_STATE, dtype=np.int64)
    state[VS_WINDOW] = window
    state[VS_FLAGS] = FLAG_REPEAT_IS_STALE if repeat_is_stale else 0
    return state


def reset_state(state: np.ndarray) -> None:
    """Forget the last frame number (e.g. after a Tracker restart); keep the options."""
    state[VS_HAVE_LAST] = 0
    state[VS_LAST_FRAME] = 0
    state[VS_HAVE_POSE] = 0


def new_counters() -> np.ndarray:
    """Zeroed counter array, indexed by CNT_* / REJ_*."""
    return np.zeros(N_COUNTERS, dtype=np.int64)


def reject_counts(counters: np.ndarray) -> dict[str, int]:
    """Reject counters by name (for reports and the ``listen`` summary line)."""
    pairs = zip(REJECT_CODES, REJECT_NAMES, strict=True)
    return {name: int(counters[code]) for code, name in pairs}


def counter_summary(counters: np.ndarray) -> dict[str, int]:
    """All counters by name: accepted, absent, repeated, unknown items, and each reject."""
    out = {
        "accepted": int(counters[CNT_ACCEPTED]),
        "absent": int(counters[CNT_ABSENT]),
        "repeated": int(counters[CNT_REPEATED]),
        "unknown_items": int(counters[CNT_UNKNOWN_ITEMS]),
    }
    out.update(reject_counts(counters))
    return out

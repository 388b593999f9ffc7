"""Vicon UDP wire format: encode/parse against hand-built bytes and an independent reader."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.mocap import vicon_wire as w

BOUND_M = 10.0
HDR = struct.Struct("<IB")
OBJ = struct.Struct("<BH24s6d")


def obj_item(name: bytes, mm=(0.0, 0.0, 0.0), rot=(0.0, 0.0, 0.0)) -> bytes:
    return OBJ.pack(0, 72, name, *mm, *rot)


def datagram(frame: int, items: list[bytes], count: int | None = None, pad_to: int = 0) -> bytes:
    body = HDR.pack(frame, len(items) if count is None else count) + b"".join(items)
    return body + b"\0" * max(0, pad_to - len(body))


def to_buf(data: bytes, size: int = 2048) -> tuple[np.ndarray, int]:
    buf = np.zeros(max(size, len(data)), dtype=np.uint8)
    buf[: len(data)] = np.frombuffer(data, dtype=np.uint8)
    return buf, len(data)


def rot_ref(a: float, b: float, c: float) -> np.ndarray:
    ca, sa = math.cos(a), math.sin(a)
    cb, sb = math.cos(b), math.sin(b)
    cc, sc = math.cos(c), math.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


class Parser:
    """One receiver: state, counters and out, as the kernel would hold them."""

    def __init__(self, name: str = "bee", window: int = w.DEFAULT_WINDOW, stale: bool = False):
        self.want = w.name_bytes(name)
        self.state = w.new_state(window, repeat_is_stale=stale)
        self.counters = w.new_counters()
        self.out = np.full(w.OUT_SIZE, -7.0)

    def __call__(self, data: bytes, source_ok: bool = True, nbytes: int | None = None) -> int:
        buf, n = to_buf(data)
        return int(
            w.parse_datagram(
                buf, n if nbytes is None else nbytes, source_ok, self.want, self.state,
                BOUND_M, self.counters, self.out,
            )
        )  # fmt: skip


# ---- values ---------------------------------------------------------------------------------
def test_hand_built_datagram_parses_mm_to_m_and_euler_xyz_intrinsic():
    rot = (0.3, -0.4, 1.1)
    data = datagram(42, [obj_item(b"bee", (123.5, -250.0, 1000.25), rot)], pad_to=256)
    p = Parser()
    assert p(data) == w.ACCEPTED
    np.testing.assert_allclose(p.out[0:3], [0.1235, -0.25, 1.00025], rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.out[3:12].reshape(3, 3), rot_ref(*rot), atol=1e-15)
    assert p.state[w.VS_LAST_FRAME] == 42
    assert p.counters[w.CNT_ACCEPTED] == 1


def test_rotation_convention_is_intrinsic_xyz_not_extrinsic():
    # A pure RotX then RotZ: intrinsic R = Rx·Rz differs from the extrinsic Rz·Rx.
    a, c = 0.7, 0.9
    p = Parser()
    assert p(datagram(1, [obj_item(b"bee", rot=(a, 0.0, c))])) == w.ACCEPTED
    R = p.out[3:12].reshape(3, 3)
    np.testing.assert_allclose(R, rot_ref(a, 0, 0) @ rot_ref(0, 0, c), atol=1e-15)
    assert not np.allclose(R, rot_ref(0, 0, c) @ rot_ref(a, 0, 0), atol=1e-3)


def test_selects_object_by_exact_name_among_several():
    items = [
        obj_item(b"bee2", (1.0, 0, 0)),
        obj_item(b"be", (2.0, 0, 0)),
        obj_item(b"bee\0garbage", (3.0, 0, 0)),  # bytes after the NUL are ignored
        obj_item(b"bee", (4.0, 0, 0)),
    ]
    p = Parser()
    assert p(datagram(1, items)) == w.ACCEPTED
    assert p.out[0] == pytest.approx(0.003)


def test_full_24_byte_name_matches():
    name = "x" * 24
    p = Parser(name)
    assert p(datagram(1, [obj_item(name.encode(), (5.0, 0, 0))])) == w.ACCEPTED
    assert p.out[0] == pytest.approx(0.005)


def test_absent_object_is_valid_frame_and_advances_frame_number():
    p = Parser()
    assert p(datagram(10, [obj_item(b"wand")])) == w.OBJECT_ABSENT
    assert p.out[0] == -7.0
    assert p.counters[w.CNT_ABSENT] == 1
    assert p(datagram(10, [obj_item(b"bee")])) == -w.REJ_FRAME_ORDER  # 10 was consumed
    assert p(datagram(11, [])) == w.OBJECT_ABSENT  # an empty frame is valid too


def test_unknown_item_type_is_skipped_by_item_data_size():
    unknown = struct.pack("<BH", 7, 10) + bytes(range(10))
    empty_unknown = struct.pack("<BH", 200, 0)
    data = datagram(3, [unknown, empty_unknown, obj_item(b"bee", (9.0, 8.0, 7.0))])
    p = Parser()
    assert p(data) == w.ACCEPTED
    np.testing.assert_allclose(p.out[0:3], [0.009, 0.008, 0.007])
    assert p.counters[w.CNT_UNKNOWN_ITEMS] == 2


def test_object_with_larger_item_data_size_reads_first_72_bytes_and_steps_over_rest():
    big = struct.pack("<BH24s6d", 0, 80, b"wand", 0, 0, 0, 0, 0, 0) + b"\xff" * 8
    p = Parser()
    assert p(datagram(3, [big, obj_item(b"bee", (1.0, 2.0, 3.0))])) == w.ACCEPTED
    np.testing.assert_allclose(p.out[0:3], [0.001, 0.002, 0.003])


def test_repeated_pose_reported_stale_only_when_asked():
    item = obj_item(b"bee", (1.0, 2.0, 3.0), (0.1, 0.2, 0.3))
    plain = Parser()
    assert plain(datagram(1, [item])) == w.ACCEPTED
    assert plain(datagram(2, [item])) == w.ACCEPTED
    stale = Parser(stale=True)
    assert stale(datagram(1, [item])) == w.ACCEPTED
    assert stale(datagram(2, [item])) == w.POSE_REPEATED
    assert stale.state[w.VS_LAST_FRAME] == 2 and stale.counters[w.CNT_REPEATED] == 1
    moved = obj_item(b"bee", (1.0, 2.0, 3.0), (0.1, 0.2, 0.30001))
    assert stale(datagram(3, [moved])) == w.ACCEPTED


# ---- encode ---------------------------------------------------------------------------------
def test_encode_matches_struct_layout_and_pads_with_zeros():
    names = np.stack([w.name_bytes("bee"), w.name_bytes("wand")])
    poses = np.array([[0.5, -0.25, 0.125, 0.1, 0.2, 0.3], [1.0, 2.0, 3.0, 0.0, 0.0, -1.0]])
    buf = np.full(1024, 0xAA, dtype=np.uint8)
    n = w.encode_datagram(buf, 2**32 + 5, names, poses, np.array([True, True]), 512)
    assert n == 512
    expected = datagram(
        5,
        [obj_item(b"bee", (500.0, -250.0, 125.0), (0.1, 0.2, 0.3)),
         obj_item(b"wand", (1000.0, 2000.0, 3000.0), (0.0, 0.0, -1.0))],
        pad_to=512,
    )  # fmt: skip
    assert buf[:n].tobytes() == expected


def test_encode_omits_absent_objects_and_reports_no_fit():
    names = np.stack([w.name_bytes("a"), w.name_bytes("b")])
    poses = np.zeros((2, 6))
    buf = np.zeros(256, dtype=np.uint8)
    n = w.encode_datagram(buf, 1, names, poses, np.array([False, True]), 0)
    assert n == 5 + 75
    assert HDR.unpack_from(buf)[1] == 1 and OBJ.unpack_from(buf, 5)[2].rstrip(b"\0") == b"b"
    assert w.encode_datagram(buf, 1, names, poses, np.array([True, True]), 100) == -1
    assert w.encode_datagram(buf, 1, names, poses, np.array([True, True]), 512) == -1  # > buf


def test_round_trip_many_objects():
    rng = np.random.default_rng(5)
    n_obj = 13  # the most a 1024-byte block holds
    names = np.stack([w.name_bytes(f"obj{i}") for i in range(n_obj)])
    poses = np.column_stack([rng.uniform(-5, 5, (n_obj, 3)), rng.uniform(-1.5, 1.5, (n_obj, 3))])
    buf = np.zeros(1024, dtype=np.uint8)
    n = w.encode_datagram(buf, 77, names, poses, np.ones(n_obj, dtype=np.bool_), 1024)
    assert n == 1024
    for i in (0, 6, 12):
        p = Parser(f"obj{i}")
        assert p(buf[:n].tobytes()) == w.ACCEPTED
        np.testing.assert_allclose(p.out[0:3], poses[i, 0:3], rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(p.out[3:12].reshape(3, 3), rot_ref(*poses[i, 3:6]), atol=1e-15)
    names_out = np.zeros((16, 24), dtype=np.uint8)
    out = np.zeros((16, 12))
    k = w.parse_datagram_all(buf, n, True, w.new_state(), BOUND_M, w.new_counters(), names_out, out)
    assert k == n_obj
    assert [w.decode_name(r) for r in names_out[:k]] == [f"obj{i}" for i in range(n_obj)]
    np.testing.assert_allclose(out[:k, 0:3], poses[:, 0:3], rtol=1e-15, atol=1e-15)


@settings(deadline=None, max_examples=200)
@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_euler_matrix_round_trip(a, b, c):
    R = np.zeros((3, 3))
    w.euler_xyz_to_matrix(a, b, c, R)
    np.testing.assert_allclose(R, rot_ref(a, b, c), atol=1e-14)
    e = np.zeros(3)
    w.matrix_to_euler_xyz(R, e)
    R2 = np.zeros((3, 3))
    w.euler_xyz_to_matrix(e[0], e[1], e[2], R2)
    np.testing.assert_allclose(R2, R, atol=1e-9)


def test_name_bytes_validation():
    assert w.name_bytes("bee").tobytes() == b"bee" + b"\0" * 21
    for bad in ("", "x" * 25, "a\0b"):
        with pytest.raises(ValueError):
            w.name_bytes(bad)


# ---- rejects --------------------------------------------------------------------------------
GOOD = obj_item(b"bee", (100.0, 200.0, 300.0), (0.1, 0.2, 0.3))
REJECT_CASES = {
    "source": (datagram(6, [GOOD]), False, w.REJ_SOURCE),
    "short_header": (b"\x06\x00\x00\x00", True, w.REJ_SHORT),
    "empty": (b"", True, w.REJ_SHORT),
    "items_overrun": (datagram(6, [GOOD], count=2), True, w.REJ_ITEMS_OVERRUN),
    "items_overrun_two_missing": (datagram(6, [GOOD], count=3), True,
                                     w.REJ_ITEMS_OVERRUN),
    "item_size_overrun": (datagram(6, [GOOD])[:79], True, w.REJ_ITEM_SIZE),
    "item_size_field_too_big": (datagram(6, [struct.pack("<BH", 9, 1000) + b"\0" * 20]), True,
                                w.REJ_ITEM_SIZE),
    "object_body_too_small": (datagram(6, [struct.pack("<BH", 0, 40) + b"\0" * 40]), True,
                              w.REJ_ITEM_SIZE),
    "nan_position": (datagram(6, [obj_item(b"bee", (math.nan, 0, 0))]), True, w.REJ_NON_FINITE),
    "inf_rotation": (datagram(6, [obj_item(b"bee", rot=(0, -math.inf, 0))]), True,
                     w.REJ_NON_FINITE),
    "nan_in_other_object": (datagram(6, [GOOD, obj_item(b"wand", (0, 0, math.nan))]), True,
                            w.REJ_NON_FINITE),
    "out_of_bound": (datagram(6, [obj_item(b"bee", (0, -10000.5, 0))]), True,
                     w.REJ_OUT_OF_BOUND),
    "euler_angle_1e308": (datagram(6, [obj_item(b"bee", rot=(0, 1e308, 0))]), True,
                          w.REJ_OUT_OF_BOUND),
    "duplicate_frame": (datagram(5, [GOOD]), True, w.REJ_FRAME_ORDER),
    "older_frame": (datagram(4, [GOOD]), True, w.REJ_FRAME_ORDER),
    "replayed_far_past": (datagram(5 - 2**31 + 2**32, [GOOD]), True, w.REJ_FRAME_ORDER),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(REJECT_CASES))
def test_each_reject_counts_its_reason_and_touches_nothing(case):
    data, source_ok, code = REJECT_CASES[case]
    p = Parser()
    assert p(datagram(5, [obj_item(b"bee", (1.0, 1.0, 1.0))])) == w.ACCEPTED
    out_before = p.out.copy()
    state_before = p.state.copy()
    counters_before = p.counters.copy()
    assert p(data, source_ok) == -code
    np.testing.assert_array_equal(p.out, out_before)
    np.testing.assert_array_equal(p.state, state_before)
    delta = p.counters - counters_before
    expected = np.zeros(w.N_COUNTERS, dtype=np.int64)
    expected[code] = 1
    np.testing.assert_array_equal(delta, expected)
    # ... and the next good frame is still accepted.
    assert p(datagram(6, [GOOD])) == w.ACCEPTED


def test_reject_names_line_up_with_codes():
    assert len(w.REJECT_NAMES) == len(w.REJECT_CODES)
    for code, name in zip(w.REJECT_CODES, w.REJECT_NAMES, strict=True):
        assert w.REJECT_NAMES[code - 1] == name
    c = w.new_counters()
    c[w.REJ_OUT_OF_BOUND] = 3
    assert w.reject_counts(c)["out_of_bound"] == 3


def test_nbytes_beyond_buffer_is_clamped_and_negative_is_short():
    p = Parser()
    buf, n = to_buf(datagram(1, [GOOD]), size=80)
    assert w.parse_datagram(buf, 10**6, True, p.want, p.state, BOUND_M, p.counters, p.out) == 1
    assert p(datagram(2, [GOOD]), nbytes=-3) == -w.REJ_SHORT


def test_bound_is_per_axis_and_inclusive():
    p = Parser()
    assert p(datagram(1, [obj_item(b"bee", (10000.0, -10000.0, 10000.0))])) == w.ACCEPTED


# ---- frame numbers ----------------------------------------------------------------------------
def test_frame_number_wraps_around_uint32():
    p = Parser()
    for fn in (2**32 - 2, 2**32 - 1, 0, 1):
        assert p(datagram(fn, [GOOD])) == w.ACCEPTED, fn
    assert p(datagram(2**32 - 1, [GOOD])) == -w.REJ_FRAME_ORDER  # pre-wrap frame is old now
    assert p.counters[w.CNT_ACCEPTED] == 4


def test_forward_window_edges_and_gaps():
    p = Parser(window=100)
    assert p(datagram(1000, [GOOD])) == w.ACCEPTED
    assert p(datagram(1100, [GOOD])) == w.ACCEPTED  # gap of exactly the window
    assert p(datagram(1201, [GOOD])) == -w.REJ_FRAME_ORDER  # beyond the window
    d = Parser()  # default window: forward half of the circle
    assert d(datagram(0, [GOOD])) == w.ACCEPTED
    assert d(datagram(2**31 - 1, [GOOD])) == w.ACCEPTED
    assert d(datagram(2**32 - 1, [GOOD])) == -w.REJ_FRAME_ORDER  # 2**31 ahead: not "newer"
    assert d(datagram(2**32 - 2, [GOOD])) == w.ACCEPTED  # 2**31 - 1 ahead
    assert d(datagram(2**31 - 2, [GOOD])) == -w.REJ_FRAME_ORDER  # 2**31 behind
    assert d(datagram(2**31 - 3, [GOOD])) == w.ACCEPTED  # 2**31 - 1 ahead, via the wrap


def test_reset_state_accepts_a_restarted_tracker():
    p = Parser()
    assert p(datagram(500000, [GOOD])) == w.ACCEPTED
    assert p(datagram(0, [GOOD])) == -w.REJ_FRAME_ORDER
    w.reset_state(p.state)
    assert p(datagram(0, [GOOD])) == w.ACCEPTED
    assert p.state[w.VS_WINDOW] == w.DEFAULT_WINDOW


# ---- property: never crashes, never accepts a malformed datagram --------------------------------
def reference_status(data: bytes, bound_m: float, want: bytes) -> tuple[int, tuple | None]:
    """An independent, plain-struct statement of docs/vicon_udp.md's format rules."""
    if len(data) < 5:
        return -w.REJ_SHORT, None
    _, count = HDR.unpack_from(data)
    off, objs = 5, []
    for _ in range(count):
        if off + 3 > len(data):
            return -w.REJ_ITEMS_OVERRUN, None
        item_id, size = struct.unpack_from("<BH", data, off)
        if off + 3 + size > len(data) or (item_id == 0 and size < 72):
            return -w.REJ_ITEM_SIZE, None
        if item_id == 0:
            objs.append(struct.unpack_from("<24s6d", data, off + 3))
        off += 3 + size
    for rec in objs:
        if not all(math.isfinite(v) for v in rec[1:]):
            return -w.REJ_NON_FINITE, None
        if any(abs(v) > bound_m * 1000.0 for v in rec[1:4]):
            return -w.REJ_OUT_OF_BOUND, None
        if any(abs(v) > 2 * math.pi for v in rec[4:7]):
            return -w.REJ_OUT_OF_BOUND, None
    for rec in objs:
        if rec[0].split(b"\0", 1)[0] == want:
            return w.ACCEPTED, rec
    return w.OBJECT_ABSENT, None


finite_or_not = st.one_of(
    st.floats(-2e4, 2e4),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e12, 0.0]),
)
names = st.sampled_from([b"bee", b"bee2", b"wand", b"", b"bee\0junk", b"x" * 24])


@st.composite
def items(draw):
    kind = draw(st.sampled_from(["obj", "obj", "obj", "unknown", "badsize"]))
    if kind == "obj":
        vals = [draw(finite_or_not) for _ in range(6)]
        return OBJ.pack(0, 72, draw(names), *vals)
    if kind == "unknown":
        n = draw(st.integers(0, 40))
        return struct.pack("<BH", draw(st.integers(1, 255)), n) + draw(st.binary(min_size=n,
                                                                                 max_size=n))
    return struct.pack("<BH", draw(st.integers(0, 255)), draw(st.integers(0, 65535)))


@st.composite
def datagrams(draw):
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=300))
    its = draw(st.lists(items(), max_size=5))
    count = draw(st.one_of(st.just(len(its)), st.integers(0, 255)))
    data = datagram(draw(st.integers(0, 2**32 - 1)), its, count=count)
    data += b"\0" * draw(st.integers(0, 64))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    if draw(st.booleans()) and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1 :]
    return data


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(datagrams())
def test_fuzz_parser_agrees_with_reference_and_never_accepts_malformed(data):
    p = Parser()  # fresh state: frame ordering is covered by the tests above
    status = p(data)
    expected, rec = reference_status(data, BOUND_M, b"bee")
    assert status == expected
    if status == w.ACCEPTED:
        np.testing.assert_allclose(p.out[0:3], np.array(rec[1:4]) / 1000.0, rtol=0, atol=0)
        np.testing.assert_allclose(p.out[3:12].reshape(3, 3), rot_ref(*rec[4:7]), atol=1e-12)
    else:
        assert np.all(p.out == -7.0)
    assert p.counters.sum() - p.counters[w.CNT_UNKNOWN_ITEMS] == 1  # exactly one outcome

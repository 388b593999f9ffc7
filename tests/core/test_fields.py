"""hil.core.fields.Layout: offsets, sizes and dtypes from one ordered field table."""

from __future__ import annotations

import numpy as np
import pytest

from hil.core.fields import Layout

T = Layout("T_", (
    ("a", 1, "a scalar"),
    ("vec", 3, "a 3-vector"),
    ("b", 1),
    ("mat", 9),
))


def test_offsets_are_cumulative_widths():
    assert [(f.name, f.offset, f.width) for f in T] == [
        ("a", 0, 1), ("vec", 1, 3), ("b", 4, 1), ("mat", 5, 9)]
    assert (T.A, T.VEC, T.B, T.MAT) == (0, 1, 4, 5)
    assert T.offset("vec") == T.offset("VEC") == 1
    assert T.width("mat") == 9
    assert T.slice("vec") == slice(1, 4)
    assert T.field("a").doc == "a scalar"


def test_size_and_padding():
    assert T.size == T.used == len(T) == 14
    p = Layout("P_", (("x", 2), ("y", 1)), size=8)
    assert (p.used, p.size) == (3, 8)
    with pytest.raises(ValueError, match="smaller"):
        Layout("P_", (("x", 2), ("y", 1)), size=2)


def test_offsets_are_plain_ints():
    # numba folds module-level Python ints into the code; a numpy integer would not be
    assert all(type(v) is int for v in (T.A, T.VEC, T.size))


def test_constants_and_binding_check():
    assert T.constants() == {"T_A": 0, "T_VEC": 1, "T_B": 4, "T_MAT": 5}
    ns = {"T_A": 0, "T_VEC": 1, "T_B": 4, "T_MAT": 5}
    assert T.unbound(ns) == []
    ns["T_B"] = 5
    del ns["T_MAT"]
    assert len(T.unbound(ns)) == 2
    # placeholders take room but bind nothing
    g = Layout("G_", (("pos", 3), ("_vel", 3), ("r", 9)))
    assert g.constants() == {"G_POS": 0, "G_R": 6}


@pytest.mark.parametrize("table, err", [
    ((("a", 1), ("a", 2)), "duplicate"),
    ((("a", 1), ("A", 2)), "duplicate"),
    ((("a", 0),), "positive"),
    ((("a", -1),), "positive"),
    ((("a", 1.0),), "int"),
    ((("a", True),), "int"),
    ((("not a name", 1),), "identifier"),
    ((("a",),), "name, width"),
    ((), "at least one"),
])
def test_bad_tables_are_refused(table, err):
    with pytest.raises((ValueError, TypeError), match=err):
        Layout("X_", table)


def test_unknown_field():
    with pytest.raises(AttributeError):
        _ = T.NOPE
    with pytest.raises(KeyError):
        T.offset("nope")


def test_dtype_and_column_name():
    dt = T.dtype()
    assert dt.names == ("a", "vec", "b", "mat")
    assert dt.itemsize == 8 * T.size
    assert dt["vec"].shape == (3,) and dt["a"].shape == ()
    rows = np.arange(2 * T.size, dtype=np.float64).reshape(2, T.size)
    rec = rows.view(dt).reshape(2)
    assert rec["b"][1] == T.size + T.B
    assert list(rec["vec"][0]) == [1.0, 2.0, 3.0]
    assert [T.column_name(c) for c in (0, 1, 3, 4, 13)] == ["a", "vec", "vec", "b", "mat"]
    with pytest.raises(IndexError):
        T.column_name(14)
    padded = Layout("P_", (("x", 1), ("y", 1)), size=4)
    assert padded.dtype(np.int64).itemsize == 32

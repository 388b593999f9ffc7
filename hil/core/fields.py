"""Field tables: one ordered table gives a flat array's offsets, its size and its dtype.

Compiled code passes state and parameters as flat arrays (float64 or int64) and indexes
them with module-level integer constants, which numba folds into the machine code. The
offsets are not numbered by hand: a module declares the layout once, as an ordered table
of ``(name, width[, doc])``, and binds its constants from it::

    SP = Layout("SP_", (
        ("stale_ticks", 1, "a pose older than this many ticks cuts off"),
        ("box_lo", 3, "geofence lower corner, m"),
        ("box_hi", 3),
    ), size=16)                     # optional: room to grow, >= the fields' total
    SP_STALE_TICKS = SP.STALE_TICKS  # plain ints at module level: compile-time constants
    SP_BOX_LO = SP.BOX_LO
    SP_BOX_HI = SP.BOX_HI
    SP_N = SP.size

A field's constant is ``prefix + name.upper()`` and its value the field's first index; a
field of width w occupies ``[offset, offset + w)``. Names starting with ``_`` are
placeholders (words this module does not read, e.g. the part of someone else's vector it
skips); they take room but are not bound. ``Layout.unbound(namespace)`` lists the fields
whose constant is missing or differs from the table (tests/test_layouts.py checks every
layout of the project with it).

Layer 0: imports nothing from the project (numpy only, lazily, for ``dtype``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple


class Field(NamedTuple):
    name: str
    offset: int
    width: int
    doc: str


class Layout:
    """An ordered table of fields laid out back to back from index 0."""

    def __init__(self, prefix: str, table: Iterable[tuple], *, size: int | None = None,
                 doc: str = ""):
        self.prefix = prefix
        self.doc = doc
        fields: list[Field] = []
        by_name: dict[str, Field] = {}
        offset = 0
        for row in table:
            if not 2 <= len(row) <= 3:
                raise ValueError(f"{prefix}: a field is (name, width[, doc]), got {row!r}")
            name, width = row[0], row[1]
            fdoc = row[2] if len(row) == 3 else ""
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"{prefix}: field name {name!r} is not an identifier")
            if type(width) is not int:
                raise TypeError(f"{prefix}{name}: width must be an int, got {width!r}")
            if width <= 0:
                raise ValueError(f"{prefix}{name}: width must be positive, got {width}")
            key = name.upper()
            if key in by_name:
                raise ValueError(f"{prefix}: duplicate field {name!r}")
            f = Field(name, offset, width, fdoc)
            fields.append(f)
            by_name[key] = f
            offset += width
        if not fields:
            raise ValueError(f"{prefix}: a layout needs at least one field")
        self.used = offset
        if size is None:
            size = offset
        if type(size) is not int or size < offset:
            raise ValueError(f"{prefix}: size {size!r} is smaller than the fields' {offset}")
        self.size = size
        self.fields: tuple[Field, ...] = tuple(fields)
        self._by_name = by_name

    # --- lookups ----------------------------------------------------------------------
    def field(self, name: str) -> Field:
        try:
            return self._by_name[name.upper()]
        except KeyError:
            raise KeyError(f"{self.prefix}: no field {name!r}") from None

    def offset(self, name: str) -> int:
        return self.field(name).offset

    def width(self, name: str) -> int:
        return self.field(name).width

    def slice(self, name: str) -> slice:
        f = self.field(name)
        return slice(f.offset, f.offset + f.width)

    def __getattr__(self, name: str) -> int:
        # only reached for names that are not attributes: the fields, by upper-case name
        if name.startswith("__") or "_by_name" not in self.__dict__:
            raise AttributeError(name)
        try:
            return self._by_name[name].offset
        except KeyError:
            raise AttributeError(f"{self.prefix}: no field {name!r}") from None

    def __len__(self) -> int:
        return self.size

    def __iter__(self):
        return iter(self.fields)

    def __repr__(self) -> str:
        return f"Layout({self.prefix!r}, {len(self.fields)} fields, size={self.size})"

    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def column_name(self, col: int) -> str:
        """The field a flat index belongs to (e.g. 7 -> 'pos_est'); IndexError past the end
        or in the padding."""
        for f in self.fields:
            if f.offset <= col < f.offset + f.width:
                return f.name
        raise IndexError(col)

    # --- the bound constants ----------------------------------------------------------
    def constants(self) -> dict[str, int]:
        """{constant name: offset} of every bound (non-placeholder) field."""
        return {self.prefix + f.name.upper(): f.offset
                for f in self.fields if not f.name.startswith("_")}

    def unbound(self, namespace: Mapping[str, Any]) -> list[str]:
        """Constants of this table that ``namespace`` lacks or binds to another value."""
        bad = []
        for const, off in self.constants().items():
            v = namespace.get(const)
            if type(v) is not int or v != off:
                bad.append(f"{const} (table {off}, module {v!r})")
        return bad

    # --- numpy ------------------------------------------------------------------------
    def dtype(self, base: Any = "float64"):
        """A structured dtype over one row (scalars for width 1, sub-arrays otherwise;
        the padding, if any, is kept in the itemsize)."""
        import numpy as np

        b = np.dtype(base)
        return np.dtype({
            "names": [f.name for f in self.fields],
            "formats": [b if f.width == 1 else (b, (f.width,)) for f in self.fields],
            "offsets": [f.offset * b.itemsize for f in self.fields],
            "itemsize": self.size * b.itemsize,
        })

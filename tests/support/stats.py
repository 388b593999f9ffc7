"""Checks on the percentile dictionaries the bench and the timing reports write."""

from __future__ import annotations

from typing import Any


def check_percentiles(d: dict[str, Any], keys: tuple[str, ...] = ("p50", "p99", "p999", "max")
                      ) -> None:
    vals = [d[k] for k in keys]
    assert all(v is not None and v >= 0 for v in vals), d
    assert vals == sorted(vals), d

"""JSON that other tools can read: no bare NaN or Infinity (not JSON, and rejected by
strict parsers such as ``jq`` and browsers); a non-finite number is written as null."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (NumPy's too) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):  # a dict, or a checked config's read-only view
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if hasattr(obj, "item") and hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0:
        return finite(obj.item())  # a NumPy scalar
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``obj``, refusing anything non-finite left."""
    return json.dumps(finite(obj), allow_nan=False, **kwargs)


def default(obj: Any) -> Any:
    """``json.dumps(..., default=default)``: a checked config (any Mapping) as the table it
    is, a NumPy scalar as its number, anything else as its ``str`` (a path, an enum) -
    never a config's repr in place of its keys (a digest or run id would ignore them)."""
    if isinstance(obj, Mapping):
        return dict(obj)
    if hasattr(obj, "item") and hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0:
        return obj.item()
    return str(obj)

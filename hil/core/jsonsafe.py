"""JSON that other tools can read: no bare NaN or Infinity (not JSON, and rejected by
strict parsers such as ``jq`` and browsers); a non-finite number is written as null."""

from __future__ import annotations

import json
import math
from typing import Any


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (NumPy's too) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if hasattr(obj, "item") and hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0:
        return finite(obj.item())  # a NumPy scalar
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``obj``, refusing anything non-finite left."""
    return json.dumps(finite(obj), allow_nan=False, **kwargs)

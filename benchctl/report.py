"""What the commands print: summaries as aligned text, or as one strict JSON object."""

from __future__ import annotations

import json
import math
from typing import Any


def strict_json(value: Any) -> str:
    """One line of strict JSON: NaN and ±Infinity become null (json.dumps would write them bare)."""
    return json.dumps(_finite(value), allow_nan=False)


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # numpy scalars
        return _finite(value.item())
    return value


def format_summary(summary: dict, indent: str = "") -> str:
    """``key  value`` lines, keys aligned; a nested dict is indented under its key."""

    def fmt(v):
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    width = max((len(k) for k in summary), default=0)
    lines = []
    for key, value in summary.items():
        if isinstance(value, dict):
            lines.append(f"{indent}{key}")
            lines.append(format_summary(value, indent + "  "))
        else:
            lines.append(f"{indent}{key:<{width}}  {fmt(value)}")
    return "\n".join(lines)

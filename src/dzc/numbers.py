"""JSON-ready numbers: finite floats (optionally rounded), None for missing or non-finite values."""

from __future__ import annotations

import math


def json_number(value, digits: int | None = None) -> float | None:
    """A JSON number, or None for a missing or non-finite value."""
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value):
        return None
    return round(value, digits) if digits is not None else value

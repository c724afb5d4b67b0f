"""Checks of numeric settings shared by constructors of the core and the node (finite, not negative)."""

from __future__ import annotations

import math

__all__ = ["require_non_negative"]


def require_non_negative(values: dict, prefix: str = "") -> None:
    """ValueError ``"{prefix}{name} must be finite and >= 0, got {value}"`` for the first of ``values``
    (name -> number, in order) that is NaN, inf or negative."""
    for name, v in values.items():
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"{prefix}{name} must be finite and >= 0, got {v}")

"""argparse value types shared by the bag tools' commands: finite numbers above (or at) zero.

A bad value raises ``argparse.ArgumentTypeError``, which argparse reports after the option's
name (``argument --rate: expected a finite number > 0, got '0'``).
"""

from __future__ import annotations

import argparse

__all__ = ["positive_number", "non_negative_number"]


def _finite_number(text: str, strict: bool) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 if strict else v >= 0) or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number {'>' if strict else '>='} 0, got {text!r}")
    return v


def positive_number(text: str) -> float:
    """A finite number > 0."""
    return _finite_number(text, strict=True)


def non_negative_number(text: str) -> float:
    """A finite number >= 0."""
    return _finite_number(text, strict=False)

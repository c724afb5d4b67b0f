"""Bad input refused with a reason code: a ValueError whose ``reason`` is a key of a documented table.

Whatever the node drops or refuses is counted per reason, so each refusal
carries a short, stable code next to its human-readable detail. A subclass
names its table in ``REASONS`` (code -> what it means); an unknown code is a
programming error (KeyError), never a silent new counter.
"""

from __future__ import annotations

from typing import ClassVar, Mapping

__all__ = ["ReasonError"]


class ReasonError(ValueError):
    """``str(exc)`` is ``"<reason>: <detail>"``; ``exc.reason`` is a key of ``type(exc).REASONS``."""

    REASONS: ClassVar[Mapping[str, str]] = {}

    def __init__(self, reason: str, detail: str):
        if reason not in self.REASONS:
            raise KeyError(f"unknown {type(self).__name__} reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

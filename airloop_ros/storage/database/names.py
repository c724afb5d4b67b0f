"""The strings a keyframe carries (a camera frame id, an environment name), and their limits.

Bounded (:data:`MAX_FRAME_ID_BYTES`, :data:`MAX_ENVIRONMENT_BYTES`, UTF-8) so
that one message cannot bloat every saved row or the memory. The database
stores each distinct value once (see :mod:`.persistence` for the saved table).
"""

from __future__ import annotations

MAX_FRAME_ID_BYTES = 256
MAX_ENVIRONMENT_BYTES = 128


def text_too_long(value: str, limit: int) -> int | None:
    """The UTF-8 length of ``value`` when it exceeds ``limit`` bytes, else None."""
    if len(value) <= limit // 4:  # at most 4 bytes per code point: surely short enough
        return None
    if len(value) > limit:  # at least 1 byte per code point; do not encode a huge string
        return len(value.encode("utf-8", "surrogatepass")) if len(value) <= 4 * limit else len(value)
    n = len(value.encode("utf-8", "surrogatepass"))
    return n if n > limit else None


def check_name(value, what: str, limit: int, reject, empty_reason: str, long_reason: str) -> str:
    """``value`` when a non-blank str of at most ``limit`` UTF-8 bytes; otherwise raises
    ``reject(reason, message)`` (a ReasonError class: the reason is its drop counter's key)."""
    if not isinstance(value, str) or not value.strip():
        raise reject(empty_reason, f"{what} must be a non-empty string")
    n = text_too_long(value, limit)
    if n is not None:
        raise reject(long_reason, f"{what} is {n} bytes (UTF-8) or more; the limit is {limit} bytes")
    return value


def check_text(what: str, value: str, limit: int) -> str:
    """``value`` when a str of at most ``limit`` UTF-8 bytes; TypeError / ValueError otherwise."""
    if not isinstance(value, str):
        raise TypeError(f"{what} must be a str, got {type(value).__name__}")
    n = text_too_long(value, limit)
    if n is not None:
        raise ValueError(f"{what} is {n}{'+' if len(value) > 4 * limit else ''} bytes (UTF-8); the limit is {limit}")
    return value

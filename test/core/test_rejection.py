"""rejection.ReasonError: the reason code leads the message and must be in the subclass's table."""

from __future__ import annotations

import pytest

from airloop_core.rejection import ReasonError


class Refused(ReasonError):
    REASONS = {"too_big": "larger than the limit"}


def test_reason_and_detail():
    e = Refused("too_big", "12 > 10 bytes")
    assert isinstance(e, ValueError)
    assert (e.reason, e.detail, str(e)) == ("too_big", "12 > 10 bytes", "too_big: 12 > 10 bytes")


def test_unknown_reason_is_a_programming_error():
    with pytest.raises(KeyError, match="unknown Refused reason 'other'"):
        Refused("other", "x")
    with pytest.raises(KeyError):
        ReasonError("too_big", "the base class has no reasons")

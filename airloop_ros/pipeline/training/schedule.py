"""The training steps the node owes: ``training.steps_per_keyframe`` per keyframe stored (the floor).

One rule for both places that schedule steps (the trainer thread, :mod:`.trainer`, and the learner
process, :mod:`.learner_child`):

- each keyframe stored in the memory adds ``per_keyframe`` to the credit; a whole step of credit is
  due;
- a due step that the memory cannot serve yet (the environment holds fewer than
  ``training.min_frames`` keyframes, or no triplet can be mined) keeps its credit, and the schedule
  waits for the next keyframe before trying again (no busy retry): the steps owed while a new
  environment's memory fills are paid as soon as it can serve them;
- the credit added while the memory cannot serve is bounded by ``max_debt`` steps (what the fill of
  ``min_frames`` keyframes owes): beyond it credit is forgiven and counted, so that a memory that
  cannot serve for a long time does not owe a burst of steps later. What was owed before it stopped
  serving (a learner behind its schedule) is never forgiven.

A restarted learner process starts from the credit its predecessor last reported (``credit``), so
that the steps owed when a learner dies are still paid by the next one, and from the fractional part
of what it had owed (``phase``), so that whole steps owed are counted the same as without the restart.

``per_keyframe`` 0: no schedule, a step is due whenever the memory may serve (train as fast as the
CPU allows).
"""

from __future__ import annotations

__all__ = ["StepSchedule", "max_debt"]


def max_debt(per_keyframe: float, min_frames: int) -> float:
    """The steps a schedule may keep owing: those of a memory filling up to ``min_frames`` keyframes (>= 1)."""
    return max(1.0, float(per_keyframe) * int(min_frames))


def _whole_steps(before: float, after: float) -> int:
    """Whole steps a running total crossed from ``before`` to ``after`` (fractional rates add up)."""
    return int(after + 1e-9) - int(before + 1e-9)


class StepSchedule:
    """Owed training steps, their credit and what was forgiven (module docstring). One thread owns it."""

    def __init__(self, per_keyframe: float, debt_limit: float, credit: float = 0.0, phase: float = 0.0):
        if not per_keyframe >= 0 or not debt_limit >= 1:
            raise ValueError(f"per_keyframe must be >= 0 and debt_limit >= 1, got {per_keyframe!r}, {debt_limit!r}")
        if not 0.0 <= credit < float("inf"):
            raise ValueError(f"credit carried over must be a finite number >= 0, got {credit!r}")
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase carried over must be in [0, 1), got {phase!r}")
        self.per_keyframe = float(per_keyframe)
        self.debt_limit = float(debt_limit)
        self.credit = float(credit) if per_keyframe else 0.0
        # the last step tried found the memory unable to serve it; ``_retry``: something changed since
        self.waiting = False
        self._retry = False
        self._wait_base = 0.0     # the credit when the memory stopped serving (a backlog: never forgiven)
        self._owed = float(phase) if per_keyframe else 0.0   # since the start (a predecessor's fraction)
        self._forgiven = 0.0

    @property
    def phase(self) -> float:
        """The fractional part of the steps owed so far (what a successor's count continues from)."""
        return self._owed % 1.0

    def owe(self) -> int:
        """A keyframe was stored: the whole steps newly owed."""
        self._retry = True
        if not self.per_keyframe:
            return 0
        owed0 = self._owed
        self._owed += self.per_keyframe
        self.credit += self.per_keyframe
        return _whole_steps(owed0, self._owed)

    def memory_changed(self) -> None:
        """The memory changed otherwise (loaded, an environment begun): a waiting step may be served now."""
        self._retry = True

    @property
    def due(self) -> bool:
        """Whether a step should be tried now."""
        if self.waiting and not self._retry:
            return False
        return not self.per_keyframe or self.credit >= 1.0 - 1e-9

    @property
    def pending(self) -> bool:
        """Whole steps of credit are kept (due or waiting for the memory)."""
        return bool(self.per_keyframe) and self.credit >= 1.0 - 1e-9

    def ran(self, served: bool) -> int:
        """The due step ran (``served``) or found the memory unable to serve it: its credit is kept, up to
        the bound over what was owed when the memory stopped serving. The whole steps newly forgiven.
        Only then is credit bounded: keyframes stored together (the trainer was busy) into a memory
        that serves owe all their steps."""
        began = not served and not self.waiting
        self.waiting, self._retry = not served, False
        if not self.per_keyframe:
            return 0
        if served:
            self.credit = max(0.0, self.credit - 1.0)
            return 0
        if began:
            self._wait_base = self.credit
        forgiven0 = self._forgiven
        limit = self._wait_base + self.debt_limit
        if self.credit > limit:
            self._forgiven += self.credit - limit
            self.credit = limit
        return _whole_steps(forgiven0, self._forgiven)

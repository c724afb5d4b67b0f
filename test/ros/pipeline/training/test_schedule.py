"""The owed-step schedule (airloop_ros/pipeline/training/schedule.py): credit, waiting, the debt bound."""

from __future__ import annotations

import pytest

from airloop_ros.pipeline.training.schedule import StepSchedule, max_debt


def _drive(schedule: StepSchedule, servable, keyframes: int) -> tuple[int, int, int]:
    """Store ``keyframes`` keyframes, running every due step as the trainer does; ``servable(n)``: whether the
    memory of ``n`` keyframes serves a step. (owed, done, forgiven)."""
    owed = done = forgiven = 0
    for n in range(1, keyframes + 1):
        owed += schedule.owe()
        while schedule.due:
            ok = servable(n)
            forgiven += schedule.ran(ok)
            done += ok
    return owed, done, forgiven


def test_steps_owed_while_the_memory_fills_are_paid_once_it_serves():
    s = StepSchedule(0.5, max_debt(0.5, 24))
    owed, done, forgiven = _drive(s, lambda n: n >= 24, 100)
    assert (owed, done, forgiven) == (50, 50, 0)
    assert s.credit == 0 and not s.pending


def test_a_blocked_step_is_tried_again_only_after_the_next_keyframe():
    s = StepSchedule(1.0, 10)
    s.owe()
    tries = 0
    while s.due:
        tries += 1
        s.ran(False)
    assert tries == 1 and s.pending and not s.due   # no busy retry: the credit waits
    s.memory_changed()                              # e.g. a state loaded: worth trying again
    assert s.due


def test_credit_beyond_the_bound_is_forgiven_and_counted():
    s = StepSchedule(0.5, max_debt(0.5, 8))        # at most 4 steps kept
    owed, done, forgiven = _drive(s, lambda n: False, 20)   # a memory that never serves (no triplet)
    # it stopped serving with 1 step owed: that one and 4 more are kept, the other 5 forgiven
    assert (owed, done) == (10, 0) and forgiven == 5 and s.credit == pytest.approx(5.0)
    owed2, done2, _ = _drive(s, lambda n: True, 3)   # it serves again: the kept 5 are paid, then the new
    assert (owed2, done2) == (1, 6) and s.credit == pytest.approx(0.5)


def test_a_backlog_owed_before_the_memory_stopped_serving_is_never_forgiven():
    s = StepSchedule(0.5, max_debt(0.5, 8))        # at most 4 steps of new credit kept
    assert sum(s.owe() for _ in range(20)) == 10   # the learner was behind: 10 steps owed, none run
    assert s.ran(False) == 0 and s.credit == pytest.approx(10.0)   # the memory fails once: nothing forgiven
    forgiven = 0
    for _ in range(12):                            # 6 more steps owed while it cannot serve
        s.owe()
        forgiven += s.ran(False)
    assert forgiven == 2 and s.credit == pytest.approx(14.0)   # the backlog 10 + at most 4 new


def test_keyframes_stored_together_owe_all_their_steps():
    s = StepSchedule(0.5, max_debt(0.5, 4))         # the bound: 2 steps
    s.owe(), s.owe()
    assert s.ran(False) == 0 and s.waiting           # 2 keyframes cannot serve: 1 step waits
    assert sum(s.owe() for _ in range(14)) == 7      # the trainer was busy: 14 more drained at once
    assert s.credit == pytest.approx(8.0)
    done = 0
    while s.due:
        s.ran(True)
        done += 1
    assert done == 8


def test_fractional_rates_owe_whole_steps():
    s = StepSchedule(0.3, 5)
    owed, done, _ = _drive(s, lambda n: True, 10)
    assert owed == 3 and done == 3


def test_no_schedule_makes_a_step_due_whenever_the_memory_may_serve():
    s = StepSchedule(0.0, 1)
    assert s.due and s.owe() == 0
    s.ran(True)
    assert s.due
    s.ran(False)
    assert not s.due
    s.owe()
    assert s.due
    s.ran(False)
    s.memory_changed()
    assert s.due


@pytest.mark.parametrize("rate, limit", [(-0.5, 4), (float("nan"), 4), (0.5, 0.5), (0.5, float("nan"))])
def test_bad_rates_are_refused(rate, limit):
    with pytest.raises(ValueError, match="per_keyframe"):
        StepSchedule(rate, limit)


def test_max_debt_is_the_fill_of_min_frames_and_at_least_one_step():
    assert max_debt(0.5, 24) == 12 and max_debt(0.5, 0) == 1 and max_debt(0.0, 24) == 1


def test_credit_carried_from_a_dead_learner_is_due_at_once_and_paid_before_new_credit():
    s = StepSchedule(0.5, 12, credit=2.5)
    assert s.due and s.pending
    s.ran(True)
    s.ran(True)
    assert not s.due and s.credit == pytest.approx(0.5)
    # the half step left and a new keyframe's half make one due step; the dead learner counted the
    # carried steps as owed already, so this one is the only one newly owed after two keyframes
    assert s.owe() == 0 and s.due and s.owe() == 1
    assert StepSchedule(0.0, 1, credit=3.0).credit == 0.0   # no schedule: nothing to carry


@pytest.mark.parametrize("credit", [-1.0, float("nan"), float("inf")])
def test_a_bad_carried_credit_is_refused(credit):
    with pytest.raises(ValueError, match="credit carried over"):
        StepSchedule(0.5, 12, credit=credit)


def test_a_successor_counts_whole_steps_owed_as_one_schedule_would():
    # one schedule over 4 keyframes at 0.5 against one that "dies" after 3 and hands its carry on;
    # without the phase the successor's first keyframe would complete a step that nobody counted owed
    whole = StepSchedule(0.5, 12)
    owed_whole = sum(whole.owe() for _ in range(4))
    first = StepSchedule(0.5, 12)
    owed = sum(first.owe() for _ in range(3))
    second = StepSchedule(0.5, 12, credit=first.credit, phase=first.phase)
    owed += second.owe()
    assert owed == owed_whole == 2 and second.credit == pytest.approx(whole.credit) == 2.0
    with pytest.raises(ValueError, match="phase carried over"):
        StepSchedule(0.5, 12, phase=1.0)

"""Consolidation while the robot is parked: train on the saved memory, move the database to the new model.

A robot docked overnight has hours of CPU it does not use. Between sessions the node's training
memory (saved with ``include_memory``) still holds the last session's keyframes and the older
sessions' keyframes that verified loops brought in as positives (``training.cross_session_positives``),
so more steps on it teach the descriptor the change between conditions before the next session
starts. :func:`consolidate` runs ``steps`` learner steps (the same :meth:`LifelongLearner.step` the
node's trainer runs), snapshots the model and re-embeds every stored keyframe with it (the same
:class:`~airloop_ros.reembedder.Reembedder`), so the saved state is one consistent pair of model
and database. The offline command is ``airloop-train STATE --steps N`` (:mod:`airloop_ros.train_cli`).
"""

from __future__ import annotations

import time

from .engine import Engine
from .trainer import make_snapshot

__all__ = ["consolidate"]


def consolidate(engine: Engine, steps: int) -> dict:
    """Up to ``steps`` training steps on ``engine``'s memory, then the database re-embedded (engine not started).

    Returns ``{'steps', 'model_version', 'reembedded', 'memory', 'seconds'}``. ``steps`` counts steps
    that ran: a memory that yields no triplet (too few keyframes, no positives) stops early.
    """
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    if engine.alive():
        raise RuntimeError("consolidate() works on an engine whose threads are not running")
    t0 = time.monotonic()
    learner = engine.trainer.learner
    done = 0
    for _ in range(int(steps)):
        if learner.step() is None:
            break
        done += 1
    snap = make_snapshot(learner)
    engine.trainer.latest = snap
    reembedded = engine.reembed_now(snap) if engine.p["reembed.enabled"] else False
    return {"steps": done, "model_version": snap.version, "reembedded": bool(reembedded),
            "memory": len(learner.memory), "seconds": round(time.monotonic() - t0, 2)}

"""Train / held-out test split of one environment's frames, by route position.

Frames are ordered by route position (``FrameRecord.index``, else stream
order); position ``p`` in ``0..N-1``.

* ``'tail'`` (default): train = the first ``ceil((1 - f) N)`` positions, test =
  the rest, with ``f = test_fraction``. The test places are a contiguous stretch
  of route never seen in training in any environment (frame-aligned data sets
  like Nordland hold the same places in every season), so BWT/FWT measure
  generalisation to unseen places, as the Nordland "recommended split" does
  with its held-out route sections.
* ``'blocks'``: the route is cut into blocks of ``block`` positions; every
  ``round(1/f)``-th block (the last one of each group) is test. Test scenery is
  spread along the route (e.g. tunnels, stations everywhere), at the price of
  train/test neighbours at block edges; positives never cross a block edge in
  evaluation because each environment's test set is evaluated on its own.
"""

from __future__ import annotations

import math

SPLIT_MODES = ("tail", "blocks")


def split_positions(n: int, test_fraction: float, mode: str = "tail", block: int = 50) -> tuple[list[int], list[int]]:
    """Positions ``0..n-1`` -> (train positions, test positions), both ascending."""
    if n < 2:
        raise ValueError(f"an environment needs at least 2 frames to split, got {n}")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    if mode == "tail":
        n_train = min(n - 1, max(1, math.ceil((1.0 - test_fraction) * n)))
        return list(range(n_train)), list(range(n_train, n))
    if mode == "blocks":
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        period = max(2, round(1.0 / test_fraction))
        test = [p for p in range(n) if (p // block) % period == period - 1]
        if not test:  # route shorter than one period: fall back to the tail block
            return split_positions(n, test_fraction, "tail")
        train = [p for p in range(n) if (p // block) % period != period - 1]
        return train, test
    raise ValueError(f"split mode must be one of {SPLIT_MODES}, got {mode!r}")


def split_positions_with_validation(n: int, test_fraction: float, mode: str = "tail",
                                    block: int = 50) -> tuple[list[int], list[int], list[int]]:
    """Positions ``0..n-1`` -> (train, validation, test), all ascending (module docstring)."""
    if n < 3:
        raise ValueError(f"an environment needs at least 3 frames for train/validation/test, got {n}")
    if mode == "blocks":
        if not 0.0 < test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        period = max(2, round(1.0 / test_fraction))
        if period < 3:
            raise ValueError(f"validation in blocks mode needs test_fraction <= 1/3 (a period of at least "
                             f"3 blocks: train, validation, test), got {test_fraction}")
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        if (n // block) >= period:
            phase = [(p // block) % period for p in range(n)]
            train = [p for p in range(n) if phase[p] < period - 2]
            val = [p for p in range(n) if phase[p] == period - 2]
            test = [p for p in range(n) if phase[p] == period - 1]
            return train, val, test
        mode = "tail"   # route shorter than one period: the tail stretches, as split_positions does
    train, test = split_positions(n, test_fraction, mode, block)
    n_val = min(len(test), len(train) - 1)
    if n_val < 1:
        raise ValueError(f"{n} frames leave no training frame once validation and test are held out")
    return train[:-n_val], train[-n_val:], test


def _route_order(records: list) -> list[int]:
    return sorted(range(len(records)), key=lambda k: (records[k].index if records[k].index is not None else k, k))


def split_env(records: list, test_fraction: float, mode: str = "tail", block: int = 50):
    """One environment's records -> (train records in stream order, test records)."""
    order = _route_order(records)
    train_pos, test_pos = split_positions(len(records), test_fraction, mode, block)
    train_ids = sorted(order[p] for p in train_pos)  # keep the stream (time) order for training
    test_ids = [order[p] for p in test_pos]
    return [records[k] for k in train_ids], [records[k] for k in test_ids]


def split_env_with_validation(records: list, test_fraction: float, mode: str = "tail", block: int = 50):
    """One environment's records -> (train in stream order, validation, test)."""
    order = _route_order(records)
    train_pos, val_pos, test_pos = split_positions_with_validation(len(records), test_fraction, mode, block)
    return ([records[k] for k in sorted(order[p] for p in train_pos)],
            [records[order[p]] for p in val_pos], [records[order[p]] for p in test_pos])

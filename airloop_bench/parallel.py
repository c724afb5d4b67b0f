"""Worker side of ``--jobs N``: cells computed in separate processes.

Each worker receives the prepared splits once (``initializer``), then
computes whole cells; the parent alone writes cell files, so a run
interrupted mid-way keeps every finished cell and none half-written.
"""

from __future__ import annotations

_STATE: dict = {}


def init_worker(splits, label_kind: str, cfg) -> None:
    import torch

    torch.set_num_threads(max(1, cfg.threads))
    _STATE.update(splits=splits, label_kind=label_kind, cfg=cfg)


def worker_cell(method: str, seed: int, memory_size: int) -> dict:
    from .protocol import run_cell

    return run_cell(_STATE["splits"], _STATE["label_kind"], method, seed, _STATE["cfg"], memory_size)

"""Worker side of ``--jobs N``: cells computed in separate processes.

Each worker receives the prepared splits once (``initializer``), then
computes whole cells; the parent alone writes cell files, so a run
interrupted mid-way keeps every finished cell and none half-written.
"""

from __future__ import annotations

import os
import threading
import time

_STATE: dict = {}


def _exit_with_parent(parent: int) -> None:
    # A killed parent (SIGKILL, a closed terminal) cannot stop its pool: a worker left running would
    # burn a core on a cell nobody collects, so each worker leaves when its parent is gone.
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def init_worker(splits, label_kind: str, cfg, parent: int | None = None) -> None:
    import torch

    torch.set_num_threads(max(1, cfg.threads))
    _STATE.update(splits=splits, label_kind=label_kind, cfg=cfg)
    if parent is not None:
        threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True, name="parent-watch").start()


def worker_cell(method: str, seed: int, memory_size: int) -> dict:
    from .protocol import run_cell

    return run_cell(_STATE["splits"], _STATE["label_kind"], method, seed, _STATE["cfg"], memory_size)

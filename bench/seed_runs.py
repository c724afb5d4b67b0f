"""What the benches that replay world seeds over DDS share: their arguments' checks, a ROS domain of
their own, and a throw-away work folder per seed."""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator

__all__ = ["environments", "node_params", "own_ros_domain", "work_folder"]


def node_params(ap, items, value: Callable[[str], object] = str) -> dict:
    """``--node-param KEY:=VALUE`` items as ``{KEY: value(VALUE)}``; ``ap.error`` on a malformed one."""
    out = {}
    for item in items:
        key, sep, text = item.partition(":=")
        if not sep or not key:
            ap.error(f"--node-param wants KEY:=VALUE, got {item!r}")
        out[key] = value(text)
    return out


def environments(ap, seeds, envs: str, frames: int, frames_flag: str) -> list[str]:
    """The comma-separated ``envs`` as a list, after checking the seeds are distinct, some environment
    is named and ``frames`` (the option ``frames_flag``) is at least 1; ``ap.error`` otherwise."""
    if len(set(seeds)) != len(seeds):
        ap.error(f"--seeds must be distinct, got {seeds}")
    out = [e.strip() for e in envs.split(",") if e.strip()]
    if not out:
        ap.error("--envs names no environment")
    if frames < 1:
        ap.error(f"{frames_flag} must be >= 1, got {frames}")
    return out


def own_ros_domain(keep_set: bool = False) -> str:
    """Put this process (and the nodes it starts) in a random ROS domain, away from real robots and
    other runs on the machine (``keep_set``: unless ``ROS_DOMAIN_ID`` is set already); one torch /
    OpenMP thread unless ``OMP_NUM_THREADS`` says otherwise. Returns the domain."""
    domain = str(random.SystemRandom().randint(1, 200))
    if keep_set:
        os.environ.setdefault("ROS_DOMAIN_ID", domain)
    else:
        os.environ["ROS_DOMAIN_ID"] = domain
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return os.environ["ROS_DOMAIN_ID"]


@contextlib.contextmanager
def work_folder(prefix: str, seed: int, keep: bool = False, log: Callable[[str], None] | None = None,
                ) -> Iterator[Path]:
    """A fresh folder ``<tmp>/<prefix>_<seed>_*`` for one seed's bags, states and logs; removed at the
    end unless ``keep`` (then ``log`` names it)."""
    work = Path(tempfile.mkdtemp(prefix=f"{prefix}_{seed}_"))
    try:
        yield work
    finally:
        if keep:
            (log or (lambda s: print(s, flush=True)))(f"[seed {seed}] kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)

"""The learner's settings: :class:`LearnerConfig`, the memory stores, and the checks of their values.

One typed record of what :class:`airloop_core.learner.LifelongLearner` takes besides the model and
the labeler, checked on creation; the node's parameters and the benchmark's config take their
defaults and allowed values from here.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields

import numpy as np

from .losses.triplet import DEFAULT_MARGIN
from .memory import CROSS_ENV_POLICIES
from .methods import METHODS, VARIANTS
from .model.descriptor import check_bn_mode

__all__ = ["STORES", "LearnerConfig", "positive_int", "finite"]

STORES = ("frames", "features")


def positive_int(name: str, v) -> int:
    """``v`` as an int; ValueError naming ``name`` unless it is an integer >= 1 (not a bool)."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive int, got {v!r}")
    return int(v)


def finite(name: str, v, lo: float = 0.0, strict: bool = False) -> float:
    """``v`` as a float; ValueError naming ``name`` unless it is finite and >= ``lo`` (> when ``strict``)."""
    f = float(v)
    if not math.isfinite(f) or f < lo or (strict and f == lo):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} {lo}, got {v!r}")
    return f


@dataclass
class LearnerConfig:
    """The learner's arguments besides the model and the labeler: one typed record, checked on creation.

    The home of their defaults and allowed values: the node's parameters
    (``airloop_ros.settings``) and the benchmark's config (``airloop_bench.config``)
    take theirs from here. ``lambdas`` / ``method_options`` / ``variant`` go to
    ``methods.build_regularizers`` (e.g. ``lambdas={'rmas': 50}``,
    ``method_options={'rmas': {'every': 2}}``, ``variant='reference'``).
    ``negative_pool``: candidate negatives drawn per anchor, of which a step trains on the one most
    like the anchor (1: the uniform negative of the paper; :mod:`airloop_core.memory.mining`).
    ``cross_env`` is the memory's policy for frames of different environments
    when the memory is not reset per environment. ``bn_mode``: 'train' | 'frozen'
    (``airloop_core.learner``'s docstring); None = ``model_cfg['bn_mode']`` when given, else 'train'.
    """

    method: str = "airloop"
    memory_capacity: int = 1000
    lr: float = 2e-3
    momentum: float = 0.0
    triplets_per_step: int = 4
    negative_pool: int = 1
    min_frames: int = 32
    seed: int = 0
    lambdas: dict = field(default_factory=dict)
    reset_memory_per_env: bool = True
    store: str = "frames"
    margin: float = DEFAULT_MARGIN
    method_options: dict = field(default_factory=dict)
    variant: str = "paper"
    cross_env: str = "unknown"
    bn_mode: str | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise KeyError(f"unknown lifelong method {self.method!r}; valid methods: {sorted(METHODS)}")
        if self.store not in STORES:
            raise ValueError(f"store must be one of {STORES}, got {self.store!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.cross_env not in CROSS_ENV_POLICIES:
            raise ValueError(f"cross_env must be one of {CROSS_ENV_POLICIES}, got {self.cross_env!r}")
        if self.bn_mode is not None:
            check_bn_mode(self.bn_mode)
        self.lr = finite("lr", self.lr, strict=True)
        self.momentum = finite("momentum", self.momentum)
        if self.momentum >= 1:
            raise ValueError(f"momentum must be < 1, got {self.momentum!r}")
        self.margin = finite("margin", self.margin, lo=-math.inf)
        self.triplets_per_step = positive_int("triplets_per_step", self.triplets_per_step)
        self.negative_pool = positive_int("negative_pool", self.negative_pool)
        self.min_frames = positive_int("min_frames", self.min_frames)
        self.memory_capacity = positive_int("memory_capacity", self.memory_capacity)
        self.seed = int(self.seed)
        self.reset_memory_per_env = bool(self.reset_memory_per_env)
        self.lambdas = dict(self.lambdas or {})
        self.method_options = copy.deepcopy(dict(self.method_options or {}))

    @classmethod
    def from_dict(cls, d: dict) -> "LearnerConfig":
        """The fields of ``d`` that are config fields (a checkpoint's ``config`` has more keys)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

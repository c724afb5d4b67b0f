"""Benchmark configuration: one flat dataclass, filled from defaults < YAML < command line.

``method_settings`` (YAML only) gives a method its own schedule, e.g.
``{airloop: {lr: 0.01, variant: reference}}`` (the keys of
``METHOD_SETTINGS``; ``lambdas`` there replaces the global ones for that
method): each method of a table runs with the settings tuned for it.

``lambdas`` are given per regularizer term (``rmas=100``: every method with an
``rmas`` term) or per method and term (``airloop.rkd=1``: only that method).

The learner's settings take their defaults and their checks from
:class:`airloop_core.learner.LearnerConfig` (:meth:`BenchConfig.learner_config`
builds one per cell); backbone names come from ``airloop_core.model.BACKBONES``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from fractions import Fraction

from airloop_core.learner import LearnerConfig
from airloop_core.methods import METHODS, method_terms
from airloop_core.model import BACKBONES
from airloop_core.model.descriptor import BN_MODES

from .groundtruth import LabelConfig

# Paper Table I row order, with the paper's names.
METHOD_ORDER = ("finetune", "ewc", "si", "mas", "kd", "rkd", "rmas", "airloop", "ifgir", "joint")
DISPLAY = {
    "finetune": "Finetune", "ewc": "EWC", "si": "SI", "mas": "MAS", "kd": "KD",
    "rkd": "AirLoop w/o RMAS (RKD)", "rmas": "AirLoop w/o RKD (RMAS)", "airloop": "AirLoop",
    "ifgir": "IFGIR*", "joint": "Joint",
}
RELATIONAL_METHODS = ("finetune", "kd", "rkd", "mas", "rmas")
MEMORY_SIZES = (100, 300, 1000, 3000)
RECALL_FORMS = ("per_query", "global")
EVALUATE_SPLITS = ("test", "val")
# what ``method_settings`` may set per method (the tuned schedule; the model and data stay shared)
METHOD_SETTINGS = ("lr", "momentum", "margin", "variant", "bn_mode", "steps_per_frame", "epochs", "lambdas")
_LEARNER = LearnerConfig()   # the learner's defaults


@dataclass
class BenchConfig:
    # ---- input
    bag: str | None = None
    dataset: str | None = None
    synth: int | None = None
    labels: str = "auto"                 # bags: 'auto' | 'pose' | 'offset'
    route_step: int = 1                  # subsample data-set frames along the route
    max_frames_per_env: int | None = None
    # ---- split
    test_fraction: float = 0.3
    split_mode: str = "tail"
    split_block: int = 50
    validation: bool = False             # hold out a validation part too (splits.py); training excludes it
    evaluate: str = "test"               # which held-out part R is measured on: 'test' | 'val'
    # ---- labels
    label_cfg: LabelConfig = field(default_factory=LabelConfig)
    # ---- model
    backbone: str = "efficientnet_lite0"
    dim: int = 256
    input_size: tuple[int, int] = (64, 128)
    freeze_stages: int = 6
    store: str = "features"
    imagenet_norm: bool = True
    bn_mode: str = "train"               # 'frozen': BatchNorm in eval mode during steps (learner docs)
    # ---- learner / schedule
    memory_size: int = _LEARNER.memory_capacity
    frames_per_step: int = 8
    steps_per_frame: float | None = None
    epochs: int = 1                      # training passes per environment (protocol.py)
    triplets_per_step: int = _LEARNER.triplets_per_step
    min_frames: int = _LEARNER.min_frames
    lr: float = _LEARNER.lr
    momentum: float = _LEARNER.momentum
    margin: float = _LEARNER.margin      # triplet margin (cosine)
    variant: str = _LEARNER.variant
    cross_env: str = _LEARNER.cross_env
    lambdas: dict = field(default_factory=dict)          # {term: v} or {"method.term": v}
    method_options: dict = field(default_factory=dict)   # {term: {kw: v}}
    # per-method schedule, e.g. {"airloop": {"lr": 0.01}}: each method run with its own tuned settings
    method_settings: dict = field(default_factory=dict)
    # ---- evaluation
    empty_rows: str = "zero"
    cross_eval: bool = True              # offset data with >1 env: also cross-environment R
    headline: str = "per_query"
    # ---- run
    methods: tuple[str, ...] = ("finetune", "ewc", "si", "rkd", "rmas", "airloop", "ifgir", "joint")
    seeds: tuple[int, ...] = (0, 1, 2)
    memory_sizes: tuple[int, ...] = MEMORY_SIZES
    threads: int = 1
    jobs: int = 1                        # cells computed in parallel processes
    quick: bool = False

    def validate(self) -> None:
        given = [k for k in ("bag", "dataset", "synth") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one input of --bag, --dataset, --synth (got {given or 'none'})")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise KeyError(f"unknown method(s) {bad}; valid methods: {sorted(METHODS)}")
        if self.headline not in RECALL_FORMS:
            raise ValueError(f"headline must be one of {RECALL_FORMS}, got {self.headline!r}")
        if self.empty_rows not in ("zero", "skip"):
            raise ValueError(f"empty_rows must be 'zero' or 'skip', got {self.empty_rows!r}")
        if self.backbone not in BACKBONES:
            raise KeyError(f"unknown backbone {self.backbone!r}; known backbones: {sorted(BACKBONES)}")
        if self.frames_per_step < 1:
            raise ValueError(f"frames_per_step must be >= 1, got {self.frames_per_step}")
        self.validate_schedule()
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ValueError(f"jobs must be an integer >= 1, got {self.jobs!r}")
        if self.evaluate not in EVALUATE_SPLITS:
            raise ValueError(f"evaluate must be one of {EVALUATE_SPLITS}, got {self.evaluate!r}")
        if self.evaluate == "val" and not self.validation:
            raise ValueError("evaluate 'val' needs a validation split: set validation (--validation)")
        for key in self.lambdas:
            self._lambda_target(key)
        if not self.seeds:
            raise ValueError("no seeds given")
        for method in self.methods:   # lr, momentum, store, variant, ...: the learner's own checks
            for memory_size in {self.memory_size, *self.memory_sizes}:
                self.for_method(method).learner_config(method, memory_size, self.seeds[0])

    def validate_schedule(self) -> None:
        """Checks of the settings a method may override (``METHOD_SETTINGS``)."""
        if self.bn_mode not in BN_MODES:
            raise ValueError(f"bn_mode must be one of {BN_MODES}, got {self.bn_mode!r}")
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ValueError(f"epochs must be an integer >= 1, got {self.epochs!r}")
        if self.steps_per_frame is not None and not self.steps_per_frame > 0:
            raise ValueError(f"steps_per_frame must be > 0, got {self.steps_per_frame}")
        if not isinstance(self.method_settings, dict):
            raise ValueError(f"method_settings must map method -> {{setting: value}}, got {self.method_settings!r}")
        for method, own in self.method_settings.items():
            if method not in METHODS:
                raise KeyError(f"method_settings: unknown method {method!r}; valid methods: {sorted(METHODS)}")
            bad = sorted(set(own) - set(METHOD_SETTINGS)) if isinstance(own, dict) else own
            if bad:
                raise ValueError(f"method_settings.{method}: {bad} cannot be set per method; "
                                 f"these can: {list(METHOD_SETTINGS)}")
            if own:
                self.for_method(method).validate_schedule()

    def for_method(self, method: str) -> "BenchConfig":
        """This config with ``method_settings[method]`` applied (the config one cell runs with)."""
        from dataclasses import replace

        own = self.method_settings.get(method, {})
        return replace(self, **own, method_settings={}) if own else self

    def learner_config(self, method: str, memory_size: int, seed: int) -> LearnerConfig:
        """The learner's arguments for one cell (BatchNorm mode travels in ``model_cfg()``)."""
        return LearnerConfig(method=method, memory_capacity=memory_size, lr=self.lr, momentum=self.momentum,
                             margin=self.margin,
                             triplets_per_step=self.triplets_per_step, min_frames=self.min_frames, seed=seed,
                             lambdas=self.method_lambdas(method), store=self.store,
                             method_options=self.method_opts(method), variant=self.variant,
                             cross_env=self.cross_env)

    @staticmethod
    def _lambda_target(key: str) -> tuple[str | None, str]:
        method, _, term = key.rpartition(".")
        terms = {t for m in METHODS for t in method_terms(m)}
        if method and method not in METHODS:
            raise KeyError(f"lambda {key!r}: unknown method {method!r}; valid methods: {sorted(METHODS)}")
        if term not in terms or (method and term not in method_terms(method)):
            valid = method_terms(method) if method else sorted(terms)
            raise KeyError(f"lambda {key!r}: {term!r} is not a term of {method or 'any method'}; valid: {valid}")
        return (method or None), term

    def rate(self) -> Fraction:
        """Training steps per pushed frame (exact, so '8 frames then a step' never drifts)."""
        if self.steps_per_frame is not None:
            return Fraction(self.steps_per_frame).limit_denominator(1000)
        return Fraction(1, self.frames_per_step)

    def method_lambdas(self, method: str) -> dict:
        """Lambdas of ``method``'s terms: term-wide values, then method-specific ones."""
        terms = method_terms(method)
        out = {}
        for key, v in self.lambdas.items():
            m, t = self._lambda_target(key)
            if m is None and t in terms:
                out[t] = float(v)
        for key, v in self.lambdas.items():
            m, t = self._lambda_target(key)
            if m == method:
                out[t] = float(v)
        return out

    def method_opts(self, method: str) -> dict:
        terms = method_terms(method)
        return {t: dict(o) for t, o in self.method_options.items() if t in terms}

    def model_cfg(self) -> dict:
        return {"backbone": self.backbone, "dim": self.dim, "input_size": tuple(self.input_size),
                "imagenet_norm": self.imagenet_norm, "freeze_stages": self.freeze_stages,
                "bn_mode": self.bn_mode}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        d["methods"], d["seeds"], d["memory_sizes"] = list(self.methods), list(self.seeds), list(self.memory_sizes)
        d["rate_steps_per_frame"] = str(self.rate())
        return d

    def fingerprint(self, method: str, memory_size: int) -> str:
        """Hash of everything that changes one cell's result (not the method list, seeds, threads)."""
        cell = self.for_method(method)
        d = cell.to_dict()
        d.pop("method_settings")
        for k in ("methods", "seeds", "memory_sizes", "threads", "jobs", "lambdas", "method_options",
                  "headline", "memory_size"):
            d.pop(k)
        # options at their defaults leave the hash alone: cell files made before they existed stay valid
        for k, default in (("bn_mode", "train"), ("epochs", 1), ("validation", False), ("evaluate", "test"),
                           ("margin", _LEARNER.margin)):
            if d[k] == default:
                d.pop(k)
        d["cell_method"] = method
        d["cell_lambdas"] = cell.method_lambdas(method)
        d["cell_options"] = cell.method_opts(method)
        d["cell_memory_size"] = int(memory_size)
        blob = json.dumps(d, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


CONFIG_FIELDS = {f.name for f in fields(BenchConfig)}
LABEL_FIELDS = {f.name for f in fields(LabelConfig)}


def quick_overrides() -> dict:
    """``--quick``: tiny random backbone, few frames, one pass; a smoke run of any preset."""
    return {"backbone": "tiny", "dim": 32, "input_size": (32, 48), "freeze_stages": 0, "store": "frames",
            "imagenet_norm": False, "max_frames_per_env": 60, "memory_size": 100, "min_frames": 16, "epochs": 1}


def parse_lambda(text: str) -> tuple[str, float]:
    """``'rmas=100'`` or ``'airloop.rkd=1.5'`` -> (key, value)."""
    key, sep, val = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--lambda wants TERM=VALUE or METHOD.TERM=VALUE, got {text!r}")
    try:
        v = float(val)
    except ValueError:
        raise ValueError(f"--lambda {text!r}: {val!r} is not a number") from None
    return key.strip(), v

"""The learner's checkpoints: its whole state as one dict, written to and rebuilt from files.

:class:`LearnerCheckpoint` is a mixin of :class:`airloop_core.learner.LifelongLearner` (its state
is set up there): ``state_dict`` / ``save`` write the model, optimiser, every term, the sampler,
the torch RNG and (optionally) the memory; ``load_state_dict`` restores them into a learner of the
same kind; ``load`` / ``from_state`` rebuild a learner from its saved config (and labeler).
"""

from __future__ import annotations

from typing import Self

import torch

from .checkpoint import load_checkpoint, save_checkpoint
from .learner_config import LearnerConfig
from .memory.labelers import CovisibilityLabeler, FrameOffsetLabeler, PoseLabeler
from .model.descriptor import check_bn_mode

__all__ = ["CKPT_FORMAT", "LearnerCheckpoint", "labeler_from_config"]

CKPT_FORMAT = 1
_LABELERS = {c.__name__: c for c in (PoseLabeler, FrameOffsetLabeler, CovisibilityLabeler)}


def labeler_from_config(cfg: dict):
    """Rebuild a built-in labeler from its ``config()`` dict (KeyError for other types)."""
    kind = cfg.get("type")
    if kind not in _LABELERS:
        raise KeyError(f"cannot rebuild labeler of type {kind!r} from a checkpoint "
                       f"(built-in: {sorted(_LABELERS)}); pass labeler= to load()")
    return _LABELERS[kind](**{k: v for k, v in cfg.items() if k != "type"})


def _check_model_cfg(model_cfg: dict, expect_model_cfg: dict, source: str) -> None:
    """ValueError naming the keys where a checkpoint's model config differs from the expected one."""
    want = {k: (tuple(v) if isinstance(v, list) else v) for k, v in expect_model_cfg.items()
            if k not in ("weights", "device", "bn_mode")}
    got = {k: (tuple(v) if isinstance(v, list) else v) for k, v in model_cfg.items()}
    diffs = [f"{k}: checkpoint {got.get(k)!r} != expected {want[k]!r}"
             for k in sorted(want) if got.get(k) != want[k]]
    if diffs:
        raise ValueError(f"{source}: model config mismatch: " + "; ".join(diffs))


class LearnerCheckpoint:
    """Mixin of :class:`airloop_core.learner.LifelongLearner` (its state is set up there)."""

    def state_dict(self, include_memory: bool = False) -> dict:
        with self._mem_lock, self._model_lock:
            return {
                "format": CKPT_FORMAT,
                "config": self.config,
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "regularizers": {r.name: r.state_dict() for r in self.regularizers},
                "version": self.version,
                "env": {"name": self.env_name, "active": self.env_active,
                        "environments": list(self.environments)},
                "sampler": self.sampler.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "memory": self.memory.state_dict() if include_memory else None,
            }

    def save(self, path, include_memory: bool = False) -> None:
        """Write the whole state to one file atomically (memory only if ``include_memory``)."""
        save_checkpoint(path, self.state_dict(include_memory))

    def _check_compatible(self, cfg: dict, source: str) -> None:
        try:
            self.model.check_config(cfg["model"])
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
        for key in ("method", "store", "variant"):
            if cfg.get(key) != getattr(self, key):
                raise ValueError(f"{source}: {key} {cfg.get(key)!r} != this learner's {getattr(self, key)!r}")
        terms = [r.name for r in self.regularizers]
        if cfg.get("method_options", {}) != self.method_options:
            raise ValueError(f"{source}: method_options {cfg.get('method_options')!r} != "
                             f"this learner's {self.method_options!r} (terms {terms})")

    def load_state_dict(self, state: dict, source: str = "state") -> None:
        """Restore ``state_dict()`` output; ValueError naming the mismatch for another
        backbone/model config, method, store or method options.

        Optimiser hyper-parameters, lambdas and ``bn_mode`` (absent: 'train') come
        from the state. The memory is
        restored when the state has one; otherwise the memory is left as is.
        """
        if not isinstance(state, dict) or state.get("format") != CKPT_FORMAT:
            got = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"{source}: unsupported checkpoint format {got!r} (expected {CKPT_FORMAT})")
        need = {"config", "model", "optimizer", "regularizers", "version", "env", "sampler", "torch_rng", "memory"}
        missing = sorted(need - set(state))
        if missing:
            raise ValueError(f"{source}: checkpoint lacks {missing}")
        self._check_compatible(state["config"], source)
        regs = state["regularizers"]
        names = [r.name for r in self.regularizers]
        if sorted(regs) != sorted(names):
            raise ValueError(f"{source}: regularizers {sorted(regs)} != this learner's {sorted(names)}")
        bn_mode = check_bn_mode(state["config"].get("bn_mode", "train"))
        with self._mem_lock, self._model_lock:
            self.model.load_state_dict(state["model"], strict=True)
            self.bn_mode = bn_mode
            self.model.set_bn_mode(bn_mode)
            self.optimizer.load_state_dict(state["optimizer"])
            for r in self.regularizers:
                r.load_state_dict(regs[r.name])
            self.version = int(state["version"])
            env = state["env"]
            self.env_name, self.env_active = env["name"], bool(env["active"])
            self.environments = list(env["environments"])
            self.sampler.load_state_dict(state["sampler"])
            torch.set_rng_state(state["torch_rng"])
            if state["memory"] is not None:
                self.memory.load_state_dict(state["memory"])

    @classmethod
    def load(cls, path, labeler=None, expect_model_cfg: dict | None = None,
             device: str | None = None) -> Self:
        """Rebuild a learner from a checkpoint file.

        ``labeler``: used instead of rebuilding the saved built-in labeler.
        ``expect_model_cfg``: refuse (ValueError naming the keys) a checkpoint whose
        model config differs, e.g. another backbone than the node was configured with.
        ``device``: where to put the model (default CPU).
        Truncated/corrupt files raise ValueError naming the file.
        """
        return cls.from_state(load_checkpoint(path), f"checkpoint {path}", labeler, expect_model_cfg, device)

    @classmethod
    def from_state(cls, state: dict, source: str = "state", labeler=None, expect_model_cfg: dict | None = None,
                   device: str | None = None) -> Self:
        """Rebuild a learner from ``state_dict()`` output already read (see :meth:`load`);
        ``source`` names it in errors (a container holding a learner state among others)."""
        if not isinstance(state, dict):
            raise ValueError(f"{source} holds a {type(state).__name__}, not a learner state")
        if not isinstance(state.get("config"), dict) or "model" not in state["config"]:
            raise ValueError(f"{source} has no learner config")
        cfg = state["config"]
        if expect_model_cfg is not None:
            _check_model_cfg(cfg["model"], expect_model_cfg, source)
        if labeler is None:
            if cfg.get("labeler") is None:
                raise ValueError(f"{source} has no labeler config; pass labeler=")
            labeler = labeler_from_config(cfg["labeler"])
        model_cfg = dict(cfg["model"], weights=False)   # weights come from the checkpoint
        if device is not None:
            model_cfg["device"] = device
        learner = cls(model_cfg, LearnerConfig.from_dict(dict(cfg, bn_mode=cfg.get("bn_mode", "train"))),
                      labeler=labeler)
        learner.load_state_dict(state, source=source)
        return learner

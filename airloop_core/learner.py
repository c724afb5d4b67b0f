"""The lifelong learner: memory + triplet sampling + descriptor network + method terms.

One training step (paper Sec. IV, reference code's schedule)::

    slots  = sampler.sample(memory, n)                   # n triplets -> 3n items
                                                         # (negative_pool > 1: the hardest of a pool, .memory.mining)
    d      = model(items)                                # [anchors, positives, negatives]
    L      = L_triplet(d) + sum_r lambda_r L_r(d)        # methods.METHODS[method]
    L.backward(); hooks; SGD step; hooks

Environments: ``begin_environment(name)`` starts one (clears the memory when
``reset_memory_per_env``, the reference's fresh buffer per environment);
``end_environment()`` consolidates every term (importances averaged into
Omega, anchors theta* = current parameters, frozen teacher copies).
Pushing or stepping without an active environment starts one implicitly
(named after ``meta.env``, or ``'default'``).

Optimiser: SGD, lr 2e-3. ``momentum`` defaults to 0.0, the reference code's
value: the published numbers and the default lambdas come from that code,
and a momentum of 0.9 multiplies the effective step size by ~10 against
penalties tuned without it. The paper's text says 0.9; pass it to follow the
paper.

BatchNorm (``bn_mode``, see ``airloop_core.model.descriptor``): ``'train'``
(default) lets every BatchNorm of the trained stages normalise with the step's
batch and update its running statistics; ``'frozen'`` keeps every BatchNorm in
eval mode during steps (running statistics fixed, affine parameters still
trained). Why 'frozen' exists: a step sees 12 images of one environment, so
batch statistics are noisy and the running statistics (used at inference)
drift towards the current environment with every step; buffers are not
parameters, so no lifelong regulariser protects them. Saved in the learner's
config (old checkpoints without it load as 'train').

Storage (``store``):

- ``'frames'``: uint8 frames resized to the model's input size (cv2
  INTER_AREA, exactly what ``frames_to_tensor`` does, so the stored frame
  gives the same tensor as the original one).
- ``'features'``: the frozen trunk's output (float16), computed once at push
  time; a step then runs only ``model.head``. Needs ``freeze_stages > 0``.
  Frozen stages never change (parameters frozen, batch-norm kept in eval mode),
  so the cache stays valid; the only difference to ``'frames'`` is the float16
  rounding of the trunk output. On a CPU this removes the frozen stages from
  every step's forward pass (the expensive early, high-resolution layers).

Threads: a ROS node may push from its callbacks, run ``step()`` in a
background thread and embed queries elsewhere. ``push``/sampling hold the
memory lock; ``step`` holds the model lock from forward to update;
``snapshot_model()`` waits for a step in flight, then returns a deep-copied
eval-mode model and the ``version`` it corresponds to; ``embed(frames,
model=snapshot)`` then runs without touching the training model.
``embed(frames)`` on the training model waits for the model lock.

This module holds the learner itself (storage, training step, environments,
inference); its settings are :class:`~airloop_core.learner_config.LearnerConfig`
and its checkpoints :mod:`airloop_core.learner_checkpoint`.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import threading
import time
from dataclasses import asdict, fields

import numpy as np
import torch

from .learner_checkpoint import LearnerCheckpoint
from .learner_config import STORES, LearnerConfig, positive_int
from .losses import StepBatch, triplet_loss
from .losses.base import capture_raw
from .losses.distill import Distillation
from .memory import SimilarityMemory, TripletSampler
from .memory.frame_meta import FrameMeta
from .memory.mining import StepPool
from .methods import build_regularizers
from .model import build_model, frames_to_tensor
from .model.embed import embed_frames, trunk_features
from .model.descriptor import check_bn_mode

# LearnerConfig and STORES live in .learner_config; the node (airloop_ros.settings) imports them from here.
__all__ = ["LifelongLearner", "LearnerConfig", "STORES"]


class LifelongLearner(LearnerCheckpoint):
    """See the module docstring. ``model_cfg``: keywords of ``airloop_core.model.build_model``.

    The other arguments are a :class:`LearnerConfig`, given as ``config`` or as its
    fields by keyword (``method='rmas', lr=1e-3``; not both).
    """

    def __init__(self, model_cfg: dict, config: LearnerConfig | None = None, *, labeler=None,
                 **config_fields) -> None:
        if not isinstance(model_cfg, dict):
            raise TypeError(f"model_cfg must be a dict of build_model keywords, got {type(model_cfg).__name__}")
        if config is not None and config_fields:
            raise TypeError(f"give config or its fields, not both (got {sorted(config_fields)})")
        if config is not None and not isinstance(config, LearnerConfig):
            raise TypeError(f"config must be a LearnerConfig, got {type(config).__name__}")
        cfg = LearnerConfig(**config_fields) if config is None else copy.deepcopy(config)
        if labeler is None:
            raise TypeError("LifelongLearner needs a labeler (PoseLabeler, FrameOffsetLabeler, ...)")
        for f in fields(LearnerConfig):   # lr, method, store, ...: attributes of the learner
            if f.name != "bn_mode":       # resolved against model_cfg below
                setattr(self, f.name, getattr(cfg, f.name))
        self.regularizers = build_regularizers(self.method, self.lambdas, self.method_options, self.variant)
        bn_mode = cfg.bn_mode

        build_cfg = dict(model_cfg)
        cfg_bn = build_cfg.pop("bn_mode", None)
        if bn_mode is not None and cfg_bn is not None and bn_mode != cfg_bn:
            raise ValueError(f"bn_mode {bn_mode!r} != model_cfg['bn_mode'] {cfg_bn!r}")
        self.bn_mode = check_bn_mode(bn_mode if bn_mode is not None else (cfg_bn or "train"))
        with torch.random.fork_rng(devices=[]):
            # Deterministic initialisation of the random parts without touching the caller's RNG.
            torch.manual_seed(self.seed)
            self.model = build_model(**build_cfg, bn_mode=self.bn_mode)
        self.model_cfg = dict(self.model.config)
        if self.store == "features" and self.model.freeze_stages == 0:
            raise ValueError("store='features' needs freeze_stages > 0 (nothing to cache otherwise)")
        self.device = self.model.device
        # One list for the learner's life: the optimiser's parameters, handed to the terms every step.
        self._trainable = self.model.trainable_named_parameters()
        self.optimizer = torch.optim.SGD([p for _, p in self._trainable], lr=self.lr, momentum=self.momentum)

        if self.store == "frames":
            item_shape, item_dtype = (*self.model.input_size, 3), np.uint8
        else:
            item_shape, item_dtype = self.model.trunk_output_shape(), np.float16
        self.labeler = labeler
        self.memory = SimilarityMemory(self.memory_capacity, item_shape, item_dtype, labeler, self.cross_env)
        self.sampler = TripletSampler(self.seed, self.triplets_per_step, self.negative_pool)
        for r in self.regularizers:
            if isinstance(r, Distillation):
                r.memo_items = self.memory_capacity   # teacher outputs of up to one memory's items

        self.version = 0              # training steps done
        self.env_name: str | None = None
        self.env_active = False
        self.environments: list[str] = []   # names of the environments begun, in order
        self.last_timings: dict[str, float] = {}
        self.last_triplets: np.ndarray | None = None   # (3, n) slots of the last step: anchors, positives, negatives
        self._mem_lock = threading.RLock()
        self._model_lock = threading.RLock()
        # MAS and raw-space KD need the descriptors before L2 normalisation.
        self._needs_raw = any(r.needs_raw for r in self.regularizers)

    # ------------------------------------------------------------------ helpers
    @property
    def learner_config(self) -> LearnerConfig:
        """This learner's arguments as they are now (a load may have changed lr, lambdas, bn_mode)."""
        return LearnerConfig(**{f.name: getattr(self, f.name) for f in fields(LearnerConfig)})

    @property
    def config(self) -> dict:
        """Everything needed to rebuild this learner (saved in checkpoints)."""
        return {
            "model": dict(self.model_cfg), **asdict(self.learner_config),
            "labeler": self.labeler.config() if callable(getattr(self.labeler, "config", None)) else None,
        }

    def _items(self, frames: np.ndarray) -> np.ndarray:
        """What the memory stores for a batch of uint8 frames (B, H, W, 3)."""
        if self.store == "frames":
            # Exact inverse of /255 for uint8 values: the stored frame gives the same tensor again.
            t = frames_to_tensor(frames, self.model.input_size)
            return t.mul(255.0).round_().to(torch.uint8).permute(0, 2, 3, 1).numpy()
        return trunk_features(self.model, frames)

    def _items_to_input(self, items: np.ndarray) -> torch.Tensor:
        if self.store == "frames":
            return frames_to_tensor(items, self.model.input_size).to(self.device)
        return torch.from_numpy(items).to(device=self.device, dtype=torch.float32)

    def _item_keys(self, items: np.ndarray) -> tuple | None:
        """Content digests of the step's items, for the terms that memoise a frozen teacher's output
        per item; None unless an item always gives the same input (store='features': no resize,
        nothing random) and a term would use them."""
        if self.store != "features" or not any(r.wants_keys(self.model) for r in self.regularizers):
            return None
        return tuple(hashlib.blake2b(np.ascontiguousarray(it), digest_size=16).digest() for it in items)

    # ------------------------------------------------------------------ data
    def push(self, frame_uint8: np.ndarray, meta: FrameMeta) -> int:
        """Store one frame (uint8 (H, W, 3) RGB, or gray (H, W)) with its ground truth;
        returns the memory slot."""
        frame = np.asarray(frame_uint8)
        if frame.ndim == 4:
            raise ValueError(f"push takes one frame (H, W, 3), got a batch of shape {frame.shape}; "
                             "use push_many")
        return self._store(frame, [meta])[0]

    def push_many(self, frames: np.ndarray, metas: list[FrameMeta]) -> list[int]:
        """Store a batch of frames (B, H, W, 3) with one FrameMeta each; returns the slots.

        Same as B calls of ``push``, but the items (resizing, or the trunk's
        forward pass with store='features') are computed in one batch.
        """
        metas = list(metas)
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[0] != len(metas):
            raise ValueError(f"push_many needs frames (B, H, W, C) with B = len(metas) = {len(metas)}, "
                             f"got shape {frames.shape}")
        return self._store(frames, metas) if metas else []

    def push_features(self, features: np.ndarray, meta: FrameMeta) -> int:
        """Store one frame's trunk features (C, h, w), computed by the caller with this model's trunk
        (:func:`~airloop_core.model.embed.trunk_features`), with its ground truth; returns the slot.

        For a caller that ran the trunk already (the node's worker, to describe the keyframe): the
        same item ``push`` would store for that frame, without a second forward pass. Only with
        store='features' (ValueError otherwise, or for features of another shape).
        """
        if self.store != "features":
            raise ValueError(f"push_features needs store='features', this learner stores {self.store!r}")
        f = np.asarray(features)
        want = tuple(self.model.trunk_output_shape())
        if f.shape != want or not np.issubdtype(f.dtype, np.floating):
            raise ValueError(f"trunk features must be a float array of shape {want}, got {f.dtype} {f.shape}")
        return self._store(None, [meta], f[None].astype(np.float16))[0]

    def _store(self, frames: np.ndarray | None, metas: list[FrameMeta], items: np.ndarray | None = None) -> list[int]:
        for m in metas:
            if not isinstance(m, FrameMeta):
                raise TypeError(f"meta must be a FrameMeta, got {type(m).__name__}")
        if items is None:
            items = self._items(frames)
        if items.shape[0] != len(metas):
            raise ValueError(f"{items.shape[0]} frames for {len(metas)} metas")
        if not self.env_active:
            self.begin_environment(metas[0].env or "default")
        with self._mem_lock:
            return [self.memory.push(item, m) for item, m in zip(items, metas)]

    # ------------------------------------------------------------------ training
    def step(self) -> dict[str, float] | None:
        """One training step; None (nothing changes) when there is no environment, fewer
        than ``min_frames`` stored frames, or no anchor with a positive and a negative.

        Returns the step's loss terms as floats: ``triplet``, each term's weighted
        penalty by name (e.g. ``rmas``, ``rkd``), and ``total``.
        ``last_timings`` gets the seconds spent in: sample (memory sampling and
        input tensors), forward (model + triplet loss), penalty (method terms,
        teachers' forward or memo included), backward (with the terms that add
        their gradient themselves: the quadratic penalties' value and gradient),
        importance (hooks before the update, e.g. RMAS's extra backward), update
        (SGD + hooks after it), step.
        """
        t0 = time.perf_counter()
        if not self.env_active:
            return None
        with self._mem_lock:
            if len(self.memory) < self.min_frames:
                return None
            drawn = self.sampler.draw(self.memory, self.triplets_per_step)
            if drawn is None:
                return None
            pool = StepPool(self.memory, drawn)
        n = self.triplets_per_step
        with self._model_lock:
            if not self.model.training:
                # train() walks every module (longer than the head's forward with f8); the model's
                # modes change only through train()/eval()/set_bn_mode, which set the flag read here.
                self.model.train()
            slots = pool.triplet_slots(self._pool_descriptors)
            self.last_triplets = slots.reshape(3, n)
            items = pool.items_of(slots)
            x = self._items_to_input(items)
            t1 = time.perf_counter()
            # The frozen trunk runs once (no graph); teachers then only run the head on its output.
            feats = x if self.store == "features" else self.model.trunk(x)
            with contextlib.ExitStack() as stack:
                cap = stack.enter_context(capture_raw(self.model)) if self._needs_raw else {}
                d = self.model.head(feats)
            trip_loss = triplet_loss(d[:n], d[n:2 * n], d[2 * n:], self.margin)
            t2 = time.perf_counter()
            batch = StepBatch(inputs=feats, descriptors=d, n_triplets=n, is_features=True,
                              triplet=trip_loss, raw=cap.get("raw"), keys=self._item_keys(items),
                              params=self._trainable)
            terms = {r.name: r.step_penalty(self.model, batch) for r in self.regularizers}
            total = trip_loss
            for v in terms.values():
                total = total + v
            t3 = time.perf_counter()
            self.optimizer.zero_grad(set_to_none=True)
            # The graph is kept only for the hooks that differentiate it again this step (not every
            # step with every=k); the last of them may free it.
            graph = [r.graph_needed() for r in self.regularizers]
            total.backward(retain_graph=any(graph))
            for r in self.regularizers:
                r.add_grad(self.model, batch)
            t4 = time.perf_counter()
            for i, r in enumerate(self.regularizers):
                batch.keep_graph = any(graph[i + 1:])
                r.before_step(self.model, batch)
            t5 = time.perf_counter()
            self.optimizer.step()
            for r in self.regularizers:
                r.after_step(self.model, batch)
            self.version += 1
            del batch, cap
            if pool.mined:
                pool.learned(slots, d.detach())
            t6 = time.perf_counter()
        if pool.mined:
            with self._mem_lock:
                pool.keep(self.memory)
        out = {"triplet": float(trip_loss.detach())}
        out.update({k: float(v.detach()) for k, v in terms.items()})
        # Summed again now: a term may complete its value in add_grad (after the backward of total).
        total = trip_loss.detach()
        for v in terms.values():
            total = total + v.detach()
        out["total"] = float(total)
        self.last_timings = {"sample": t1 - t0, "forward": t2 - t1, "penalty": t3 - t2,
                             "backward": t4 - t3, "importance": t5 - t4, "update": t6 - t5,
                             "step": t6 - t0}
        return out

    def set_negative_pool(self, k: int) -> None:
        """Draw ``k`` candidate negatives per anchor from the next step on (1: uniform negatives)."""
        k = positive_int("negative_pool", k)
        with self._mem_lock:
            self.negative_pool = self.sampler.negative_pool = k

    def _pool_descriptors(self, items: np.ndarray) -> np.ndarray:
        """Descriptors of memory items for mining (no graph, running BatchNorm statistics untouched)."""
        x = self._items_to_input(items)
        with torch.no_grad():
            restore = self.bn_mode == "train"   # batch statistics would move the running ones
            if restore:
                self.model.eval()
            try:
                feats = x if self.store == "features" else self.model.trunk(x)
                return self.model.head(feats).float().cpu().numpy()
            finally:
                if restore:
                    self.model.train()

    # ------------------------------------------------------------------ environments
    def begin_environment(self, name: str) -> None:
        """Start environment ``name`` (ending the active one first, if any)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"environment name must be a non-empty str, got {name!r}")
        with self._mem_lock, self._model_lock:
            if self.env_active:
                self.end_environment()
            if self.reset_memory_per_env:
                self.memory.clear()
            for r in self.regularizers:
                r.begin_environment(self.model)
            self.env_name, self.env_active = name, True
            self.environments.append(name)

    def end_environment(self) -> None:
        """Consolidate every term (importances, anchors, teachers) at the end of the environment."""
        with self._mem_lock, self._model_lock:
            if not self.env_active:
                raise ValueError("end_environment() without an active environment "
                                 f"(last one: {self.env_name!r})")
            for r in self.regularizers:
                r.consolidate(self.model)
            self.env_active = False

    # ------------------------------------------------------------------ inference
    def snapshot_model(self) -> tuple[torch.nn.Module, int]:
        """(deep copy of the model in eval mode without gradients, version it was taken at)."""
        with self._model_lock:
            m = copy.deepcopy(self.model)
            version = self.version
        m.eval()
        m.requires_grad_(False)
        return m, version

    def embed(self, frames: np.ndarray, model: torch.nn.Module | None = None,
              batch_size: int = 64) -> np.ndarray:
        """Descriptors (B, D) float32 of uint8 frames (H, W, 3) or (B, H, W, 3), in eval mode.

        ``model``: a ``snapshot_model()`` copy to use instead of the training model.
        """
        batch_size = positive_int("batch_size", batch_size)
        if model is not None:
            return embed_frames(model, frames, batch_size)
        with self._model_lock:
            was_training = self.model.training
            try:
                self.model.eval()
                return embed_frames(self.model, frames, batch_size)
            finally:
                self.model.train(was_training)

    def __repr__(self) -> str:
        return (f"LifelongLearner(method={self.method!r}, backbone={self.model_cfg['backbone']!r}, "
                f"store={self.store!r}, env={self.env_name!r}, version={self.version}, "
                f"memory={len(self.memory)}/{self.memory_capacity})")

"""Shared interface of the lifelong-learning regularizers.

A training step of :class:`airloop_core.learner.LifelongLearner` runs, in order::

    descriptors = model(inputs)                       # 3n images, graph kept
    total = triplet + sum(r.step_penalty(model, batch))   # weighted penalties
    total.backward(retain_graph=any(r.graph_needed()))
    r.add_grad(model, batch)      # gradients a term computed analytically (not through the graph)
    r.before_step(model, batch)   # p.grad holds d total / d theta; theta not updated yet
    optimizer.step()
    r.after_step(model, batch)    # theta updated (path integrals)

and at environment boundaries ``r.consolidate(model)`` (end of an environment:
importances, anchors, teachers) then ``r.begin_environment(model)`` (start of
the next one). ``before_step`` and ``begin_environment`` extend the interface
in CONTRACTS.md; both default to doing nothing.

``step_penalty`` / ``add_grad`` / ``graph_needed`` are the step's cheaper form of
``penalty`` / ``needs_graph`` and give the same loss and the same ``p.grad``: by
default ``step_penalty`` is ``penalty``, ``add_grad`` does nothing and
``graph_needed`` is ``needs_graph``; the quadratic penalties return a tensor
without graph that ``add_grad`` fills with their value while it adds their
analytic gradient (the learner reads the values after the step), and the
sampled importances ask for the graph only on the steps that measure.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import nn


@dataclass
class StepBatch:
    """What one training step saw.

    ``descriptors`` (3n, D) are laid out ``[anchors..., positives..., negatives...]``
    and still carry the autograd graph of the step. ``inputs`` are the images
    (3n, 3, H, W) in [0, 1], or, when ``is_features`` is true, the cached
    outputs of the frozen trunk (``model.head`` maps them to descriptors).
    ``triplet`` is the step's (unweighted) triplet loss, graph attached.
    ``raw`` optionally holds the descriptors before L2 normalisation (MAS needs
    them: the norm of a normalised descriptor is constant).

    Set by the learner, optional for other callers: ``keys`` (one hashable per
    input row, equal only for equal inputs: a digest of the stored item; None when
    the inputs are not fixed per item) lets a term memoise per-item outputs of a
    frozen model; ``params`` is the trainable ``(name, parameter)`` list (the
    optimiser's, fixed for the learner's life; None: ``trainable_parameters(model)``);
    ``keep_graph`` false tells ``before_step`` that no later hook of this step
    differentiates the graph again, so its backward may free it.
    """

    inputs: torch.Tensor
    descriptors: torch.Tensor
    n_triplets: int
    is_features: bool = False
    triplet: torch.Tensor | None = None
    raw: torch.Tensor | None = None
    keys: tuple | None = None
    params: list | None = None
    keep_graph: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.n_triplets, int) or self.n_triplets < 1:
            raise ValueError(f"StepBatch.n_triplets must be a positive int, got {self.n_triplets!r}")
        if self.descriptors.ndim != 2 or self.descriptors.shape[0] != 3 * self.n_triplets:
            raise ValueError(
                f"StepBatch.descriptors must be (3*n_triplets, D) = ({3 * self.n_triplets}, D), "
                f"got {tuple(self.descriptors.shape)}")
        if self.inputs.shape[0] != 3 * self.n_triplets:
            raise ValueError(
                f"StepBatch.inputs must have 3*n_triplets = {3 * self.n_triplets} rows, "
                f"got {tuple(self.inputs.shape)}")
        if self.keys is not None and len(self.keys) != 3 * self.n_triplets:
            raise ValueError(f"StepBatch.keys must have one key per input row ({3 * self.n_triplets}), "
                             f"got {len(self.keys)}")

    @property
    def anchors(self) -> torch.Tensor:
        return self.descriptors[: self.n_triplets]

    @property
    def positives(self) -> torch.Tensor:
        return self.descriptors[self.n_triplets: 2 * self.n_triplets]

    @property
    def negatives(self) -> torch.Tensor:
        return self.descriptors[2 * self.n_triplets:]

    def run(self, model: nn.Module) -> torch.Tensor:
        """Descriptors of ``model`` (e.g. a teacher) on this step's inputs."""
        return model.head(self.inputs) if self.is_features else model(self.inputs)

    def trainable(self, model: nn.Module) -> list[tuple[str, nn.Parameter]]:
        """``params`` when the learner gave them, else ``trainable_parameters(model)``."""
        return self.params if self.params is not None else trainable_parameters(model)


def trainable_parameters(model: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """``(name, parameter)`` of the parameters that train (requires_grad), in a fixed order.

    Frozen stages are excluded: their importance would be wasted memory and
    their penalty is identically zero.
    """
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


def check_weight(name: str, weight: float) -> float:
    w = float(weight)
    if not math.isfinite(w) or w < 0:
        raise ValueError(f"weight (lambda) of {name!r} must be finite and >= 0, got {weight!r}")
    return w


class Regularizer:
    """One lifelong-learning term added to the triplet loss.

    ``penalty`` returns the *weighted* scalar (``weight * L``); a regularizer
    with nothing to protect yet (first environment) returns a zero tensor
    without graph. ``needs_graph`` is true when ``before_step`` differentiates
    the step's graph a second time (the learner then keeps it alive).
    """

    name: str = "regularizer"
    needs_graph: bool = False
    needs_raw: bool = False     # wants StepBatch.raw (descriptors before L2 normalisation)

    def __init__(self, weight: float) -> None:
        self.weight = check_weight(self.name, weight)

    def penalty(self, model: nn.Module, batch: StepBatch) -> torch.Tensor:
        raise NotImplementedError

    def step_penalty(self, model: nn.Module, batch: StepBatch) -> torch.Tensor:
        """The penalty as a training step adds it to its loss: ``penalty``, unless the term computes
        its gradient analytically: then a tensor without graph that ``add_grad`` fills with the value."""
        return self.penalty(model, batch)

    def add_grad(self, model: nn.Module, batch: StepBatch) -> None:
        """Called right after ``backward``: add to ``p.grad`` what ``step_penalty`` left out of the graph
        (and complete the value it returned)."""

    def wants_keys(self, model: nn.Module) -> bool:
        """Whether this step's penalty would use ``StepBatch.keys`` (the learner computes them only then)."""
        return False

    def graph_needed(self) -> bool:
        """Whether the coming ``before_step`` differentiates the step's graph (``needs_graph`` by default)."""
        return self.needs_graph

    def before_step(self, model: nn.Module, batch: StepBatch) -> None:
        """Called after ``backward`` and before the optimiser update."""

    def after_step(self, model: nn.Module, batch: StepBatch) -> None:
        """Called after the optimiser update."""

    def begin_environment(self, model: nn.Module) -> None:
        """Called when a new environment starts (after the previous one's consolidate)."""

    def consolidate(self, model: nn.Module) -> None:
        """Called at the end of an environment."""

    def state_dict(self) -> dict:
        return {"weight": self.weight}

    def load_state_dict(self, d: dict) -> None:
        if "weight" not in d:
            raise KeyError(f"{self.name} state has no 'weight' (keys: {sorted(d)})")
        self.weight = check_weight(self.name, d["weight"])

    def extra_repr(self) -> str:
        return ""

    def __repr__(self) -> str:
        extra = self.extra_repr()
        return f"{type(self).__name__}(weight={self.weight:g}{', ' + extra if extra else ''})"


@contextlib.contextmanager
def capture_raw(model: nn.Module) -> Iterator[dict]:
    """Record the descriptor before L2 normalisation during the forward passes inside the block.

    ``DescriptorNet`` normalises the output of its ``mlp``; a temporary forward
    hook on ``model.mlp`` stores that output as ``holder['raw']``.
    """
    mlp = getattr(model, "mlp", None)
    if not isinstance(mlp, nn.Module):
        raise ValueError(f"{type(model).__name__} has no 'mlp' module: cannot read the descriptor "
                         "before L2 normalisation")
    holder: dict = {}

    def hook(module, inputs, output):
        holder["raw"] = output

    handle = mlp.register_forward_hook(hook)
    try:
        yield holder
    finally:
        handle.remove()


def zero_like_loss(model: nn.Module) -> torch.Tensor:
    """A 0-d zero on the model's device, without graph (an inactive penalty)."""
    p = next(iter(model.parameters()), None)
    if p is None:
        return torch.zeros(())
    return torch.zeros((), device=p.device, dtype=p.dtype)


def iter_grads(scalar: torch.Tensor,
               params: list[tuple[str, nn.Parameter]]) -> Iterator[tuple[str, torch.Tensor]]:
    """``d scalar / d p`` for each trainable parameter (zeros where unused), graph kept."""
    grads = torch.autograd.grad(scalar, [p for _, p in params], retain_graph=True,
                                allow_unused=True)
    for (name, p), g in zip(params, grads):
        yield name, (torch.zeros_like(p) if g is None else g)

"""Elastic Weight Consolidation (EWC, Kirkpatrick et al. 2017) as a baseline.

Penalty: the quadratic penalty of :mod:`.quadratic` (lambda default 200).
Importance (empirical Fisher diagonal), a running mean over the environment's
training steps of the squared mini-batch gradient of the triplet loss:

    Omega_i ~= 1/N_t sum_k ( d L_triplet,k / d theta_i )^2

The gradient is of the triplet loss alone (``StepBatch.triplet``), not of
the total loss with penalties, hence one extra backward per step.
"""

from __future__ import annotations

import torch
from torch import nn

from .base import StepBatch, iter_grads, trainable_parameters
from .quadratic import QuadraticPenalty


class EWC(QuadraticPenalty):
    name = "ewc"
    needs_graph = True

    def __init__(self, weight: float = 200.0) -> None:
        super().__init__(weight)

    def importance(self, model: nn.Module, batch: StepBatch) -> dict[str, torch.Tensor]:
        if batch.triplet is None:
            raise ValueError("ewc needs StepBatch.triplet (the step's triplet loss with its graph)")
        return {n: g.square() for n, g in iter_grads(batch.triplet, trainable_parameters(model))}

    def before_step(self, model: nn.Module, batch: StepBatch) -> None:
        # importance() summed into the running sum in place: same values, no per-step temporaries.
        if batch.triplet is None:
            raise ValueError("ewc needs StepBatch.triplet (the step's triplet loss with its graph)")
        named = batch.trainable(model)
        grads = torch.autograd.grad(batch.triplet, [p for _, p in named], retain_graph=batch.keep_graph,
                                    allow_unused=True)
        self._accumulate_grads(named, grads, 2)

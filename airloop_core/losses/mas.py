"""Memory Aware Synapses (MAS, Aljundi et al. 2018), the non-relational baseline.

Paper eq. 8 (``eqn:mas``).

Penalty: the quadratic penalty of :mod:`.quadratic` (lambda default 100).
Importance, a running mean over the environment's training steps:

    Omega_i ~= 1/N_t sum_k | d (1/B sum_b ||f(x_b)||_2) / d theta_i | ^ power

on the step's B = 3n images. ``f`` is the descriptor *before* L2
normalisation (``StepBatch.raw``): the norm of a normalised descriptor is the
constant 1 and has zero gradient. ``power=2`` is the paper's eq. 8 (squared
sensitivity) and the default, matching RMAS's default so that the MAS/RMAS
comparison (paper Table III) differs only in what is measured; ``power=1`` is
the reference code. As for RMAS, the gradient of the batch mean is taken once
per step (one extra backward), not per image. ``every`` as for RMAS, with the
same default (4) so that MAS and RMAS differ only in what they measure.
"""

from __future__ import annotations

import torch
from torch import nn

from .base import StepBatch, iter_grads, trainable_parameters
from .quadratic import SampledImportancePenalty


class MAS(SampledImportancePenalty):
    name = "mas"
    needs_graph = True
    needs_raw = True

    def __init__(self, weight: float = 100.0, power: int = 2, every: int = 4) -> None:
        super().__init__(weight, power, every)

    def extra_repr(self) -> str:
        return f"power={self.power}, every={self.every}"

    def importance_scalar(self, model: nn.Module, batch: StepBatch) -> torch.Tensor:
        if batch.raw is None:
            raise ValueError("mas needs StepBatch.raw (descriptors before L2 normalisation); "
                             "the normalised descriptors have constant norm 1")
        return torch.linalg.vector_norm(batch.raw, dim=1).mean()

    def importance(self, model: nn.Module, batch: StepBatch) -> dict[str, torch.Tensor]:
        return {n: g.abs().pow(self.power)
                for n, g in iter_grads(self.importance_scalar(model, batch), trainable_parameters(model))}

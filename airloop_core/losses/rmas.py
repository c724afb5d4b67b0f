"""Relational Memory Aware Synapses (RMAS), paper Sec. IV-C.

Equation numbers count every numbered equation of the paper (AirLoop, ICRA 2022):
(7) ``eqn:importance`` penalty, (9) ``eqn:rmas`` importance, (10)
``eqn:rmas-approx`` its per-step approximation.

Penalty: the quadratic penalty of :mod:`.quadratic` (lambda default 100).

Importance, accumulated online during the current environment as a running
mean over the training steps k = 1..N_t and consolidated at its end:

    Omega_i ~= 1/N_t sum_k | d ||S_k||_F / d theta_i | ^ power

Choices (paper vs. reference code):

- ``gram='triplet'`` (paper): S_k are the 3x3 cosine Gram matrices of the
  step's triplets (a, p, n). ``gram='batch'`` (reference): S is the single
  (3n)x(3n) cosine matrix of all 3n descriptors, diagonal included.
- ``power=2`` (paper eq. 10: squared gradient) or ``power=1`` (reference:
  absolute gradient).
- ``estimator`` (only for ``gram='triplet'``, where a step has n Gram matrices):

  * ``'mean'`` (default): one extra backward of ``mean_j ||S_j||_F`` through
    the step's graph, kept alive by the learner, then ``|g|^power`` with
    ``g = mean_j g_j`` (g_j the gradient of triplet j). This treats the step's
    n triplets as one sample, like the step's loss does. It is not the exact
    per-triplet mean: for power 2, ``mean_j g_j^2 = g^2 + Var_j(g_j)``, so it
    drops the within-step variance: an under-estimate, and since that
    variance differs per parameter, not a constant factor that lambda could
    absorb. Cost: one backward, the same as the main one.
  * ``'per_triplet'``: the exact ``mean_j |g_j|^power``, one backward per
    triplet (n extra backward passes instead of one).

- ``every``: accumulate on one step in ``every`` (1 = every step, the paper),
  counted from the first step of each environment. The importance is then a
  mean over N_t / every steps of the same distribution instead of N_t, and
  the extra backward costs 1/every of a backward per step on average.

Defaults: the paper's form (triplet Gram, squared gradient) with the
one-backward estimator and ``every=4``. The extra backward is as expensive
as the main one, so accumulating at every step costs about one more backward
per step; ``every=4`` spreads that over four steps (``bench/bench_step.py``
measures the step cost of each method). Use ``every=1`` for the paper's schedule.
The reference form is ``gram='batch', power=1``.
"""

from __future__ import annotations

import torch
from torch import nn

from .base import StepBatch, iter_grads, trainable_parameters
from .quadratic import SampledImportancePenalty
from .similarity import check_gram, grams

ESTIMATORS = ("mean", "per_triplet")


class RMAS(SampledImportancePenalty):
    name = "rmas"
    needs_graph = True

    def __init__(self, weight: float = 100.0, gram: str = "triplet", power: int = 2,
                 estimator: str = "mean", every: int = 4) -> None:
        super().__init__(weight, power, every)
        self.gram = check_gram(gram)
        if estimator not in ESTIMATORS:
            raise ValueError(f"rmas: estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.estimator = estimator

    def extra_repr(self) -> str:
        return f"gram={self.gram!r}, power={self.power}, estimator={self.estimator!r}, every={self.every}"

    def _norms(self, batch: StepBatch) -> torch.Tensor:
        return torch.linalg.matrix_norm(grams(batch.descriptors, batch.n_triplets, self.gram))

    def importance_scalar(self, model: nn.Module, batch: StepBatch) -> torch.Tensor | None:
        if self.gram == "batch" or self.estimator == "mean":
            return self._norms(batch).mean()
        return None

    def importance(self, model: nn.Module, batch: StepBatch) -> dict[str, torch.Tensor]:
        """This step's ``|d ||S||_F / d theta|^power`` per trainable parameter (graph kept)."""
        params = trainable_parameters(model)
        norms = self._norms(batch)
        if self.gram == "batch" or self.estimator == "mean":
            return {n: g.abs().pow(self.power) for n, g in iter_grads(norms.mean(), params)}
        out: dict[str, torch.Tensor] = {}
        for j in range(norms.shape[0]):
            for n, g in iter_grads(norms[j], params):
                term = g.abs().pow(self.power)
                out[n] = term if n not in out else out[n] + term
        return {n: v / norms.shape[0] for n, v in out.items()}

"""Relational knowledge distillation (RKD), paper eq. 11 (``eqn:rkd``); lambda default 2.

The student's similarity structure on the step's images is pulled towards
that of the teacher (the model at the end of the previous environment).

- ``gram='triplet', distance='frobenius'`` (paper, default):
  ``L = 1/n sum_j || S_j(theta) - S_j(theta^(t-1)) ||_F`` with S_j the 3x3
  cosine Gram matrix of triplet j (mean over the step's n triplets, as the
  triplet loss is a mean).
- ``gram='batch', distance='smooth_l1'`` (reference code): smooth-L1
  (beta 1, mean over elements) between the (3n)x(3n) cosine matrices.

Any combination of the two options is allowed. The Frobenius norm is not
differentiable where the student equals the teacher (the first step of an
environment); PyTorch returns the zero subgradient there.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .base import StepBatch
from .distill import Distillation
from .similarity import check_gram, grams

DISTANCES = ("frobenius", "smooth_l1")


class RKD(Distillation):
    name = "rkd"

    def __init__(self, weight: float = 2.0, gram: str = "triplet", distance: str = "frobenius",
                 beta: float = 1.0, teacher_bn: str = "batch") -> None:
        super().__init__(weight, teacher_bn)
        self.gram = check_gram(gram)
        if distance not in DISTANCES:
            raise ValueError(f"{self.name}: distance must be one of {DISTANCES}, got {distance!r}")
        self.distance_kind = distance
        if not float(beta) > 0:
            raise ValueError(f"{self.name}: beta must be > 0, got {beta!r}")
        self.beta = float(beta)

    def extra_repr(self) -> str:
        return f"gram={self.gram!r}, distance={self.distance_kind!r}"

    def memo_exact(self) -> bool:
        # ||S - T||_F has no gradient at S = T and a unit one next to it: rounding in T would matter.
        return self.distance_kind != "frobenius"

    def distance(self, student: torch.Tensor, teacher: torch.Tensor, batch: StepBatch) -> torch.Tensor:
        gs = grams(student, batch.n_triplets, self.gram)
        gt = grams(teacher, batch.n_triplets, self.gram)
        if self.distance_kind == "frobenius":
            return torch.linalg.matrix_norm(gs - gt).mean()
        return F.smooth_l1_loss(gs, gt, beta=self.beta)

"""Knowledge distillation on the descriptors themselves (KD, non-relational baseline).

    L_KD = mean over elements of smoothL1_beta(f(x; theta), f(x; theta^(t-1)))

on the step's 3n inputs, beta = 1, teacher = the model at the end of the
previous environment; lambda default 100 (reference code).

``space='raw'`` (default): f is the descriptor before L2 normalisation
(``StepBatch.raw``), as in the reference code, whose network does not
normalise; KD then preserves the descriptors' absolute values (paper
Sec. VI-B), and lambda 100 was tuned on that scale. ``space='normalized'``
compares the unit descriptors the model outputs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from torch import nn

from .base import StepBatch, capture_raw
from .distill import Distillation

SPACES = ("raw", "normalized")


class KD(Distillation):
    name = "kd"

    def __init__(self, weight: float = 100.0, beta: float = 1.0, teacher_bn: str = "batch",
                 space: str = "raw") -> None:
        super().__init__(weight, teacher_bn)
        if not float(beta) > 0:
            raise ValueError(f"kd: beta must be > 0, got {beta!r}")
        if space not in SPACES:
            raise ValueError(f"kd: space must be one of {SPACES}, got {space!r}")
        self.beta = float(beta)
        self.space = space
        self.needs_raw = space == "raw"

    def extra_repr(self) -> str:
        return f"beta={self.beta:g}, space={self.space!r}"

    def student_output(self, batch: StepBatch) -> torch.Tensor:
        if self.space == "normalized":
            return batch.descriptors
        if batch.raw is None:
            raise ValueError("kd (space='raw') needs StepBatch.raw (descriptors before L2 normalisation)")
        return batch.raw

    def teacher_forward(self, teacher: nn.Module, inputs: torch.Tensor, is_features: bool) -> torch.Tensor:
        if self.space == "normalized":
            return super().teacher_forward(teacher, inputs, is_features)
        with capture_raw(teacher) as cap:
            super().teacher_forward(teacher, inputs, is_features)
        return cap["raw"]

    def distance(self, student: torch.Tensor, teacher: torch.Tensor, batch: StepBatch) -> torch.Tensor:
        return F.smooth_l1_loss(student, teacher, beta=self.beta)

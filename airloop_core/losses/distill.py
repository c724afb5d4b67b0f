"""Base of the distillation regularizers (KD, RKD, IFGIR*): frozen teacher models.

At the end of each environment ``consolidate`` stores a frozen copy of the
model (eval mode, no gradients). ``keep_all=False`` keeps only the latest
teacher (the model at the end of the previous environment: KD, RKD);
``keep_all=True`` keeps one per previous environment (IFGIR*). The penalty
is the mean over the kept teachers of ``distance(student, teacher)`` on the
step's inputs, times the weight; it is zero before the first teacher exists.

Batch norm (``teacher_bn``): the student's training forward normalises with
the statistics of the step's batch. With ``'batch'`` (default) the teacher
does the same whenever the student is in training mode (its running
statistics are never updated), so student and teacher are the same function
at theta = theta* and the loss measures only what the parameters changed,
which is what the paper's formula means (its VGG has no batch norm). With
``'running'`` the teacher always uses its running statistics (eval mode);
then the loss is not zero at theta = theta* for a network with batch norm.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .base import Regularizer, StepBatch, zero_like_loss


TEACHER_BN = ("batch", "running")


def frozen_copy(model: nn.Module) -> nn.Module:
    """Deep copy in eval mode, no gradients; batch norm never updates its running statistics."""
    teacher = copy.deepcopy(model)
    teacher.eval()
    teacher.requires_grad_(False)
    for m in teacher.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            # In training mode: batch statistics, buffers untouched; in eval mode: running stats.
            m.track_running_stats = False
    return teacher


class Distillation(Regularizer):
    name = "distill"
    keep_all = False

    def __init__(self, weight: float, teacher_bn: str = "batch") -> None:
        super().__init__(weight)
        if teacher_bn not in TEACHER_BN:
            raise ValueError(f"{self.name}: teacher_bn must be one of {TEACHER_BN}, got {teacher_bn!r}")
        self.teacher_bn = teacher_bn
        self.teachers: list[nn.Module] = []
        self._pending: list[dict] = []   # teacher state dicts loaded before a model template is known

    def distance(self, student: torch.Tensor, teacher: torch.Tensor, batch: StepBatch) -> torch.Tensor:
        raise NotImplementedError

    def student_output(self, batch: StepBatch) -> torch.Tensor:
        return batch.descriptors

    def teacher_output(self, teacher: nn.Module, batch: StepBatch) -> torch.Tensor:
        return batch.run(teacher)

    def _materialize(self, model: nn.Module) -> None:
        # Teachers restored from a checkpoint need the architecture: copy the student, load weights.
        while self._pending:
            t = frozen_copy(model)
            t.load_state_dict(self._pending.pop(0), strict=True)
            self.teachers.append(t)

    def penalty(self, model: nn.Module, batch: StepBatch) -> torch.Tensor:
        self._materialize(model)
        if not self.teachers or self.weight == 0:
            return zero_like_loss(model)
        total = None
        mode = model.training and self.teacher_bn == "batch"
        for t in self.teachers:
            t.train(mode)
            with torch.no_grad():
                target = self.teacher_output(t, batch)
            d = self.distance(self.student_output(batch), target, batch)
            total = d if total is None else total + d
        return self.weight * total / len(self.teachers)

    def consolidate(self, model: nn.Module) -> None:
        self._materialize(model)
        t = frozen_copy(model)
        self.teachers = self.teachers + [t] if self.keep_all else [t]

    def state_dict(self) -> dict:
        d = super().state_dict()
        d["teachers"] = [t.state_dict() for t in self.teachers] + list(self._pending)
        return d

    def load_state_dict(self, d: dict) -> None:
        if "teachers" not in d or not isinstance(d["teachers"], list):
            raise KeyError(f"{self.name} state lacks a 'teachers' list (keys: {sorted(d)})")
        super().load_state_dict(d)
        self.teachers = []
        self._pending = [dict(sd) for sd in d["teachers"]]

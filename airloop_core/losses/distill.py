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

Memo of the teacher's outputs: a teacher never changes, so where its output for
an input row depends on that row alone (no batch norm normalising with the
batch's statistics: ``bn_mode='frozen'`` or ``teacher_bn='running'``, no active
dropout; :func:`per_item`) and the step's inputs are fixed per stored item
(``StepBatch.keys``: the learner's store='features'), the output of each item is
computed once, on that item alone, and reused while the teacher and the item stay
the same. The memo is keyed by the teacher object, its train/eval mode and the
item's content digest, so a new teacher (end of an environment, a load), an item
replaced in the memory or a memory cleared or loaded cannot hit an old entry; it
is bounded (``memo_items`` per teacher and mode, least recently used out first)
and never saved. An item alone and the same item among others give the same
output up to float rounding (the kernels differ by batch size); computing it
alone makes the memoised value independent of which step saw it first, so a run
resumed from a checkpoint (empty memo) still repeats the original bit for bit.
With batch statistics the teacher's output depends on the other rows of the
step, and the teacher runs on the whole batch every step, as without a memo.
Nor is the memo used for a distance whose gradient jumps where student and
teacher agree (RKD's Frobenius norm, at the start of every environment): there
a rounding-level change in the target changes the step (``memo_exact``).
"""

from __future__ import annotations

import copy
from collections import OrderedDict

import torch
from torch import nn

from .base import Regularizer, StepBatch, zero_like_loss


TEACHER_BN = ("batch", "running")
MEMO_ITEMS = 1024   # default memo size per teacher; the learner sets its memory capacity


def _batch_coupled(model: nn.Module) -> list[nn.Module]:
    """The modules of ``model`` that can make one row's output depend on other rows, or on chance."""
    return [m for m in model.modules()
            if isinstance(m, (nn.modules.batchnorm._BatchNorm, nn.modules.dropout._DropoutNd))]


def _set_mode(teacher: nn.Module, mode: bool) -> None:
    # A teacher's modes are set here only, and a train() of a whole network costs more than its head's
    # forward on a cached item, so it runs only when the mode changes.
    if teacher.training != mode:
        teacher.train(mode)


def per_item(model: nn.Module, coupled: list[nn.Module] | None = None) -> bool:
    """Whether ``model`` in its current mode maps each input row on its own: every batch norm uses
    its running statistics (eval mode, buffers present), no dropout is active."""
    for m in _batch_coupled(model) if coupled is None else coupled:
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            if m.training or m.running_mean is None or m.running_var is None:
                return False
        elif m.training and m.p > 0:
            return False
    return True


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
        self.memo_items = MEMO_ITEMS     # 0 turns the memo off
        # (id(teacher), mode) -> [teacher, batch-coupled modules, tensors, their versions, OrderedDict key -> row]
        self._memo: dict[tuple[int, bool], list] = {}
        self.memo_hits = self.memo_misses = 0   # rows served from / added to the memo (not saved)

    def distance(self, student: torch.Tensor, teacher: torch.Tensor, batch: StepBatch) -> torch.Tensor:
        raise NotImplementedError

    def student_output(self, batch: StepBatch) -> torch.Tensor:
        return batch.descriptors

    def teacher_forward(self, teacher: nn.Module, inputs: torch.Tensor, is_features: bool) -> torch.Tensor:
        """The teacher's output (what ``distance`` compares) on input rows."""
        return teacher.head(inputs) if is_features else teacher(inputs)

    def teacher_output(self, teacher: nn.Module, batch: StepBatch) -> torch.Tensor:
        return self.teacher_forward(teacher, batch.inputs, batch.is_features)

    def memo_exact(self) -> bool:
        """Whether a target that differs by float rounding gives a loss and a gradient that differ
        by rounding only (a distance smooth in the target): the condition for the memo."""
        return True

    def wants_keys(self, model: nn.Module) -> bool:
        """Whether this step's penalty would use ``StepBatch.keys`` (a teacher that maps rows on their own)."""
        self._materialize(model)
        if not self.teachers or self.weight == 0 or self.memo_items <= 0 or not self.memo_exact():
            return False
        mode = model.training and self.teacher_bn == "batch"
        for t in self.teachers:
            _set_mode(t, mode)
            if per_item(t, self._memo_entry(t, mode)[1]):
                return True
        return False

    def _memo_entry(self, teacher: nn.Module, mode: bool) -> list:
        key = (id(teacher), mode)
        entry = self._memo.get(key)
        if entry is None or entry[0] is not teacher:
            tensors = list(teacher.parameters()) + list(teacher.buffers())
            entry = self._memo[key] = [teacher, _batch_coupled(teacher), tensors, None, OrderedDict()]
        # Versions grow with every in-place change: a teacher changed in place (loaded into) starts afresh.
        versions = sum(t._version for t in entry[2])
        if entry[3] != versions:
            entry[3], entry[4] = versions, OrderedDict()
        return entry

    def _prune_memo(self) -> None:
        self._memo = {k: v for k, v in self._memo.items() if any(v[0] is t for t in self.teachers)}

    def _target(self, teacher: nn.Module, mode: bool, batch: StepBatch) -> torch.Tensor:
        """The teacher's output on the step's inputs: memoised per item where that is exact."""
        if batch.keys is None or self.memo_items <= 0 or not self.memo_exact():
            with torch.no_grad():
                return self.teacher_output(teacher, batch)
        entry = self._memo_entry(teacher, mode)
        if not per_item(teacher, entry[1]):
            with torch.no_grad():
                return self.teacher_output(teacher, batch)
        memo: OrderedDict = entry[4]
        rows = []
        with torch.no_grad():
            for i, k in enumerate(batch.keys):
                row = memo.get(k)
                if row is None:
                    # Alone, so that the value does not depend on the step that computed it first.
                    row = self.teacher_forward(teacher, batch.inputs[i:i + 1], batch.is_features)[0].clone()
                    memo[k] = row
                    self.memo_misses += 1
                else:
                    memo.move_to_end(k)
                    self.memo_hits += 1
                rows.append(row)
        while len(memo) > self.memo_items:
            memo.popitem(last=False)
        return torch.stack(rows)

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
            _set_mode(t, mode)
            target = self._target(t, mode, batch)
            d = self.distance(self.student_output(batch), target, batch)
            total = d if total is None else total + d
        return self.weight * total / len(self.teachers)

    def consolidate(self, model: nn.Module) -> None:
        self._materialize(model)
        t = frozen_copy(model)
        self.teachers = self.teachers + [t] if self.keep_all else [t]
        self._prune_memo()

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
        self._memo = {}

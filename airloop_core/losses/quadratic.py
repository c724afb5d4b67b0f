"""Importance-weighted quadratic penalty shared by MAS, RMAS, EWC and SI.

Paper eq. 7 (``eqn:importance``):

    L = lambda * sum_k Omega_k (theta_k - theta*_k)^2

over the trainable parameters only. ``theta*`` are the parameters at the
start of the current environment (= at the end of the previous one; set by
``consolidate``). ``Omega`` is the average of the per-environment importances
of all previous environments (reference code):

    Omega^(t) = ((t - 1) Omega^(t-1) + Omega_env(t)) / t

Subclasses accumulate the current environment's importance online with
``_accumulate`` (a running mean over the steps that contributed) or override
``env_importance``. Nothing is penalised during the first environment.
An environment in which no importance was accumulated (no training step)
does not enter the average; the anchors still move to its end point.
"""

from __future__ import annotations

import torch
from torch import nn

from .base import Regularizer, StepBatch, trainable_parameters, zero_like_loss


class _QuadraticPenaltyFn(torch.autograd.Function):
    """``w * sum_k Omega_k (theta_k - a_k)^2`` with its analytic gradient ``2 w Omega (theta - a)``.

    Equivalent to building the expression with autograd, but a few fused passes
    over the parameters (torch._foreach) instead of a graph of ~5 nodes per
    parameter tensor: the penalty of a 5.7M-parameter network costs about half.
    """

    @staticmethod
    def forward(ctx, weight: float, omegas, anchors, *params):
        diffs = torch._foreach_sub(params, anchors)
        scaled = torch._foreach_mul(diffs, omegas)                  # Omega (theta - a)
        value = torch.stack([torch.vdot(s.reshape(-1), d.reshape(-1)) for s, d in zip(scaled, diffs)]).sum()
        del diffs
        torch._foreach_mul_(scaled, 2.0 * weight)                  # the gradient
        ctx.grads = scaled
        return value * weight

    @staticmethod
    def backward(ctx, grad_out):
        grads = ctx.grads
        if grad_out.item() != 1.0:
            grads = torch._foreach_mul(grads, grad_out)
        return (None, None, None, *grads)


def _clone_params(model: nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in trainable_parameters(model)}


def _check_tensor_dict(owner: str, field: str, d) -> dict | None:
    if d is None:
        return None
    if not isinstance(d, dict) or not all(isinstance(v, torch.Tensor) for v in d.values()):
        raise ValueError(f"{owner} state field {field!r} must be a dict of tensors")
    return {k: v.clone() for k, v in d.items()}


class QuadraticPenalty(Regularizer):
    """Base of the parameter-regularisation methods; see the module docstring."""

    name = "quadratic"

    def __init__(self, weight: float) -> None:
        super().__init__(weight)
        self.omega: dict[str, torch.Tensor] | None = None     # consolidated importance
        self.anchors: dict[str, torch.Tensor] | None = None   # theta*
        self.n_envs = 0                                         # envs averaged into omega
        self._acc: dict[str, torch.Tensor] | None = None       # current env: sum of importances
        self._count = 0                                         # current env: steps accumulated

    # -- penalty ------------------------------------------------------------
    def penalty(self, model: nn.Module, batch: StepBatch | None = None) -> torch.Tensor:
        if self.omega is None or self.anchors is None or self.weight == 0:
            return zero_like_loss(model)
        named = trainable_parameters(model)
        if not named:
            return zero_like_loss(model)
        missing = [n for n, _ in named if n not in self.omega or n not in self.anchors]
        if missing:
            raise KeyError(f"{self.name}: no importance/anchor for parameters {missing[:5]}; "
                           "was the model changed after consolidation?")
        params = [p for _, p in named]
        omegas = [self.omega[n] for n, _ in named]
        anchors = [self.anchors[n] for n, _ in named]
        return _QuadraticPenaltyFn.apply(self.weight, omegas, anchors, *params)

    # -- online importance --------------------------------------------------
    def _accumulate(self, importance: dict[str, torch.Tensor]) -> None:
        if self._acc is None:
            self._acc = {k: v.detach().clone() for k, v in importance.items()}
        else:
            for k, v in importance.items():
                self._acc[k].add_(v.detach())
        self._count += 1

    def env_importance(self, model: nn.Module) -> dict[str, torch.Tensor] | None:
        """Importance of the environment that ends now (running mean), or None."""
        if self._acc is None or self._count == 0:
            return None
        return {k: v / self._count for k, v in self._acc.items()}

    # -- environment boundaries ---------------------------------------------
    def consolidate(self, model: nn.Module) -> None:
        imp = self.env_importance(model)
        if imp is not None:
            if self.omega is None:
                self.omega, self.n_envs = imp, 1
            else:
                t = self.n_envs + 1
                self.omega = {k: (self.omega[k] * self.n_envs + imp[k]) / t for k in imp}
                self.n_envs = t
        self.anchors = _clone_params(model)
        self._acc, self._count = None, 0

    # -- persistence --------------------------------------------------------
    def state_dict(self) -> dict:
        d = super().state_dict()
        d.update(omega=self.omega, anchors=self.anchors, n_envs=self.n_envs,
                 acc=self._acc, count=self._count)
        return d

    def load_state_dict(self, d: dict) -> None:
        missing = {"omega", "anchors", "n_envs", "acc", "count"} - set(d)
        if missing:
            raise KeyError(f"{self.name} state lacks {sorted(missing)}")
        super().load_state_dict(d)
        self.omega = _check_tensor_dict(self.name, "omega", d["omega"])
        self.anchors = _check_tensor_dict(self.name, "anchors", d["anchors"])
        self._acc = _check_tensor_dict(self.name, "acc", d["acc"])
        self.n_envs, self._count = int(d["n_envs"]), int(d["count"])


def check_power(owner: str, power) -> int:
    if power not in (1, 2):
        raise ValueError(f"{owner}: power must be 1 (|grad|) or 2 (grad^2), got {power!r}")
    return int(power)


def check_every(owner: str, every) -> int:
    if not isinstance(every, int) or isinstance(every, bool) or every < 1:
        raise ValueError(f"{owner}: every must be an int >= 1, got {every!r}")
    return every


class SampledImportancePenalty(QuadraticPenalty):
    """Quadratic penalty whose importance is measured online, on one training
    step in ``every`` (MAS, RMAS): subclasses define :meth:`importance`.

    The step counter restarts at each environment, so every environment
    accumulates from its first step.
    """

    def __init__(self, weight: float, power: int, every: int) -> None:
        super().__init__(weight)
        self.power = check_power(self.name, power)
        self.every = check_every(self.name, every)
        self._calls = 0

    def importance(self, model: nn.Module, batch: StepBatch) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def before_step(self, model: nn.Module, batch: StepBatch) -> None:
        self._calls += 1
        if (self._calls - 1) % self.every:
            return
        self._accumulate(self.importance(model, batch))

    def consolidate(self, model: nn.Module) -> None:
        super().consolidate(model)
        self._calls = 0

    def state_dict(self) -> dict:
        d = super().state_dict()
        d["calls"] = self._calls
        return d

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        self._calls = int(d.get("calls", 0))

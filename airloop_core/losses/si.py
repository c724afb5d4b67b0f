"""Synaptic Intelligence (SI, Zenke et al. 2017) as a baseline.

Penalty: the quadratic penalty of :mod:`.quadratic` (lambda default 0.1).
During an environment the path integral of each parameter accumulates

    w_i -= g_i * (theta_i(after step) - theta_i(before step))

with g the gradient used by the step (``p.grad`` of the total loss, as
the optimiser saw it). At the end of the environment

    Omega_i = w_i / ((theta_i(end) - theta*_i)^2 + xi),   xi default 0.1

theta* being the parameters at the start of the environment. ``clamp``
(default True) sets negative Omega to 0: w can be negative for parameters
the loss pushed uphill (e.g. with momentum), and a negative weight would make
the penalty unbounded below. The original formula is ``clamp=False``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .base import StepBatch, trainable_parameters
from .quadratic import QuadraticPenalty, _check_tensor_dict, _clone_params


class SI(QuadraticPenalty):
    name = "si"

    def __init__(self, weight: float = 0.1, xi: float = 0.1, clamp: bool = True) -> None:
        super().__init__(weight)
        if not math.isfinite(float(xi)) or float(xi) <= 0:
            raise ValueError(f"si: xi must be finite and > 0, got {xi!r}")
        self.xi = float(xi)
        self.clamp = bool(clamp)
        self._start: dict[str, torch.Tensor] | None = None   # theta at the environment start
        self._w: dict[str, torch.Tensor] | None = None       # path integral
        self._before: dict[str, torch.Tensor] | None = None  # theta before the optimiser step
        self._grad: dict[str, torch.Tensor] | None = None    # gradient used by the step

    def extra_repr(self) -> str:
        return f"xi={self.xi:g}, clamp={self.clamp}"

    def begin_environment(self, model: nn.Module) -> None:
        self._start = _clone_params(model)
        self._w = {n: torch.zeros_like(p) for n, p in self._start.items()}

    def before_step(self, model: nn.Module, batch: StepBatch) -> None:
        if self._start is None:
            self.begin_environment(model)
        self._before = _clone_params(model)
        self._grad = {n: (torch.zeros_like(p) if p.grad is None else p.grad.detach().clone())
                      for n, p in trainable_parameters(model)}

    def after_step(self, model: nn.Module, batch: StepBatch) -> None:
        if self._before is None or self._grad is None:
            raise RuntimeError("si.after_step called without before_step")
        for n, p in trainable_parameters(model):
            self._w[n].sub_(self._grad[n] * (p.detach() - self._before[n]))
        self._before = self._grad = None
        self._count += 1

    def env_importance(self, model: nn.Module) -> dict[str, torch.Tensor] | None:
        if self._w is None or self._count == 0:
            return None
        out = {}
        for n, p in trainable_parameters(model):
            om = self._w[n] / ((p.detach() - self._start[n]).square() + self.xi)
            out[n] = om.clamp(min=0) if self.clamp else om
        return out

    def consolidate(self, model: nn.Module) -> None:
        super().consolidate(model)
        self._start = self._w = None

    def state_dict(self) -> dict:
        d = super().state_dict()
        d.update(xi=self.xi, clamp=self.clamp, start=self._start, w=self._w)
        return d

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        self.xi, self.clamp = float(d["xi"]), bool(d["clamp"])
        self._start = _check_tensor_dict(self.name, "start", d["start"])
        self._w = _check_tensor_dict(self.name, "w", d["w"])

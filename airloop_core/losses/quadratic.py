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

In a training step (``step_penalty`` + ``add_grad``) the value and the gradient
``2 lambda Omega (theta - theta*)`` are computed after backward, slice by slice
through buffers kept from step to step, the gradient added to ``p.grad`` as it
is made: the same loss and the same ``p.grad`` as ``penalty``'s autograd node,
without the node, without parameter-sized temporaries, and without sweeping the
memory between the forward pass and the backward pass that reuses its caches.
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


CHUNK = 1 << 18   # elements per pass of add_grad: theta - theta* and the gradient stay in cache


class _StepBuffers:
    """What ``add_grad`` reuses from step to step for one trainable list: ``chunks`` (parameter
    index, slice of its flat elements or None for the whole tensor, theta, theta*, 2 lambda Omega
    over that slice) of at most CHUNK elements, rebuilt when weight, Omega or theta* change (or a
    parameter's storage), and two scratch buffers of a chunk's size."""

    def __init__(self, named: list) -> None:
        self.named = named
        self.params = [p for _, p in named]
        self.source = None          # (weight, omega dict, anchors dict, versions, data pointers) of chunks
        self.chunks: list[tuple] = []
        self.scratch: tuple[torch.Tensor, torch.Tensor] | None = None

    def build(self, anchors: list[torch.Tensor], omega2: list[torch.Tensor]) -> None:
        self.chunks = []
        for i, (p, a, o2) in enumerate(zip(self.params, anchors, omega2)):
            if not (p.is_contiguous() and a.is_contiguous() and o2.is_contiguous()):
                self.chunks.append((i, None, p.detach(), a, o2))   # not flat without a copy: whole tensor
                continue
            flat = [t.detach().reshape(-1) for t in (p, a, o2)]
            for s in range(0, flat[0].numel(), CHUNK):
                sl = slice(s, min(s + CHUNK, flat[0].numel()))
                self.chunks.append((i, sl, *(t[sl] for t in flat)))
        big = max(c[2].numel() for c in self.chunks)
        p0 = self.params[0]
        self.scratch = tuple(torch.empty(big, dtype=p0.dtype, device=p0.device) for _ in range(2))


def _versions(d: dict) -> tuple:
    return tuple(t._version for t in d.values())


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
        self._buffers: _StepBuffers | None = None
        self._grad_due: tuple | None = None                     # (buffers, value) until add_grad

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

    def _step_buffers(self, named: list) -> _StepBuffers:
        buf = self._buffers
        if buf is None or buf.named is not named:
            buf = self._buffers = _StepBuffers(named)
        source = (self.weight, self.omega, self.anchors, _versions(self.omega), _versions(self.anchors),
                  tuple(p.data_ptr() for p in buf.params))
        old = buf.source
        if old is None or old[0] != source[0] or old[1] is not source[1] or old[2] is not source[2] \
                or old[3:] != source[3:]:
            missing = [n for n, _ in named if n not in self.omega or n not in self.anchors]
            if missing:
                raise KeyError(f"{self.name}: no importance/anchor for parameters {missing[:5]}; "
                               "was the model changed after consolidation?")
            buf.build([self.anchors[n] for n, _ in named],
                      [self.omega[n] * (2.0 * self.weight) for n, _ in named])
            buf.source = source
        return buf

    def step_penalty(self, model: nn.Module, batch: StepBatch) -> torch.Tensor:
        """A 0-d tensor without graph that ``add_grad`` fills with ``penalty``'s value once it has
        added the gradient (both in one pass over the parameters, after backward)."""
        self._grad_due = None
        if self.omega is None or self.anchors is None or self.weight == 0:
            return zero_like_loss(model)
        named = batch.trainable(model)
        if not named:
            return zero_like_loss(model)
        value = zero_like_loss(model)
        self._grad_due = (self._step_buffers(named), value)
        return value

    def add_grad(self, model: nn.Module, batch: StepBatch) -> None:
        due, self._grad_due = self._grad_due, None
        if due is None:
            return
        buf, value = due
        d_buf, g_buf = buf.scratch
        dots = []
        with torch.no_grad():
            grads = []
            for p in buf.params:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                elif not p.grad.is_contiguous():
                    p.grad = p.grad.contiguous()
                grads.append(p.grad)
            for i, sl, p, a, o2 in buf.chunks:
                d = d_buf[: p.numel()].view(p.shape)
                g = g_buf[: p.numel()].view(p.shape)
                torch.sub(p, a, out=d)
                torch.mul(o2, d, out=g)                  # the gradient 2 lambda Omega (theta - theta*)
                dots.append(torch.dot(g.reshape(-1), d.reshape(-1)))
                (grads[i] if sl is None else grads[i].view(-1)[sl]).add_(g)
            value.copy_(torch.stack(dots).sum() * 0.5)

    # -- online importance --------------------------------------------------
    def _accumulate(self, importance: dict[str, torch.Tensor]) -> None:
        if self._acc is None:
            self._acc = {k: v.detach().clone() for k, v in importance.items()}
        else:
            for k, v in importance.items():
                self._acc[k].add_(v.detach())
        self._count += 1

    def _accumulate_grads(self, named: list, grads, power: int) -> None:
        """``_accumulate({n: |g|^power})`` without the per-parameter temporaries (``g`` None: zero)."""
        gs = [torch.zeros_like(p) if g is None else g.detach() for (_, p), g in zip(named, grads)]
        with torch.no_grad():
            if self._acc is None:
                terms = torch._foreach_mul(gs, gs) if power == 2 else torch._foreach_abs(gs)
                self._acc = {n: t for (n, _), t in zip(named, terms)}
            else:
                acc = [self._acc[n] for n, _ in named]
                if power == 2:
                    torch._foreach_addcmul_(acc, gs, gs)
                else:
                    torch._foreach_add_(acc, torch._foreach_abs(gs))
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

    def importance_scalar(self, model: nn.Module, batch: StepBatch) -> torch.Tensor | None:
        """The scalar whose gradient, to the power ``power``, is ``importance``; None where the
        importance is not one such gradient (then ``before_step`` calls ``importance``)."""
        return None

    def graph_needed(self) -> bool:
        return self.needs_graph and self._calls % self.every == 0   # the coming before_step measures

    def before_step(self, model: nn.Module, batch: StepBatch) -> None:
        self._calls += 1
        if (self._calls - 1) % self.every:
            return
        scalar = self.importance_scalar(model, batch)
        if scalar is None:
            self._accumulate(self.importance(model, batch))
            return
        named = batch.trainable(model)
        grads = torch.autograd.grad(scalar, [p for _, p in named], retain_graph=batch.keep_graph,
                                    allow_unused=True)
        self._accumulate_grads(named, grads, self.power)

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

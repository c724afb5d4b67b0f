"""model.tiny: output shape and norm, trunk/head split, freezing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.model import DescriptorNet

SIZE = (120, 160)


def _rand_images(b: int, seed: int = 0, size=SIZE) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, *size, generator=g)


@pytest.mark.parametrize("dim", [64, 1024])
def test_tiny_output_shape_and_unit_norm(dim):
    torch.manual_seed(0)
    m = DescriptorNet("tiny", dim=dim).eval()
    with torch.no_grad():
        y = m(_rand_images(3))
    assert y.shape == (3, dim)
    assert y.dtype == torch.float32
    np.testing.assert_allclose(y.norm(dim=1).numpy(), np.ones(3), atol=1e-5)


@pytest.mark.parametrize("freeze", [0, 2, 4])
def test_forward_equals_head_of_trunk_tiny(freeze):
    torch.manual_seed(1)
    m = DescriptorNet("tiny", freeze_stages=freeze)
    x = _rand_images(4, seed=2)
    for mode in (False, True):  # eval: running stats; train: batch stats (same batch -> same result)
        m.train(mode)
        with torch.no_grad():
            a = m(x)
            b = m.head(m.trunk(x))
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_freezing_tiny_keeps_frozen_params_and_bn_stats_fixed_after_sgd_step():
    torch.manual_seed(0)
    m = DescriptorNet("tiny", dim=32, freeze_stages=2)
    m.train()
    assert m.training and not m.stages[0].training and not m.stages[1].training
    assert m.stages[2].training and m.stages[3].training

    frozen_names = {n for n, _ in m.named_parameters() if n.startswith(("stages.0.", "stages.1."))}
    assert frozen_names, "tiny stages 0/1 have parameters"
    for n, p in m.named_parameters():
        assert p.requires_grad == (n not in frozen_names), n
    assert {n for n, _ in m.trainable_named_parameters()} == {n for n, _ in m.named_parameters()} - frozen_names

    before = {k: v.clone() for k, v in m.state_dict().items()}
    opt = torch.optim.SGD([p for _, p in m.trainable_named_parameters()], lr=0.5)
    x = _rand_images(6, seed=4)
    y = m(x)
    # pull descriptor 0 towards 1, away from 2 (a triplet-like objective)
    loss = (y[0] * y[2]).sum() - (y[0] * y[1]).sum()
    opt.zero_grad()
    loss.backward()
    opt.step()
    after = m.state_dict()
    for k, v in before.items():
        changed = not torch.equal(v, after[k])
        if k.startswith(("stages.0.", "stages.1.")):
            assert not changed, f"frozen {k} changed"
    # later stages: conv weights moved and BatchNorm running statistics were updated
    for k in ("stages.2.6.weight", "stages.3.9.weight", "stages.2.7.running_mean", "stages.3.10.running_var",
              "mlp.0.weight", "mlp.2.bias"):
        assert not torch.equal(before[k], after[k]), f"trainable {k} did not change"
    # eval()/train() round trip keeps the frozen stages in eval mode
    m.eval().train()
    assert not m.stages[1].training and m.stages[2].training

"""model.descriptor.DescriptorNet: input checks, trunk normalisation and shapes, config round trip, state dicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.model import DescriptorNet, build_model

SIZE = (120, 160)


def _rand_images(b: int, seed: int = 0, size=SIZE) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, *size, generator=g)


def test_forward_rejects_bad_tensors():
    m = DescriptorNet("tiny").eval()
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        m(torch.rand(1, 1, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        m(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="float"):
        m(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(TypeError, match="torch.Tensor"):
        m(np.zeros((1, 3, 32, 32), np.float32))


def test_trunk_normalisation_values():
    # efficientnet-lite weights were trained on (255 x - 127) / 128: x = 0.5 -> 0.5 / 128
    m = DescriptorNet("efficientnet_lite0", weights=False).eval()
    x = torch.full((1, 3, 8, 8), 0.5)
    assert m.trunk(x)[0, 0, 0, 0].item() == pytest.approx(0.5 / 128, abs=1e-7)
    # torchvision ImageNet statistics for the other backbones: (1 - 0.485) / 0.229 on red
    t = DescriptorNet("tiny").eval()
    out = t.trunk(torch.ones(1, 3, 4, 4))
    assert out[0, 0, 0, 0].item() == pytest.approx((1 - 0.485) / 0.229, rel=1e-6)
    assert out[0, 2, 0, 0].item() == pytest.approx((1 - 0.406) / 0.225, rel=1e-6)
    raw = DescriptorNet("tiny", imagenet_norm=False).eval()
    torch.testing.assert_close(raw.trunk(x), x)


def test_trunk_output_shapes():
    # efficientnet: stem /2 (32 ch), blocks1 /1 (16 ch), blocks2 /2 (24 ch) -> 24 x 30 x 40
    m = DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=3)
    assert m.trunk_output_shape() == (24, 30, 40)
    assert DescriptorNet("tiny", freeze_stages=4).trunk_output_shape() == (64, 8, 10)
    assert DescriptorNet("tiny").trunk_output_shape() == (3, 120, 160)


def test_config_and_build_model_round_trip():
    m = DescriptorNet("tiny", dim=48, input_size=(64, 80), imagenet_norm=False, freeze_stages=1)
    cfg = m.config
    assert cfg == {"backbone": "tiny", "dim": 48, "input_size": (64, 80), "imagenet_norm": False,
                   "freeze_stages": 1}
    m2 = build_model(**cfg)
    assert m2.config == cfg
    m2.check_config({**cfg, "input_size": [64, 80]})  # a JSON round trip is fine
    with pytest.raises(ValueError, match="dim"):
        m2.check_config({**cfg, "dim": 64})
    with pytest.raises(ValueError, match="backbone"):
        m2.check_config({**cfg, "backbone": "vgg19"})
    with pytest.raises(KeyError, match="unknown backbone"):
        build_model(backbone="resnet50")
    with pytest.raises(KeyError, match="colour"):
        build_model(backbone="tiny", colour=True)
    with pytest.raises(ValueError, match="dim"):
        DescriptorNet("tiny", dim=0)
    with pytest.raises(ValueError, match="input_size"):
        DescriptorNet("tiny", input_size=(120,))
    with pytest.raises(TypeError, match="weights"):
        DescriptorNet("tiny", weights=True)


def test_state_dict_round_trip_and_deepcopy():
    import copy

    torch.manual_seed(10)
    a = DescriptorNet("tiny", dim=16, freeze_stages=1).eval()
    torch.manual_seed(11)
    b = DescriptorNet("tiny", dim=16, freeze_stages=1).eval()
    x = _rand_images(2, seed=7)
    with torch.no_grad():
        assert not torch.allclose(a(x), b(x))
        sd = a.state_dict()
        assert not any(k in sd for k in ("mean", "std"))  # normalisation follows the config
        b.load_state_dict(sd)
        torch.testing.assert_close(a(x), b(x), rtol=0, atol=0)
        c = copy.deepcopy(a)  # teacher snapshots
        torch.testing.assert_close(a(x), c(x), rtol=0, atol=0)
    assert c.config == a.config and not c.stages[0][0].weight.requires_grad


@pytest.mark.parametrize("freeze", [0, 5])
def test_channels_last_computes_what_the_standard_layout_does(freeze):
    # The stages run channels-last on a CPU (faster oneDNN kernels); descriptors and gradients must
    # be those of the standard layout, within float32 rounding: no further from a float64 pass than
    # the standard layout's. What the trunk hands out (caches, memories) stays in the standard layout.
    torch.manual_seed(0)
    fast = DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=freeze, dim=64, bn_mode="frozen")
    plain = DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=freeze, dim=64, bn_mode="frozen")
    exact = DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=freeze, dim=64, bn_mode="frozen")
    plain.load_state_dict(fast.state_dict())
    exact.load_state_dict(fast.state_dict())
    plain.channels_last = exact.channels_last = False
    exact.double()
    seen = []
    fast.stages[-1].register_forward_pre_hook(
        lambda mod, args: seen.append(args[0].is_contiguous(memory_format=torch.channels_last)))
    x = _rand_images(3)
    feats = fast.trunk(x)
    assert feats.is_contiguous()
    torch.testing.assert_close(feats, plain.trunk(x), rtol=1e-4, atol=1e-4)
    w = torch.linspace(-1, 1, 3 * 64).view(3, 64)
    outs = []
    for m in (fast, plain, exact):
        xx = x.to(m.mean.dtype)
        d = m.head(m.trunk(xx))
        (d * w.to(d.dtype)).sum().backward()
        outs.append((d.detach().double(), [p.grad.double() for _, p in m.trainable_named_parameters()]))
    assert seen and all(seen)   # the layout was really channels-last where it computed
    torch.testing.assert_close(outs[0][0], outs[1][0], rtol=1e-4, atol=1e-5)
    assert len(outs[0][1]) == len(outs[2][1]) > 0
    for g_fast, g_plain, g_exact in zip(*(o[1] for o in outs)):
        err_fast, err_plain = (g_fast - g_exact).abs().max(), (g_plain - g_exact).abs().max()
        assert err_fast <= 2 * err_plain + 1e-5 * g_exact.abs().max() + 1e-9

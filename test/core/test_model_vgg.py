"""model.vgg: the VGG-19 trunk's torchvision layout and state-dict loading."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

from airloop_core.model import DescriptorNet

# torchvision vgg19().features: conv at these indices, ReLU right after each, pools between blocks
TV_CONV = [0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34]


TV_POOL = [4, 9, 18, 27]


def _vgg_features(m: DescriptorNet) -> dict[int, nn.Module]:
    out = {}
    for stage in m.stages:
        for name, mod in stage.named_children():
            out[int(name)] = mod
    return out


def test_vgg19_without_weights_warns_and_has_torchvision_layout():
    with pytest.warns(UserWarning, match="UNTRAINED"):
        m = DescriptorNet("vgg19", freeze_stages=5)
    layers = _vgg_features(m)
    assert sorted(layers) == list(range(36))  # last max-pool (36) dropped
    assert [i for i, l in layers.items() if isinstance(l, nn.Conv2d)] == TV_CONV
    assert [i for i, l in layers.items() if isinstance(l, nn.MaxPool2d)] == TV_POOL
    assert all(isinstance(layers[i + 1], nn.ReLU) for i in TV_CONV)
    assert layers[34].out_channels == 512
    assert len(m.stages) == 5 and m.backbone_channels == 512
    assert m.trunk_output_shape() == (512, 7, 10)  # stride 16 on 120 x 160 (pool floors 15 -> 7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DescriptorNet("vgg19", weights=False)  # deliberate random init: silent


def test_vgg19_loads_torchvision_style_state_dict_exactly(tmp_path):
    torch.manual_seed(5)
    src = DescriptorNet("vgg19", weights=False)
    layers = _vgg_features(src)
    tv = {}
    for i in TV_CONV:
        tv[f"features.{i}.weight"] = layers[i].weight.detach().clone()
        tv[f"features.{i}.bias"] = layers[i].bias.detach().clone() + 0.01 * i  # nonzero, distinct biases
    tv["classifier.0.weight"] = torch.zeros(4, 7)  # a whole-model file's classifier is ignored
    p = tmp_path / "vgg19_tv.pth"
    torch.save(tv, p)
    torch.manual_seed(6)
    dst = DescriptorNet("vgg19", weights=p)
    got = _vgg_features(dst)
    for i in TV_CONV:
        assert torch.equal(got[i].weight, tv[f"features.{i}.weight"]), i
        assert torch.equal(got[i].bias, tv[f"features.{i}.bias"]), i
    # features-only keys (no "features." prefix) load the same way
    bare = {k.removeprefix("features."): v for k, v in tv.items() if k.startswith("features.")}
    bare["34.bias"] = torch.zeros(512)
    p2 = tmp_path / "vgg19_bare.pth"
    torch.save(bare, p2)
    assert torch.equal(_vgg_features(DescriptorNet("vgg19", weights=p2))[34].bias, torch.zeros(512))
    # a shape mismatch names the key
    bare["0.weight"] = torch.zeros(64, 1, 3, 3)
    torch.save(bare, p2)
    with pytest.raises(ValueError, match="0.weight"):
        DescriptorNet("vgg19", weights=p2)

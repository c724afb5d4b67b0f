"""Descriptor network: shapes, GeM maths, trunk/head split, freezing, weights, frame conversion."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from airloop_core.model import BACKBONES, DescriptorNet, GeM, build_model, frames_to_tensor, gem
from airloop_core.model.efficientnet import packaged_weights_path

SIZE = (120, 160)


def _rand_images(b: int, seed: int = 0, size=SIZE) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, *size, generator=g)


def _read_rgb(path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, f"cannot read {path}"
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def lite_pretrained() -> DescriptorNet:
    torch.manual_seed(0)
    return DescriptorNet("efficientnet_lite0").eval()


# ------------------------------------------------------------------ registry / shapes
def test_registry_names():
    assert set(BACKBONES) == {"tiny", "efficientnet_lite0", "vgg19"}


@pytest.mark.parametrize("dim", [64, 1024])
def test_tiny_output_shape_and_unit_norm(dim):
    torch.manual_seed(0)
    m = DescriptorNet("tiny", dim=dim).eval()
    with torch.no_grad():
        y = m(_rand_images(3))
    assert y.shape == (3, dim)
    assert y.dtype == torch.float32
    np.testing.assert_allclose(y.norm(dim=1).numpy(), np.ones(3), atol=1e-5)


def test_efficientnet_output_shape_and_unit_norm(lite_pretrained):
    with torch.no_grad():
        y = lite_pretrained(_rand_images(2))
    assert y.shape == (2, 1024)
    np.testing.assert_allclose(y.norm(dim=1).numpy(), np.ones(2), atol=1e-5)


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


# ------------------------------------------------------------------------------ GeM
def test_gem_matches_hand_computation():
    # channel 0: 1, 2, 3, 4 -> mean of cubes (1 + 8 + 27 + 64) / 4 = 25 -> 25^(1/3)
    # channel 1: 0, -1, 2, 2 -> the two non-positive values clamp to eps:
    #            (2 eps^3 + 8 + 8) / 4 = 4 (+ negligible) -> 4^(1/3)
    x = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]], [[0.0, -1.0], [2.0, 2.0]]]], dtype=torch.float64)
    out = gem(x, p=3.0, eps=1e-6)
    assert out.shape == (1, 2)
    assert out[0, 0].item() == pytest.approx(25.0 ** (1 / 3), rel=1e-12)
    assert out[0, 1].item() == pytest.approx(4.0 ** (1 / 3), rel=1e-9)
    assert GeM()(x.float())[0, 0].item() == pytest.approx(2.9240177, rel=1e-6)
    # p = 1 is the plain mean of the (clamped) values
    assert gem(x, p=1.0)[0, 0].item() == pytest.approx(2.5)


def test_gem_gradient_finite_at_zero_features():
    x = torch.zeros(1, 4, 3, 3, requires_grad=True)
    gem(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_gem_rejects_bad_input():
    with pytest.raises(ValueError, match="B, C, H, W"):
        gem(torch.rand(2, 3))
    with pytest.raises(ValueError, match="p must be"):
        GeM(p=0)


# ----------------------------------------------------------------------- trunk / head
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


def test_forward_equals_head_of_trunk_efficientnet(lite_pretrained):
    torch.manual_seed(0)  # same seed as the fixture -> same random MLP head
    m = DescriptorNet("efficientnet_lite0", freeze_stages=4).eval()
    x = _rand_images(2, seed=3)
    with torch.no_grad():
        torch.testing.assert_close(m(x), m.head(m.trunk(x)), rtol=0, atol=0)
        # freezing changes nothing about the function itself (same weights, eval mode)
        torch.testing.assert_close(m(x), lite_pretrained(x), rtol=1e-5, atol=1e-6)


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


# ---------------------------------------------------------------------------- freezing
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


def test_freezing_efficientnet_stage_boundaries():
    m = DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=3)
    assert m.stage_names == ["stem", "blocks1", "blocks2", "blocks3", "blocks4", "blocks5", "blocks6",
                             "blocks7", "head_conv"]
    # block counts per group of EfficientNet-Lite0: 1, 2, 2, 3, 3, 4, 1
    assert [len(s) for s in m.stages[1:8]] == [1, 2, 2, 3, 3, 4, 1]
    frozen = [n for n, p in m.named_parameters() if not p.requires_grad]
    assert frozen and all(n.split(".")[1] in {"0", "1", "2"} for n in frozen)
    assert all(p.requires_grad for n, p in m.named_parameters() if n.split(".")[1] not in {"0", "1", "2"})
    x = _rand_images(1)
    assert not m.trunk(x).requires_grad
    assert m(x).requires_grad
    with pytest.raises(ValueError, match="freeze_stages"):
        DescriptorNet("efficientnet_lite0", weights=False, freeze_stages=10)
    with pytest.raises(ValueError, match="freeze_stages"):
        DescriptorNet("tiny", freeze_stages=-1)


# --------------------------------------------------------------------- config / factory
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


# ------------------------------------------------------------------------ efficientnet
def test_efficientnet_loads_packaged_imagenet_weights(lite_pretrained):
    sd = torch.load(packaged_weights_path(), map_location="cpu", weights_only=True)
    ms = lite_pretrained.stages
    torch.testing.assert_close(ms[0][0].weight, sd["_conv_stem.weight"], rtol=0, atol=0)
    torch.testing.assert_close(ms[0][1].running_var, sd["_bn0.running_var"], rtol=0, atol=0)
    # last block of group 6 is _blocks.14; group 7's only block is _blocks.15
    torch.testing.assert_close(ms[6][3]._depthwise_conv.weight, sd["_blocks.14._depthwise_conv.weight"],
                               rtol=0, atol=0)
    torch.testing.assert_close(ms[7][0]._project_conv.weight, sd["_blocks.15._project_conv.weight"],
                               rtol=0, atol=0)
    torch.testing.assert_close(ms[8][0].weight, sd["_conv_head.weight"], rtol=0, atol=0)
    assert lite_pretrained.backbone_channels == 1280


def test_efficientnet_weights_override_path(tmp_path):
    sd = torch.load(packaged_weights_path(), map_location="cpu", weights_only=True)
    del sd["_fc.weight"], sd["_fc.bias"]  # a trunk-only file is accepted
    sd["_conv_stem.weight"] = torch.full_like(sd["_conv_stem.weight"], 0.25)
    p = tmp_path / "lite0.pth"
    torch.save(sd, p)
    m = DescriptorNet("efficientnet_lite0", weights=p)
    assert torch.all(m.stages[0][0].weight == 0.25)
    torch.testing.assert_close(m.stages[8][0].weight, sd["_conv_head.weight"], rtol=0, atol=0)
    del sd["_bn1.bias"]
    torch.save(sd, p)
    with pytest.raises(ValueError, match="_bn1.bias"):
        DescriptorNet("efficientnet_lite0", weights=p)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        DescriptorNet("efficientnet_lite0", weights=tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="junk.pth"):
        DescriptorNet("efficientnet_lite0", weights=tmp_path / "junk.pth")


def test_efficientnet_distinguishes_two_real_images(lite_pretrained, shared_data):
    a = _read_rgb(shared_data / "corridor" / "ref" / "0000000.jpg")
    b = _read_rgb(shared_data / "corridor" / "ref" / "0000080.jpg")
    with torch.no_grad():
        d = lite_pretrained(frames_to_tensor(np.stack([a, b]), SIZE))
    assert torch.isfinite(d).all()
    cos = float(d[0] @ d[1])
    assert cos < 0.99, f"two different corridor places got near-identical descriptors (cos {cos})"
    assert (d[0] - d[1]).abs().max() > 1e-3


def test_pretrained_ranks_real_corridor_matches_better_than_random(lite_pretrained, shared_data):
    root = shared_data / "corridor"
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)
    matches = {int(q): set(int(r) for r in refs) for q, refs in gt}
    queries = list(range(5, 111, 13))  # 9 queries spread along the corridor
    triples = []  # (query, matching ref, non-matching ref)
    for q in queries:
        assert q in matches[q]
        for off in (37, 74):
            neg = (q + off) % 111
            assert neg not in matches[q]
            triples.append((q, q, neg))
    q_ids = sorted({t[0] for t in triples})
    r_ids = sorted({t[1] for t in triples} | {t[2] for t in triples})
    qi = {v: i for i, v in enumerate(q_ids)}
    ri = {v: i for i, v in enumerate(r_ids)}
    q_img = np.stack([_read_rgb(root / "query" / f"{i:07d}.jpg") for i in q_ids])
    r_img = np.stack([_read_rgb(root / "ref" / f"{i:07d}.jpg") for i in r_ids])

    def wins(model: DescriptorNet) -> int:
        with torch.no_grad():
            dq = model(frames_to_tensor(q_img, SIZE))
            dr = model(frames_to_tensor(r_img, SIZE))
        s = (dq @ dr.T).numpy()
        return sum(int(s[qi[q], ri[p]] > s[qi[q], ri[n]]) for q, p, n in triples)

    torch.manual_seed(0)
    random_net = DescriptorNet("efficientnet_lite0", weights=False).eval()
    w_pre, w_rand = wins(lite_pretrained), wins(random_net)
    assert w_pre > w_rand, (w_pre, w_rand)
    assert w_pre >= 0.75 * len(triples), (w_pre, len(triples))


# ------------------------------------------------------------------------------ vgg19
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


# ---------------------------------------------------------------------- frames_to_tensor
def test_frames_to_tensor_values_channels_and_shape():
    f = np.zeros((2, 3, 4, 3), np.uint8)
    f[0, :, :, 0] = 255
    f[1, :, :, 2] = 51
    t = frames_to_tensor(f, (3, 4))
    assert t.shape == (2, 3, 3, 4) and t.dtype == torch.float32 and t.is_contiguous()
    assert torch.all(t[0, 0] == 1.0) and torch.all(t[0, 1:] == 0.0)
    assert torch.allclose(t[1, 2], torch.full((3, 4), 0.2)) and torch.all(t[1, :2] == 0.0)
    single = frames_to_tensor(f[0], (3, 4))
    assert single.shape == (1, 3, 3, 4)
    torch.testing.assert_close(single[0], t[0])


def test_frames_to_tensor_resizes_with_area_averaging():
    # 4x4 of 2x2 constant blocks -> 2x2: INTER_AREA gives each block's value exactly
    f = np.zeros((4, 4, 3), np.uint8)
    f[:2, :2], f[:2, 2:], f[2:, :2], f[2:, 2:] = 10, 20, 30, 40
    t = frames_to_tensor(f, (2, 2))
    expected = torch.tensor([[10.0, 20.0], [30.0, 40.0]]) / 255
    for c in range(3):
        torch.testing.assert_close(t[0, c], expected)
    # pixel-area mean of a 2x2 block of 0 and 255 (two each) -> 127.5 -> rounds to 128
    g = np.zeros((2, 2, 3), np.uint8)
    g[0, :] = 255
    assert frames_to_tensor(g, (1, 1))[0, 0, 0, 0].item() == pytest.approx(128 / 255)


def test_frames_to_tensor_non_contiguous_and_grayscale():
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, size=(2, 12, 16, 3), dtype=np.uint8)
    view = big[:, ::2, ::2]
    assert not view.flags.c_contiguous
    torch.testing.assert_close(frames_to_tensor(view, (6, 8)), frames_to_tensor(view.copy(), (6, 8)))
    gray = rng.integers(0, 256, size=(6, 8), dtype=np.uint8)
    t = frames_to_tensor(gray, (6, 8))
    assert t.shape == (1, 3, 6, 8)
    for c in range(3):
        torch.testing.assert_close(t[0, c], torch.from_numpy(gray).float() / 255)
    torch.testing.assert_close(frames_to_tensor(gray[..., None], (6, 8)), t)


@pytest.mark.parametrize(
    "frames, match",
    [
        (np.zeros((4, 4, 3), np.float32), "uint8"),
        (np.zeros((4,), np.uint8), "ndim 1"),
        (np.zeros((1, 1, 4, 4, 3), np.uint8), "ndim 5"),
        (np.zeros((4, 4, 4), np.uint8), "channels"),
        (np.zeros((2, 4, 4, 2), np.uint8), "channels"),
        (np.zeros((0, 4, 4, 3), np.uint8), "zero-size"),
        (np.zeros((4, 0, 3), np.uint8), "zero-size"),
    ],
)
def test_frames_to_tensor_errors(frames, match):
    with pytest.raises(ValueError, match=match):
        frames_to_tensor(frames, (4, 4))


def test_frames_to_tensor_bad_arguments():
    with pytest.raises(TypeError, match="numpy"):
        frames_to_tensor([[0, 1]], (4, 4))
    with pytest.raises(ValueError, match="input_size"):
        frames_to_tensor(np.zeros((4, 4, 3), np.uint8), (0, 4))
    with pytest.raises(ValueError, match="input_size"):
        frames_to_tensor(np.zeros((4, 4, 3), np.uint8), 4)


def test_preprocess_uses_model_input_size():
    m = DescriptorNet("tiny", input_size=(30, 40))
    t = m.preprocess(np.full((60, 80, 3), 255, np.uint8))
    assert t.shape == (1, 3, 30, 40) and math.isclose(float(t.min()), 1.0)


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

"""model.efficientnet: shapes, trunk/head split, stage freezing, the packaged ImageNet weights on real images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from airloop_core.model import DescriptorNet, frames_to_tensor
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


def test_efficientnet_output_shape_and_unit_norm(lite_pretrained):
    with torch.no_grad():
        y = lite_pretrained(_rand_images(2))
    assert y.shape == (2, 1024)
    np.testing.assert_allclose(y.norm(dim=1).numpy(), np.ones(2), atol=1e-5)


def test_forward_equals_head_of_trunk_efficientnet(lite_pretrained):
    torch.manual_seed(0)  # same seed as the fixture -> same random MLP head
    m = DescriptorNet("efficientnet_lite0", freeze_stages=4).eval()
    x = _rand_images(2, seed=3)
    with torch.no_grad():
        torch.testing.assert_close(m(x), m.head(m.trunk(x)), rtol=0, atol=0)
        # freezing changes nothing about the function itself (same weights, eval mode)
        torch.testing.assert_close(m(x), lite_pretrained(x), rtol=1e-5, atol=1e-6)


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

"""embed_frames: the one rule for descriptors of uint8 frames with a given model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameOffsetLabeler
from airloop_core.model import build_model, frames_to_tensor
from airloop_core.model.embed import embed_frames, embed_trunk_features, trunk_features

CFG = dict(backbone="tiny", dim=32, input_size=(24, 32), weights=False)


def frames(n, seed=0, hw=(48, 64)):
    return np.random.default_rng(seed).integers(0, 256, (n, *hw, 3), dtype=np.uint8)


def test_matches_the_model_on_resized_frames_in_any_batching():
    torch.manual_seed(0)
    net = build_model(**CFG).eval()
    x = frames(5)
    with torch.no_grad():
        expect = net(frames_to_tensor(x, (24, 32))).numpy()
    out = embed_frames(net, x)
    assert out.dtype == np.float32 and out.shape == (5, 32)
    np.testing.assert_allclose(out, expect, atol=1e-6)
    np.testing.assert_allclose(embed_frames(net, x, batch_size=2), expect, atol=1e-5)
    np.testing.assert_allclose(embed_frames(net, x[0]), expect[:1], atol=1e-6)  # one (H, W, 3) frame
    assert net.training is False  # the model is run as it is


def test_learner_embed_gives_the_same_descriptors():
    lrn = LifelongLearner(CFG, method="finetune", labeler=FrameOffsetLabeler(), min_frames=4)
    snap, _ = lrn.snapshot_model()
    x = frames(3, seed=1)
    np.testing.assert_allclose(lrn.embed(x, model=snap), embed_frames(snap, x), atol=1e-6)
    np.testing.assert_allclose(lrn.embed(x), embed_frames(snap, x), atol=1e-6)


def test_bad_input_is_named():
    net = build_model(**CFG).eval()
    with pytest.raises(ValueError, match="batch_size"):
        embed_frames(net, frames(1), batch_size=0)
    with pytest.raises(ValueError, match="uint8"):
        embed_frames(net, frames(1).astype(np.float32))
    with pytest.raises(TypeError, match="input_size"):
        embed_frames(torch.nn.Linear(3, 3), frames(1))


# ------------------------------------------------------------------ the split form (frozen stages)
def test_trunk_then_head_is_the_descriptor_up_to_the_float16_trunk_output():
    torch.manual_seed(0)
    net = build_model(**CFG, freeze_stages=2).eval()
    x = frames(4, seed=2)
    feats = trunk_features(net, x)
    assert feats.dtype == np.float16 and feats.shape == (4, *net.trunk_output_shape())
    with torch.no_grad():
        exact = net.head(net.trunk(frames_to_tensor(x, (24, 32))).half().float()).numpy()
    out = embed_trunk_features(net, feats)
    assert out.dtype == np.float32 and out.shape == (4, 32)
    np.testing.assert_allclose(out, exact, atol=1e-6)  # the head of the rounded trunk output
    np.testing.assert_allclose(out, embed_frames(net, x), atol=5e-3)  # and the float32 pass, up to it
    # the trunk is the frozen stages only: a trained head changes descriptors, not features
    with torch.no_grad():
        net.mlp[0].weight.mul_(-1.0)
    np.testing.assert_array_equal(trunk_features(net, x), feats)
    assert not np.allclose(embed_trunk_features(net, feats), out, atol=1e-3)


def test_split_form_bad_input_is_named():
    whole = build_model(**CFG).eval()  # freeze_stages 0: no trunk worth caching
    with pytest.raises(ValueError, match="freeze_stages"):
        trunk_features(whole, frames(1))
    with pytest.raises(TypeError, match="trunk"):
        trunk_features(torch.nn.Linear(3, 3), frames(1))
    net = build_model(**CFG, freeze_stages=2).eval()
    good = trunk_features(net, frames(1))
    with pytest.raises(ValueError, match=r"do not fit this model"):
        embed_trunk_features(net, good[:, :, :-1])
    with pytest.raises(ValueError, match=r"\(B, C, h, w\)"):
        embed_trunk_features(net, good[0])
    with pytest.raises(ValueError, match="float"):
        embed_trunk_features(net, good.astype(np.int32))

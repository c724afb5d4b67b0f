"""embed_frames: the one rule for descriptors of uint8 frames with a given model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameOffsetLabeler
from airloop_core.model import build_model, frames_to_tensor
from airloop_core.model.embed import embed_frames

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

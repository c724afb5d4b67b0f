"""BatchNorm handling (bn_mode 'train' | 'frozen') of DescriptorNet and LifelongLearner."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from airloop_bench.cli import _parser, build_config
from airloop_bench.config import BenchConfig
from airloop_core.checkpoint import load_checkpoint
from airloop_core.learner import LifelongLearner
from airloop_core.memory import FrameMeta, FrameOffsetLabeler
from airloop_core.model import build_model

SIZE = (32, 40)
TINY = {"backbone": "tiny", "dim": 32, "input_size": SIZE}


def _learner(method="finetune", **kw):
    kw.setdefault("labeler", FrameOffsetLabeler(pos_offset=3, neg_offset=20))
    kw.setdefault("min_frames", 8)
    kw.setdefault("lr", 0.05)
    return LifelongLearner(dict(kw.pop("model_cfg", TINY)), method=method, **kw)


def _push_places(learner, seed, n_places=4, per_place=6):
    """Frames of distinct places (colour + stripes + noise); index = 100 * place + k."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:40, 0:48]
    i = 0
    for p in range(n_places):
        colour = rng.uniform(40, 215, size=3)
        freq, angle = rng.uniform(0.2, 0.8), rng.uniform(0, np.pi)
        pattern = 40 * np.sin(freq * (xx * np.cos(angle) + yy * np.sin(angle)))
        for k in range(per_place):
            img = colour[None, None, :] + pattern[..., None] + rng.normal(0, 12, size=(40, 48, 3))
            learner.push(np.clip(img, 0, 255).astype(np.uint8),
                         FrameMeta(id=i, stamp=float(i), env="a", index=100 * p + k))
            i += 1


def _bn_buffers(model):
    return {f"{n}.{b}": t.detach().clone() for n, m in model.named_modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm)
            for b, t in m.named_buffers(recurse=False)}


def _bn_affine(model):
    return {f"{n}.{p}": t.detach().clone() for n, m in model.named_modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm)
            for p, t in m.named_parameters(recurse=False)}


def _train(learner, steps=5):
    _push_places(learner, seed=1)
    done = sum(learner.step() is not None for _ in range(steps))
    assert done == steps


# --------------------------------------------------------------------------- model
def test_model_frozen_keeps_every_batchnorm_in_eval():
    m = build_model(**TINY, weights=False, bn_mode="frozen")
    bns = [x for x in m.modules() if isinstance(x, nn.modules.batchnorm._BatchNorm)]
    assert len(bns) == 4                               # tiny: one BN per stage
    m.train()
    assert m.training and not any(b.training for b in bns)
    assert all(x.training for x in m.modules() if not isinstance(x, nn.modules.batchnorm._BatchNorm))
    m.set_bn_mode("train")                             # keeps train mode, BN back to batch stats
    assert m.training and all(b.training for b in bns)
    m.eval()
    m.set_bn_mode("frozen")
    assert not m.training                              # switching never flips eval -> train
    with pytest.raises(ValueError, match="bn_mode"):
        m.set_bn_mode("eval")
    with pytest.raises(ValueError, match="bn_mode"):
        build_model(**TINY, weights=False, bn_mode="off")
    assert "bn_mode" not in m.config                   # not architecture: checkpoints compare config


def test_frozen_forward_uses_running_stats_in_train_mode():
    """Frozen: a train-mode forward equals the eval-mode one (batch statistics unused)."""
    m = build_model(**TINY, weights=False, bn_mode="frozen")
    x = torch.rand(6, 3, *SIZE)
    m.eval()
    ref = m(x)
    m.train()
    assert torch.allclose(m(x), ref, atol=1e-6)
    m.set_bn_mode("train")
    assert not torch.allclose(m(x), ref, atol=1e-3)    # batch stats of 6 images differ from (0, 1)


# --------------------------------------------------------------------------- learner
def test_frozen_steps_never_change_running_stats_but_train_affine():
    lrn = _learner(bn_mode="frozen")
    assert lrn.bn_mode == "frozen" and lrn.model.bn_mode == "frozen"
    stats0, affine0 = _bn_buffers(lrn.model), _bn_affine(lrn.model)
    assert any(k.endswith("running_mean") for k in stats0)
    _train(lrn)
    stats1, affine1 = _bn_buffers(lrn.model), _bn_affine(lrn.model)
    for k, v in stats0.items():
        assert torch.equal(v, stats1[k]), f"{k} changed in bn_mode='frozen'"
    # The affine parameters are still trained (they get gradients through eval-mode BN).
    assert any(not torch.equal(v, affine1[k]) for k, v in affine0.items())


def test_train_mode_steps_do_change_running_stats():
    """Contrast for the test above: the default updates the running statistics."""
    lrn = _learner()
    assert lrn.bn_mode == "train"
    stats0 = _bn_buffers(lrn.model)
    _train(lrn)
    stats1 = _bn_buffers(lrn.model)
    assert not torch.equal(stats0["stages.0.1.running_mean"], stats1["stages.0.1.running_mean"])
    assert int(stats1["stages.0.1.num_batches_tracked"]) == int(stats0["stages.0.1.num_batches_tracked"]) + 5


def test_bn_mode_from_model_cfg_and_conflicts():
    lrn = _learner(model_cfg=dict(TINY, bn_mode="frozen"))
    assert lrn.bn_mode == "frozen" and lrn.model.bn_mode == "frozen"
    assert "bn_mode" not in lrn.model_cfg and lrn.config["bn_mode"] == "frozen"
    with pytest.raises(ValueError, match="bn_mode"):
        _learner(model_cfg=dict(TINY, bn_mode="frozen"), bn_mode="train")
    with pytest.raises(ValueError, match="bn_mode"):
        _learner(bn_mode="sometimes")


def test_checkpoint_keeps_bn_mode(tmp_path):
    lrn = _learner(bn_mode="frozen")
    _train(lrn, steps=2)
    path = tmp_path / "l.ckpt"
    lrn.save(path, include_memory=True)
    back = LifelongLearner.load(path)
    assert back.bn_mode == "frozen" and back.model.bn_mode == "frozen"
    stats = _bn_buffers(back.model)
    assert back.step() is not None
    assert all(torch.equal(v, _bn_buffers(back.model)[k]) for k, v in stats.items())
    # loading the state into a default learner takes the mode from the checkpoint
    other = _learner()
    other.load_state_dict(load_checkpoint(path))
    assert other.bn_mode == "frozen" and other.model.bn_mode == "frozen"
    other.model.train()
    assert not any(m.training for m in other.model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm))


def test_old_checkpoint_without_bn_mode_loads_as_train():
    src = _learner(bn_mode="frozen")
    state = src.state_dict()
    del state["config"]["bn_mode"]                     # a checkpoint written before the option
    dst = _learner(bn_mode="frozen")
    dst.load_state_dict(state)
    assert dst.bn_mode == "train" and dst.model.bn_mode == "train"


# --------------------------------------------------------------------------- bench pass-through
def test_bench_flag_reaches_model_cfg_and_fingerprint():
    cfg, _ = build_config(_parser().parse_args(["run", "--out", "x", "--synth", "0", "--bn-mode", "frozen"]))
    assert cfg.bn_mode == "frozen" and cfg.model_cfg()["bn_mode"] == "frozen"
    default = BenchConfig(synth=0)
    assert default.fingerprint("finetune", 1000) != cfg.fingerprint("finetune", 1000)
    with pytest.raises(ValueError, match="bn_mode"):
        BenchConfig(synth=0, bn_mode="eval").validate()

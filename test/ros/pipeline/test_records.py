"""Shared records: the sidecar file name and embedding with a snapshot."""

from __future__ import annotations

import numpy as np

from airloop_core.model import build_model
from airloop_core.model.embed import embed_frames
from airloop_ros.pipeline.records import Snapshot, embed_snapshot, sidecar_path


def test_sidecar_sits_beside_the_state_file():
    assert sidecar_path("/tmp/run/state.ckpt") == "/tmp/run/state.ckpt.keyframes.npz"


def test_embed_snapshot_is_embed_frames_with_the_snapshot_model():
    net = build_model(backbone="tiny", dim=16, input_size=(12, 16), weights=False).eval()
    frames = np.random.default_rng(0).integers(0, 256, (3, 24, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(embed_snapshot(Snapshot(4, net), frames), embed_frames(net, frames))

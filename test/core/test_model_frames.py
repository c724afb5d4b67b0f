"""model.frames.frames_to_tensor: values, channels, resizing, layouts and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from airloop_core.model import frames_to_tensor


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

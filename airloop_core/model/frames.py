"""uint8 RGB frames -> the float image tensor the descriptor network takes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def check_input_size(input_size: Sequence[int]) -> tuple[int, int]:
    """(H, W) as a tuple of two positive ints; ValueError otherwise."""
    try:
        h, w = input_size
    except (TypeError, ValueError):
        raise ValueError(f"input_size must be (height, width), got {input_size!r}") from None
    for name, v in (("height", h), ("width", w)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"input_size {name} must be a positive int, got {v!r}")
    return int(h), int(w)


def frames_to_tensor(frames: np.ndarray, input_size: Sequence[int]) -> torch.Tensor:
    """uint8 frames -> float32 tensor (B, 3, h, w) in [0, 1], value = pixel / 255.

    Accepted layouts: (H, W, 3) one RGB frame, (B, H, W, 3) a batch, and for
    grayscale (H, W) one frame or (..., 1) a last axis of 1: the gray plane is
    copied into all three channels. A 3-D array must end in 3 or 1 channels (a
    bare (B, H, W) stack is refused, as it cannot be told from (H, W, C)).
    Frames whose (H, W) differs from ``input_size`` = (h, w) are resized with
    cv2.INTER_AREA (pixel-area averaging, alias-free when shrinking).
    Non-contiguous views are fine.
    """
    h, w = check_input_size(input_size)
    if not isinstance(frames, np.ndarray):
        raise TypeError(f"frames must be a numpy array, got {type(frames).__name__}")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 RGB, got dtype {frames.dtype}")
    if frames.ndim == 2:
        frames = frames[None, :, :, None]
    elif frames.ndim == 3:
        frames = frames[None]
    elif frames.ndim != 4:
        raise ValueError(
            f"frames must be (H, W, 3), (B, H, W, 3) or grayscale (H, W), got ndim {frames.ndim} "
            f"shape {frames.shape}"
        )
    b, fh, fw, c = frames.shape
    if c not in (1, 3):
        raise ValueError(f"frames must have 3 (RGB) or 1 (gray) channels in the last axis, got {c} "
                         f"(shape {frames.shape})")
    if b == 0 or fh == 0 or fw == 0:
        raise ValueError(f"frames have a zero-size dimension: (B, H, W, C) = {frames.shape}")
    if c == 1:
        frames = np.repeat(frames, 3, axis=3)
    if (fh, fw) != (h, w):
        # imported here: a learner that stores trunk features never resizes, and its process is spared OpenCV
        import cv2

        out = np.empty((b, h, w, 3), dtype=np.uint8)
        for i in range(b):
            out[i] = cv2.resize(np.ascontiguousarray(frames[i]), (w, h), interpolation=cv2.INTER_AREA)
        frames = out
    else:
        frames = np.ascontiguousarray(frames)
    t = torch.from_numpy(frames).permute(0, 3, 1, 2).to(torch.float32).contiguous()
    return t.div_(255.0)

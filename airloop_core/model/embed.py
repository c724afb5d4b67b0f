"""Descriptors of uint8 frames with a given descriptor network: the one embedding rule.

Used by :meth:`airloop_core.learner.LifelongLearner.embed` and by the node's
engine (query keyframes, re-embedding the database with a model snapshot), so
a descriptor computed anywhere is computed the same way: frames go through
:func:`frames_to_tensor` at the model's ``input_size``, the model runs under
``torch.inference_mode`` on its own device, and the result comes back as
float32 numpy.

The model is run as it is: a ``snapshot_model()`` copy is already in eval mode;
a caller embedding with a model that trains elsewhere switches it to eval (and
holds whatever lock guards it) around the call.
"""

from __future__ import annotations

import numpy as np
import torch

from .frames import frames_to_tensor

__all__ = ["embed_frames"]


def embed_frames(model: torch.nn.Module, frames: np.ndarray, batch_size: int | None = None) -> np.ndarray:
    """Descriptors (B, D) float32 of uint8 frames (H, W, 3) or (B, H, W, 3).

    ``model``: a descriptor network with an ``input_size`` (h, w) attribute
    (:class:`DescriptorNet`). ``batch_size``: frames per forward pass (None:
    all in one). Frames are validated and resized by :func:`frames_to_tensor`.
    """
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int)
                                   or batch_size < 1):
        raise ValueError(f"batch_size must be a positive int or None, got {batch_size!r}")
    input_size = getattr(model, "input_size", None)
    if input_size is None:
        raise TypeError(f"model {type(model).__name__} has no input_size: embed_frames needs a descriptor network")
    x = frames_to_tensor(frames, input_size)
    device = next(model.parameters()).device
    n = x.shape[0]
    step = max(n, 1) if batch_size is None else batch_size
    outs = []
    with torch.inference_mode():
        for i in range(0, max(n, 1), step):  # an empty batch still runs once: a (0, D) result
            outs.append(model(x[i:i + step].to(device)).float().cpu())
    return torch.cat(outs).numpy()

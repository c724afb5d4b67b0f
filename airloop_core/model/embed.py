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

The split form, for a model with frozen stages (``freeze_stages > 0``):
:func:`trunk_features` is the frozen stages' output as float16 (what the
learner's memory stores with ``store='features'``, and the node's trunk
cache), :func:`embed_trunk_features` the descriptor of such features. Their
composition is the descriptor of a node that caches trunk outputs; it differs
from :func:`embed_frames` only by the float16 rounding in between. The trunk
never changes while the model trains, so features computed once serve every
later model version of the same trunk.
"""

from __future__ import annotations

import numpy as np
import torch

from .frames import frames_to_tensor

__all__ = ["embed_frames", "embed_trunk_features", "trunk_features"]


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


def _check_split(model: torch.nn.Module) -> None:
    if getattr(model, "input_size", None) is None or not callable(getattr(model, "trunk", None)):
        raise TypeError(f"model {type(model).__name__} has no trunk/input_size: the split form needs a descriptor network")
    if not getattr(model, "freeze_stages", 0):
        raise ValueError("trunk features need a model with frozen stages (freeze_stages > 0): "
                         "without them the trunk is only the input normalisation")


def trunk_features(model: torch.nn.Module, frames: np.ndarray) -> np.ndarray:
    """The frozen stages' output (B, C, h, w) float16 for uint8 frames (H, W, 3) or (B, H, W, 3)."""
    _check_split(model)
    x = frames_to_tensor(frames, model.input_size)
    with torch.inference_mode():
        return model.trunk(x.to(model.device)).to(torch.float16).cpu().numpy()


def embed_trunk_features(model: torch.nn.Module, features: np.ndarray) -> np.ndarray:
    """Descriptors (B, D) float32 of trunk features (B, C, h, w) (as :func:`trunk_features` gives)."""
    _check_split(model)
    f = np.asarray(features)
    if f.ndim != 4 or f.shape[0] == 0 or not np.issubdtype(f.dtype, np.floating):
        raise ValueError(f"trunk features must be a non-empty float array (B, C, h, w), got "
                         f"{f.dtype} {tuple(f.shape)}")
    want = tuple(model.trunk_output_shape())
    if tuple(f.shape[1:]) != want:
        raise ValueError(f"trunk features of shape {tuple(f.shape[1:])} do not fit this model, whose trunk "
                         f"gives {want}")
    with torch.inference_mode():
        t = torch.from_numpy(np.ascontiguousarray(f)).to(device=model.device, dtype=torch.float32)
        return model.head(t).float().cpu().numpy()

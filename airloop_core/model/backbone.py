"""What every backbone builder returns, and strict loading of weight files.

A backbone is a list of *stages* (nn.Modules applied in order). Stages are the
unit of freezing: ``freeze_stages=N`` freezes the first N of them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import torch
from torch import nn

# None: the backbone's default (packaged ImageNet weights where there are any);
# False: deliberately random initialisation, no warning; a path: a state dict file.
WeightsArg = Union[None, bool, str, os.PathLike]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class Backbone:
    """Built backbone: ``stages`` applied in order give a (B, out_channels, H/stride, W/stride) map.

    ``mean``/``std`` (RGB, for inputs in [0, 1]) are the input normalisation the
    backbone's pretrained weights were trained with; DescriptorNet applies them
    when ``imagenet_norm`` is on.
    """

    stages: list[nn.Module]
    stage_names: list[str]
    out_channels: int
    stride: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    pretrained: bool = False

    def __post_init__(self) -> None:
        if len(self.stages) != len(self.stage_names) or not self.stages:
            raise ValueError(
                f"backbone needs one name per stage, got {len(self.stages)} stages "
                f"and {len(self.stage_names)} names"
            )


def check_weights_arg(weights: WeightsArg) -> None:
    """TypeError unless weights is None, False or a path."""
    if weights is None or weights is False:
        return
    if isinstance(weights, (str, os.PathLike)):
        return
    raise TypeError(
        f"weights must be None (default weights), False (random init) or a file path, got {weights!r}"
    )


def load_state_dict_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a plain ``{name: tensor}`` state dict from disk onto the CPU (no pickle code execution)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"weights file not found: {p}")
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated / not a torch file / disallowed pickle content
        raise ValueError(f"weights file {p} is not a readable torch state dict: {e}") from e
    if not isinstance(sd, Mapping):
        raise ValueError(f"weights file {p} holds a {type(sd).__name__}, not a state dict mapping")
    bad = [k for k, v in sd.items() if not isinstance(k, str) or not torch.is_tensor(v)]
    if bad:
        raise ValueError(f"weights file {p}: entries that are not name -> tensor: {bad[:5]}")
    return dict(sd)


def load_exact(module: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``module`` requiring exactly the same keys and shapes.

    Raises ValueError naming missing / unexpected keys or the first shape mismatch,
    so a wrong file never half-loads silently.
    """
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{source}: state dict does not match the architecture; "
            f"missing keys {missing[:6]}{' ...' if len(missing) > 6 else ''}, "
            f"unexpected keys {unexpected[:6]}{' ...' if len(unexpected) > 6 else ''}"
        )
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(
                f"{source}: shape of {k!r} is {tuple(state[k].shape)}, the architecture needs {tuple(v.shape)}"
            )
    module.load_state_dict(state, strict=True)

"""Name -> backbone builder. Each builder takes ``weights`` and returns a ``Backbone``."""

from __future__ import annotations

from collections.abc import Callable

from .backbone import Backbone, WeightsArg
from .efficientnet import build_efficientnet_lite0
from .tiny import build_tiny
from .vgg import build_vgg19

BACKBONES: dict[str, Callable[[WeightsArg], Backbone]] = {
    "efficientnet_lite0": build_efficientnet_lite0,
    "vgg19": build_vgg19,
    "tiny": build_tiny,
}


def get_backbone_builder(name: str) -> Callable[[WeightsArg], Backbone]:
    """The builder registered as ``name``; KeyError listing the known names otherwise."""
    if not isinstance(name, str) or name not in BACKBONES:
        raise KeyError(f"unknown backbone {name!r}; known backbones: {sorted(BACKBONES)}")
    return BACKBONES[name]

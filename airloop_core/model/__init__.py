"""Descriptor network: backbone -> GeM(p=3) -> MLP -> L2-normalised descriptor.

Public API: ``DescriptorNet``, ``build_model``, ``BACKBONES``, ``frames_to_tensor``,
``GeM``/``gem``. See ``descriptor.py`` for the maths and the trunk/head split.
"""

from .backbone import Backbone
from .descriptor import CONFIG_KEYS, HIDDEN_DIM, DescriptorNet, build_model
from .frames import frames_to_tensor
from .gem import GeM, gem
from .registry import BACKBONES, get_backbone_builder

__all__ = [
    "BACKBONES",
    "CONFIG_KEYS",
    "HIDDEN_DIM",
    "Backbone",
    "DescriptorNet",
    "GeM",
    "build_model",
    "frames_to_tensor",
    "gem",
    "get_backbone_builder",
]

"""model.registry: the backbone names."""

from __future__ import annotations

from airloop_core.model import BACKBONES


def test_registry_names():
    assert set(BACKBONES) == {"tiny", "efficientnet_lite0", "vgg19"}

"""A small, fast CNN backbone for tests and quick experiments (no pretrained weights)."""

from __future__ import annotations

from torch import nn

from .backbone import Backbone, WeightsArg, check_weights_arg, load_exact, load_state_dict_file

TINY_CHANNELS = (16, 32, 48, 64)


def build_tiny(weights: WeightsArg = None) -> Backbone:
    """Four stages of Conv3x3(stride 2) + BatchNorm + ReLU: 16-32-48-64 channels, stride 16.

    ``weights``: None/False -> random (Kaiming fan-in) init; a path -> a state dict of the
    ``features`` Sequential (keys ``features.N...`` or ``N...``).
    """
    check_weights_arg(weights)
    layers: list[nn.Module] = []
    stages: list[nn.Module] = []
    c_in = 3
    for c in TINY_CHANNELS:
        stage = [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU()]
        layers += stage
        c_in = c
    features = nn.Sequential(*layers)
    for m in features.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
    if weights is not None and weights is not False:
        sd = load_state_dict_file(weights)
        sd = {k.removeprefix("features."): v for k, v in sd.items()}
        load_exact(features, sd, f"tiny weights {weights}")
    # Slicing a Sequential keeps the original indices as child names.
    for i in range(len(TINY_CHANNELS)):
        stages.append(features[3 * i : 3 * i + 3])
    return Backbone(
        stages=stages,
        stage_names=[f"stage{i + 1}" for i in range(len(TINY_CHANNELS))],
        out_channels=TINY_CHANNELS[-1],
        stride=2 ** len(TINY_CHANNELS),
        pretrained=weights is not None and weights is not False,
    )

"""VGG-19 (no batch norm) feature trunk, laid out like torchvision's ``vgg19().features``.

torchvision is not a dependency: the layer list is built here with the same
module indices (conv at 0, 2, 5, 7, 10, ...; ReLU after each conv; max-pool at
4, 9, 18, 27), so a torchvision-format state dict loads unchanged. The final
max-pool (index 36) is dropped, as in AirLoop: the output is conv5_4 + ReLU,
512 channels, stride 16.
"""

from __future__ import annotations

import warnings

from torch import nn

from .backbone import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    WeightsArg,
    check_weights_arg,
    load_exact,
    load_state_dict_file,
)

# torchvision's configuration "E" (VGG-19) without its last "M".
VGG19_CFG: tuple = (64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M",
                    512, 512, 512, 512, "M", 512, 512, 512, 512)


def vgg19_features() -> nn.Sequential:
    """Randomly initialised VGG-19 conv trunk (Kaiming fan-in, zero bias: unit-scale activations)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in VGG19_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            conv = nn.Conv2d(c_in, v, kernel_size=3, padding=1)
            nn.init.kaiming_normal_(conv.weight, mode="fan_in", nonlinearity="relu")
            nn.init.zeros_(conv.bias)
            # Not in-place: the learner may feed cached trunk features straight into a stage.
            layers += [conv, nn.ReLU()]
            c_in = v
    return nn.Sequential(*layers)


def _torchvision_to_features(sd: dict) -> dict:
    """Keep the ``features`` part of a torchvision VGG state dict, keys without the prefix.

    Accepts a whole-model dict (``features.N.*`` + ``classifier.*``, the classifier
    is ignored) or a features-only dict (``N.*``).
    """
    out = {}
    for k, v in sd.items():
        if k.startswith("classifier."):
            continue
        out[k.removeprefix("features.")] = v
    return out


def build_vgg19(weights: WeightsArg = None) -> Backbone:
    """VGG-19 trunk; stages = the 5 conv blocks (each block's max-pool ends it; block 5 has none).

    ``weights``: a torchvision-format state dict path (ImageNet weights are not
    shipped with this project); None -> random init with a warning; False ->
    random init, silently (e.g. before loading a checkpoint).
    """
    check_weights_arg(weights)
    features = vgg19_features()
    if weights is None:
        warnings.warn(
            "vgg19 backbone is UNTRAINED (random initialisation): no weights path was given "
            "and torchvision's ImageNet weights are not bundled; pass weights=<torchvision "
            "vgg19 state dict> for the paper's pretrained backbone",
            UserWarning,
            stacklevel=3,
        )
    elif weights is not False:
        sd = _torchvision_to_features(load_state_dict_file(weights))
        load_exact(features, sd, f"vgg19 weights {weights}")
    # Block boundaries: right after each max-pool, and the end.
    bounds, start = [], 0
    for i, m in enumerate(features):
        if isinstance(m, nn.MaxPool2d):
            bounds.append((start, i + 1))
            start = i + 1
    bounds.append((start, len(features)))
    stages = [features[a:b] for a, b in bounds]
    return Backbone(
        stages=stages,
        stage_names=[f"conv{i + 1}" for i in range(len(stages))],
        out_channels=512,
        stride=16,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
        pretrained=weights is not None and weights is not False,
    )

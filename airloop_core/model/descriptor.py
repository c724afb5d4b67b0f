"""The AirLoop descriptor network: backbone -> GeM -> 2-layer MLP -> unit vector.

    d(x) = normalize( W2 LeakyReLU( W1 GeM_3( B(N(x)) ) + b1 ) + b2 )

N = input normalisation (optional), B = backbone stages, GeM_3 = generalised
mean with p = 3 over all positions, W1: C -> 1024, W2: 1024 -> dim. The output
is L2-normalised, so cosine similarity is a dot product. (The reference code
returns the raw vector and uses cosine similarity everywhere: same ranking.)

Split for caching: ``trunk`` = normalisation + the frozen stages (run under
no_grad), ``head`` = the remaining stages + GeM + MLP + normalisation, and
``forward(x) == head(trunk(x))``. With ``freeze_stages=0`` the trunk is just the
(parameter-free) input normalisation.

Frozen stages: parameters get ``requires_grad=False`` and the stages are kept in
eval mode even after ``model.train()``, so their BatchNorm layers use (and never
update) their running statistics; a frozen stage is then a fixed function and
its cached outputs stay valid.

BatchNorm handling of the trainable stages (``bn_mode``, not part of ``config``:
it changes how the model is trained, not its architecture or its state dict):

- ``'train'`` (default, standard PyTorch): in ``train()`` mode every BatchNorm
  normalises with the batch's statistics and updates its running mean/var
  (momentum 0.1 per forward pass).
- ``'frozen'``: every BatchNorm of the model stays in eval mode even after
  ``model.train()``: it normalises with its running statistics, which never
  change; its affine weight/bias are still trained. Why: online training on a
  CPU uses 12-image batches of consecutive frames of one environment, whose
  statistics are noisy and environment-specific, and each step drags the
  running statistics (the ones used at inference) towards them. No lifelong
  regulariser covers buffers (they act on parameters), so this drift is
  unprotected "forgetting" that has nothing to do with learning.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import WeightsArg, check_weights_arg
from .frames import check_input_size
from .gem import GeM
from .registry import get_backbone_builder

HIDDEN_DIM = 1024  # reference: Linear(C -> 1024), LeakyReLU, Linear(1024 -> dim)
CONFIG_KEYS = ("backbone", "dim", "input_size", "imagenet_norm", "freeze_stages")
BN_MODES = ("train", "frozen")


def check_bn_mode(mode) -> str:
    """``mode`` if it is one of ``BN_MODES``, else ValueError naming it."""
    if not isinstance(mode, str) or mode not in BN_MODES:
        raise ValueError(f"bn_mode must be one of {BN_MODES}, got {mode!r}")
    return mode


class DescriptorNet(nn.Module):
    """Global image descriptor network.

    Args:
        backbone: a name in ``BACKBONES`` ('efficientnet_lite0', 'vgg19', 'tiny').
        dim: descriptor dimension D.
        input_size: (H, W) frames are resized to by ``frames_to_tensor``.
            ``forward`` itself accepts any size (GeM pools over all positions).
        imagenet_norm: normalise inputs with the mean/std the backbone's pretrained
            weights expect (efficientnet_lite0: inception-style 127/128, its TF training
            scaling; vgg19/tiny: torchvision ImageNet mean/std). The reference code feeds
            raw [0, 1] images and the paper says nothing; False reproduces the reference.
        freeze_stages: freeze the first N backbone stages (0..len(stages)).
        weights: None -> backbone default (efficientnet: packaged ImageNet weights;
            vgg19: random, with a warning; tiny: random); False -> random init without
            warning; a path -> that backbone state dict (see each builder).
        device: torch device for parameters; inputs are moved there.
        bn_mode: 'train' | 'frozen' (module docstring); change it with ``set_bn_mode``.
    """

    def __init__(
        self,
        backbone: str = "efficientnet_lite0",
        dim: int = 1024,
        input_size: Sequence[int] = (120, 160),
        imagenet_norm: bool = True,
        freeze_stages: int = 0,
        weights: WeightsArg = None,
        device: str | torch.device = "cpu",
        bn_mode: str = "train",
    ) -> None:
        super().__init__()
        self.bn_mode = check_bn_mode(bn_mode)
        builder = get_backbone_builder(backbone)
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim <= 0:
            raise ValueError(f"dim must be a positive int, got {dim!r}")
        self._input_size = check_input_size(input_size)
        if not isinstance(imagenet_norm, (bool, np.bool_)):
            raise TypeError(f"imagenet_norm must be a bool, got {imagenet_norm!r}")
        check_weights_arg(weights)

        bb = builder(weights)
        n = len(bb.stages)
        if (isinstance(freeze_stages, bool) or not isinstance(freeze_stages, (int, np.integer))
                or not 0 <= freeze_stages <= n):
            raise ValueError(f"freeze_stages must be an int in 0..{n} for backbone {backbone!r}, got {freeze_stages!r}")

        self.backbone_name = backbone
        self.dim = int(dim)
        self.imagenet_norm = bool(imagenet_norm)
        self.freeze_stages = int(freeze_stages)
        self.stage_names = list(bb.stage_names)
        self.backbone_channels = bb.out_channels
        self.backbone_stride = bb.stride
        self.backbone_pretrained = bb.pretrained

        self.stages = nn.ModuleList(bb.stages)
        self.pool = GeM(p=3.0)
        self.mlp = nn.Sequential(
            nn.Linear(bb.out_channels, HIDDEN_DIM),
            nn.LeakyReLU(),
            nn.Linear(HIDDEN_DIM, self.dim),
        )
        # Not persistent: they follow from the config, and keeping them out of the
        # state dict lets imagenet_norm be checked via config instead.
        self.register_buffer("mean", torch.tensor(bb.mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(bb.std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

        for stage in self.stages[: self.freeze_stages]:
            for p in stage.parameters():
                p.requires_grad_(False)
        self._trunk_shape: tuple[int, ...] | None = None
        self.channels_last = True   # the layout the stages compute in (_compute_format); not state
        self.to(device)
        self.train(True)

    # ---------------------------------------------------------------- properties
    @property
    def config(self) -> dict:
        """Architecture identity, for checkpoints to refuse a mismatch (input_size as a tuple)."""
        return {
            "backbone": self.backbone_name,
            "dim": self.dim,
            "input_size": self._input_size,
            "imagenet_norm": self.imagenet_norm,
            "freeze_stages": self.freeze_stages,
        }

    @property
    def input_size(self) -> tuple[int, int]:
        return self._input_size

    @property
    def device(self) -> torch.device:
        return self.mean.device

    def check_config(self, cfg: Mapping) -> None:
        """ValueError naming every key where ``cfg`` (e.g. from a checkpoint) differs from this model.

        Lists and tuples compare equal (a JSON/YAML round trip turns tuples into lists).
        """
        if not isinstance(cfg, Mapping):
            raise TypeError(f"model config must be a mapping, got {type(cfg).__name__}")
        mine = self.config
        diffs = []
        for k in CONFIG_KEYS:
            if k not in cfg:
                diffs.append(f"{k}: missing (model has {mine[k]!r})")
                continue
            theirs = tuple(cfg[k]) if isinstance(cfg[k], (list, tuple)) else cfg[k]
            if theirs != mine[k]:
                diffs.append(f"{k}: {cfg[k]!r} != model's {mine[k]!r}")
        extra = sorted(set(cfg) - set(CONFIG_KEYS))
        if extra:
            diffs.append(f"unknown keys {extra}")
        if diffs:
            raise ValueError("model config mismatch: " + "; ".join(diffs))

    # --------------------------------------------------------------- train mode
    def train(self, mode: bool = True) -> "DescriptorNet":
        super().train(mode)
        # Frozen stages stay in eval mode: their BatchNorm running stats must not drift.
        for stage in self.stages[: self.freeze_stages]:
            stage.eval()
        if mode and self.bn_mode == "frozen":
            # Running statistics are used, never updated; affine params still get gradients.
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def set_bn_mode(self, mode: str) -> "DescriptorNet":
        """Switch BatchNorm handling ('train' | 'frozen'); keeps the current train/eval mode."""
        self.bn_mode = check_bn_mode(mode)
        return self.train(self.training)

    def trainable_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """(name, parameter) pairs with requires_grad=True (frozen stages excluded)."""
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]

    # ------------------------------------------------------------------ forward
    def _check_images(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.is_tensor(x):
            raise TypeError(f"input must be a torch.Tensor (B, 3, H, W), got {type(x).__name__}")
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"input must have shape (B, 3, H, W), got {tuple(x.shape)}")
        if not x.is_floating_point():
            raise ValueError(f"input must be a float tensor in [0, 1], got dtype {x.dtype}")
        if x.shape[0] == 0 or x.shape[2] == 0 or x.shape[3] == 0:
            raise ValueError(f"input has a zero-size dimension: {tuple(x.shape)}")
        return x.to(device=self.device, dtype=self.mean.dtype)

    def _compute_format(self, x: torch.Tensor) -> torch.memory_format:
        """The layout the stages compute in: channels-last on a CPU, where oneDNN's depthwise and
        1x1 convolutions (forward and backward) run much faster in it than in the standard layout
        (``bench/bench_step.py``); the same values within float rounding. ``channels_last = False``
        keeps the standard layout (the tests compare the two)."""
        return torch.channels_last if self.channels_last and x.device.type == "cpu" else torch.contiguous_format

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Normalisation + frozen stages. x: (B, 3, H, W) float in [0, 1]."""
        x = self._check_images(x)
        if self.imagenet_norm:
            x = (x - self.mean) / self.std
        if self.freeze_stages:
            x = x.contiguous(memory_format=self._compute_format(x))
            with torch.no_grad():
                for stage in self.stages[: self.freeze_stages]:
                    x = stage(x)
        return x.contiguous()   # what caches and memories store: the standard layout

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Trainable rest: stages after the frozen ones, GeM, MLP, L2 normalisation -> (B, dim)."""
        if not torch.is_tensor(features) or features.ndim != 4:
            shape = tuple(features.shape) if torch.is_tensor(features) else type(features).__name__
            raise ValueError(f"head expects trunk features (B, C, h, w), got {shape}")
        f = features.to(self.device)
        f = f.contiguous(memory_format=self._compute_format(f))
        for stage in self.stages[self.freeze_stages :]:
            f = stage(f)
        return F.normalize(self.mlp(self.pool(f)), p=2, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))

    # ------------------------------------------------------------- conveniences
    def trunk_output_shape(self) -> tuple[int, ...]:
        """(C, h, w) of ``trunk`` for an input of ``input_size`` (what a feature cache stores)."""
        if self._trunk_shape is None:
            with torch.no_grad():
                probe = torch.zeros(1, 3, *self._input_size, device=self.device)
                self._trunk_shape = tuple(self.trunk(probe).shape[1:])
        return self._trunk_shape


def build_model(**cfg) -> DescriptorNet:
    """DescriptorNet from a config dict (``model.config``), plus optionally weights/device/bn_mode."""
    allowed = set(CONFIG_KEYS) | {"weights", "device", "bn_mode"}
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise KeyError(f"unknown model config keys {unknown}; allowed: {sorted(allowed)}")
    return DescriptorNet(**cfg)

"""Per-modality feature extractors: ResNet trunks with GroupNorm, truncated after layer3."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import nn
from torchvision.models import resnet

from model_export.model.norm import group_norm
from service.contract import Modality

# One name per feature scale, in the order of ``ResNetTrunk``'s layers: strides 4, 8, 16.
FEATURE_NAMES = ("0", "1", "2")
# Per scale, the features of one image batch: what a trunk returns and fusion consumes.
Features = OrderedDict[str, torch.Tensor]

# Input channels of each modality's image: RGB, and depth as one channel.
IN_CHANNELS: dict[Modality, int] = {Modality.RGB: 3, Modality.DEPTH: 1}
# The trunks a config's ``backbone_depth`` may name.
RESNETS: dict[int, Callable[..., resnet.ResNet]] = {18: resnet.resnet18, 34: resnet.resnet34}


class ResNetTrunk(nn.Module):
    """ResNet stem + layer1..layer3 of a ResNet with ``in_channels`` inputs.

    Truncated after layer3 (stride 16): the bin-picking objects are small at 320x240, and the
    stride-32 layer4 doubled the trunk's cost for no measured gain. Returns the features at
    strides 4, 8 and 16, keyed by ``FEATURE_NAMES``.
    """

    def __init__(self, in_channels: int, depth: int = 18) -> None:
        super().__init__()
        if depth not in RESNETS:
            raise ValueError(f"backbone depth {depth} not supported; use one of {sorted(RESNETS)}")
        net = RESNETS[depth](weights=None, norm_layer=group_norm)
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3])
        self.out_channels = [64, 128, 256]

    def forward(self, x: torch.Tensor) -> Features:
        x = self.stem(x)
        features: Features = OrderedDict()
        for name, layer in zip(FEATURE_NAMES, self.layers, strict=True):
            x = layer(x)
            features[name] = x
        return features

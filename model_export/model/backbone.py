"""Per-modality feature extractors: ResNet trunks with GroupNorm, truncated after layer3."""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn
from torchvision.models import resnet

from model_export.model.norm import group_norm

FEATURE_NAMES = ("0", "1", "2")  # strides 4, 8, 16


class ResNetTrunk(nn.Module):
    """ResNet stem + layer1..layer3 of a ResNet with ``in_channels`` inputs.

    Returns an OrderedDict of features at strides 4, 8 and 16.
    """

    def __init__(self, in_channels: int, depth: int = 18) -> None:
        super().__init__()
        builders = {18: resnet.resnet18, 34: resnet.resnet34}
        if depth not in builders:
            raise ValueError(f"backbone depth {depth} not supported; use one of {sorted(builders)}")
        net = builders[depth](weights=None, norm_layer=group_norm)
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layers = nn.ModuleList([net.layer1, net.layer2, net.layer3])
        self.out_channels = [64, 128, 256]

    def forward(self, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        x = self.stem(x)
        features: OrderedDict[str, torch.Tensor] = OrderedDict()
        for name, layer in zip(FEATURE_NAMES, self.layers, strict=True):
            x = layer(x)
            features[name] = x
        return features

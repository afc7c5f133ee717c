"""Feature fusion across modalities, applied at every feature scale.

``SoftGateFusion`` is the paper's multi-scale soft gate (MSG, Methodology 3.1):
g_{m,j} = G_{m,j}(concat_m f_{m,j}) with a 1x1 conv per modality and scale,
w_{m,j} = softmax over m, f_{m,j} <- f_{m,j} * w_{m,j}; the gated features are
concatenated for the FPN. Gate logits of absent modalities are masked out of the
softmax, so a unimodal pass gives the present modality weight exactly 1.

``ConcatFusion`` is the UOAIS-style baseline: concatenation and a 1x1 conv per
scale, no gates. ``SingleModality`` passes one backbone's features through.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn
from torch.nn import functional as F

# Added to absent modalities' gate logits: sigmoid(-1e4) is exactly 0 in float32.
_ABSENT_LOGIT = -1.0e4


class SoftGateFusion(nn.Module):
    """The MSG gates for the two modalities (RGB, depth).

    With two modalities the softmax is a sigmoid of the logit difference, so each scale
    costs one 1x1 conv (with the difference of the two gates' weights) and two sigmoids;
    the parameters stay one conv per modality, as in the paper.
    """

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        # gates[j][m]: 2*C_j -> C_j channels, the gate logits of modality m at scale j.
        self.gates = nn.ModuleList(
            nn.ModuleList(nn.Conv2d(2 * c, c, 1) for _ in range(2)) for c in channels
        )
        self.out_channels = [2 * c for c in channels]

    def forward(
        self,
        features: list[OrderedDict[str, torch.Tensor]],
        presence: torch.Tensor,
        unimodal: bool = False,
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """features[m][name]: [B, C, H, W], zero for an absent modality; presence: [B, 2] of 0/1.

        ``unimodal`` says the caller knows at most one modality is present: the gates are then
        skipped, which is exact (the present modality's weight is 1, the absent one's features
        are 0). Returns the fused features and, per scale, the gate weights [B, 2, C, H, W]
        (none when skipped).
        """
        if unimodal:
            fused = OrderedDict(
                (name, torch.cat([f[name] for f in features], dim=1)) for name in features[0]
            )
            return fused, {}
        fused: OrderedDict[str, torch.Tensor] = OrderedDict()
        weights: dict[str, torch.Tensor] = {}
        mask = (1.0 - presence) * _ABSENT_LOGIT  # [B, 2]
        mask_difference = (mask[:, 0] - mask[:, 1])[:, None, None, None]
        for name, (gate_rgb, gate_depth) in zip(features[0], self.gates, strict=True):
            rgb, depth = features[0][name], features[1][name]
            # softmax([a, b])[0] = sigmoid(a - b), and a - b is one conv with weight difference.
            logit_difference = F.conv2d(
                torch.cat([rgb, depth], dim=1),
                gate_rgb.weight - gate_depth.weight,
                gate_rgb.bias - gate_depth.bias,
            )
            logit_difference = logit_difference + mask_difference
            w_rgb, w_depth = torch.sigmoid(logit_difference), torch.sigmoid(-logit_difference)
            fused[name] = torch.cat([rgb * w_rgb, depth * w_depth], dim=1)
            weights[name] = torch.stack([w_rgb, w_depth], dim=1)
        return fused, weights


class ConcatFusion(nn.Module):
    def __init__(self, channels: list[int], num_modalities: int = 2) -> None:
        super().__init__()
        self.mix = nn.ModuleList(nn.Conv2d(num_modalities * c, c, 1) for c in channels)
        self.out_channels = list(channels)

    def forward(
        self,
        features: list[OrderedDict[str, torch.Tensor]],
        presence: torch.Tensor,
        unimodal: bool = False,
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        fused: OrderedDict[str, torch.Tensor] = OrderedDict()
        for name, mix in zip(features[0], self.mix, strict=True):
            fused[name] = mix(torch.cat([f[name] for f in features], dim=1))
        return fused, {}


class SingleModality(nn.Module):
    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        self.out_channels = list(channels)

    def forward(
        self,
        features: list[OrderedDict[str, torch.Tensor]],
        presence: torch.Tensor,
        unimodal: bool = False,
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        return features[0], {}

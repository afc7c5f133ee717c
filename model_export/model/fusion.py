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

# Added to absent modalities' gate logits: exp(-1e4) underflows to exactly 0 in float32.
_ABSENT_LOGIT = -1.0e4


class SoftGateFusion(nn.Module):
    def __init__(self, channels: list[int], num_modalities: int = 2) -> None:
        super().__init__()
        self.num_modalities = num_modalities
        # gates[j][m]: N*C_j -> C_j channels, the gate logits of modality m at scale j.
        self.gates = nn.ModuleList(
            nn.ModuleList(nn.Conv2d(num_modalities * c, c, 1) for _ in range(num_modalities))
            for c in channels
        )
        self.out_channels = [num_modalities * c for c in channels]

    def forward(
        self, features: list[OrderedDict[str, torch.Tensor]], presence: torch.Tensor
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """features[m][name]: [B, C, H, W]; presence: [B, N] of 0/1.

        Returns the fused features and, per scale, the gate weights [B, N, C, H, W].
        """
        fused: OrderedDict[str, torch.Tensor] = OrderedDict()
        weights: dict[str, torch.Tensor] = {}
        mask = (1.0 - presence) * _ABSENT_LOGIT  # [B, N]
        for (name, _), gates in zip(features[0].items(), self.gates, strict=True):
            per_modality = [f[name] for f in features]
            stacked_input = torch.cat(per_modality, dim=1)
            logits = [
                gate(stacked_input) + mask[:, m, None, None, None] for m, gate in enumerate(gates)
            ]
            w = softmax_across(logits)
            fused[name] = torch.cat([f * w_m for f, w_m in zip(per_modality, w, strict=True)], 1)
            weights[name] = torch.stack(w, dim=1)
        return fused, weights


def softmax_across(logits: list[torch.Tensor]) -> list[torch.Tensor]:
    """Softmax over a list of same-shaped tensors, element by element.

    The same values as ``torch.softmax(torch.stack(logits, 1), 1)``, written with element-wise
    ops only: onnxruntime's Softmax over a non-last axis of a 5-D tensor took ~185 ms of a
    ~500 ms MC-scored call here.
    """
    top = logits[0]
    for x in logits[1:]:
        top = torch.maximum(top, x)
    exps = [torch.exp(x - top) for x in logits]
    total = exps[0]
    for e in exps[1:]:
        total = total + e
    return [e / total for e in exps]


class ConcatFusion(nn.Module):
    def __init__(self, channels: list[int], num_modalities: int = 2) -> None:
        super().__init__()
        self.mix = nn.ModuleList(nn.Conv2d(num_modalities * c, c, 1) for c in channels)
        self.out_channels = list(channels)

    def forward(
        self, features: list[OrderedDict[str, torch.Tensor]], presence: torch.Tensor
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        fused: OrderedDict[str, torch.Tensor] = OrderedDict()
        for (name, _), mix in zip(features[0].items(), self.mix, strict=True):
            fused[name] = mix(torch.cat([f[name] for f in features], dim=1))
        return fused, {}


class SingleModality(nn.Module):
    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        self.out_channels = list(channels)

    def forward(
        self, features: list[OrderedDict[str, torch.Tensor]], presence: torch.Tensor
    ) -> tuple[OrderedDict[str, torch.Tensor], dict[str, torch.Tensor]]:
        return features[0], {}

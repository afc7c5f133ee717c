"""Feature fusion across modalities, applied at every feature scale.

``SoftGateFusion`` is the paper's multi-scale soft gate (MSG, Methodology 3.1):
g_{m,j} = G_{m,j}(concat_m f_{m,j}) with a 1x1 conv per modality and scale,
w_{m,j} = softmax over m, f_{m,j} <- f_{m,j} * w_{m,j}; the gated features are
concatenated for the FPN. Gate logits of absent modalities are masked out of the
softmax, so a unimodal pass gives the present modality weight exactly 1.

``ConcatFusion`` is the UOAIS-style baseline: concatenation and a 1x1 conv per
scale, no gates. ``SingleModality`` passes one backbone's features through.

The maths are pure functions (``soft_gate``, ``absent_logit_difference``, ``concat_scales``)
so they can be read and tested apart from the modules that hold the parameters. ``FUSIONS``
maps each config variant to the factory of its fusion module: the builder looks a variant up
there, and a new fusion is one class and one entry.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import ClassVar

import torch
from torch import nn
from torch.nn import functional as F

from model_export.model.backbone import Features

# Per scale, the gate weights [B, 2, C, H, W] of (rgb, depth); empty where a fusion has none.
GateWeights = dict[str, torch.Tensor]

# Added to absent modalities' gate logits: sigmoid(-1e4) is exactly 0 in float32.
_ABSENT_LOGIT = -1.0e4


def absent_logit_difference(presence: torch.Tensor) -> torch.Tensor:
    """What to add to the rgb-minus-depth gate logit [B, C, H, W] for ``presence`` [B, 2].

    An absent modality's logit gets ``_ABSENT_LOGIT``, so its softmax weight is exactly 0 and
    the present one's exactly 1; with both present (or both absent) it adds 0. [B, 1, 1, 1].
    """
    mask = (1.0 - presence) * _ABSENT_LOGIT  # [B, 2]
    return (mask[:, 0] - mask[:, 1])[:, None, None, None]


def soft_gate(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    weight_difference: torch.Tensor,
    bias_difference: torch.Tensor,
    logit_offset: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The MSG gates at one scale: (gated features concatenated, weights [B, 2, C, H, W]).

    With two modalities softmax([a, b])[0] = sigmoid(a - b), and a - b is one 1x1 conv whose
    weight and bias are the differences of the two gates' (``weight_difference``,
    ``bias_difference``): one conv and two sigmoids instead of two convs and a softmax.
    ``logit_offset`` is ``absent_logit_difference`` of the presence.
    """
    logit_difference = F.conv2d(torch.cat([rgb, depth], dim=1), weight_difference, bias_difference)
    logit_difference = logit_difference + logit_offset
    w_rgb, w_depth = torch.sigmoid(logit_difference), torch.sigmoid(-logit_difference)
    return torch.cat([rgb * w_rgb, depth * w_depth], dim=1), torch.stack([w_rgb, w_depth], dim=1)


def concat_scales(features: list[Features]) -> Features:
    """Each scale's features of all modalities, concatenated along channels."""
    return OrderedDict(
        (name, torch.cat([f[name] for f in features], dim=1)) for name in features[0]
    )


class Fusion(nn.Module):
    """What MMRNet runs between the backbones and the FPN; the base of every fusion here.

    ``forward(features, presence, unimodal)``: ``features[m]`` per backbone (zero for an
    absent modality), ``presence`` [B, M] of 0/1 for those backbones, ``unimodal`` says the
    caller knows at most one modality is present. Returns (fused features, gate weights).
    ``out_channels`` per scale is what the FPN is built for; ``gated`` says whether the gate
    weights are returned (a gated model's ONNX graph has a gate map output).
    """

    out_channels: list[int]
    gated: ClassVar[bool] = False

    def forward(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, GateWeights]:
        raise NotImplementedError


class SoftGateFusion(Fusion):
    """The MSG gates for the two modalities (RGB, depth).

    Each scale costs one 1x1 conv and two sigmoids (``soft_gate``); the parameters stay one
    conv per modality, as in the paper, so checkpoints and the paper's formula agree.
    """

    gated = True

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        # gates[j][m]: 2*C_j -> C_j channels, the gate logits of modality m at scale j.
        self.gates = nn.ModuleList(
            nn.ModuleList(nn.Conv2d(2 * c, c, 1) for _ in range(2)) for c in channels
        )
        self.out_channels = [2 * c for c in channels]

    def forward(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, GateWeights]:
        """``unimodal`` skips the gates, which is exact: the present modality's weight is 1 and
        the absent one's features are 0. No gate weights are returned then."""
        if unimodal:
            return concat_scales(features), {}
        fused: Features = OrderedDict()
        weights: GateWeights = {}
        offset = absent_logit_difference(presence)
        for name, (gate_rgb, gate_depth) in zip(features[0], self.gates, strict=True):
            fused[name], weights[name] = soft_gate(
                features[0][name],
                features[1][name],
                gate_rgb.weight - gate_depth.weight,
                gate_rgb.bias - gate_depth.bias,
                offset,
            )
        return fused, weights


class ConcatFusion(Fusion):
    """UOAIS-style fusion: concatenation and a 1x1 conv per scale back to one trunk's width."""

    def __init__(self, channels: list[int], num_modalities: int = 2) -> None:
        super().__init__()
        self.mix = nn.ModuleList(nn.Conv2d(num_modalities * c, c, 1) for c in channels)
        self.out_channels = list(channels)

    def forward(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, GateWeights]:
        stacked = concat_scales(features).items()
        fused = OrderedDict((k, mix(v)) for (k, v), mix in zip(stacked, self.mix, strict=True))
        return fused, {}


class SingleModality(Fusion):
    """A one-backbone variant's "fusion": its features, unchanged."""

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        self.out_channels = list(channels)

    def forward(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, GateWeights]:
        return features[0], {}


# (trunk channels per scale, number of backbones) -> the fusion module.
FusionFactory = Callable[[list[int], int], Fusion]


def _expect_modalities(kind: str, num_modalities: int, expected: int) -> None:
    if num_modalities != expected:
        raise ValueError(f"{kind} fusion takes {expected} backbones, not {num_modalities}")


def gated_fusion(channels: list[int], num_modalities: int) -> Fusion:
    _expect_modalities("soft-gate", num_modalities, 2)
    return SoftGateFusion(channels)


def concat_fusion(channels: list[int], num_modalities: int) -> Fusion:
    return ConcatFusion(channels, num_modalities)


def single_modality(channels: list[int], num_modalities: int) -> Fusion:
    _expect_modalities("single-modality", num_modalities, 1)
    return SingleModality(channels)


# Config variant -> factory of its fusion (``ModelConfig.variant``; config.VARIANTS lists them).
FUSIONS: dict[str, FusionFactory] = {
    "rgb": single_modality,
    "depth": single_modality,
    "concat": concat_fusion,
    "gated": gated_fusion,
}

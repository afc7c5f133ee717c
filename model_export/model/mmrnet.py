"""MMRNet: modality backbones -> fusion -> one FPN -> RPN -> box and mask heads.

Like torchvision's ``GeneralizedRCNN``, ``MMRNet`` only wires parts it is given: the builder
(``builder.py``) holds the presets and makes the parts. The forward pass is split so that the
three passes of an MC-scored request (one per ``Condition``) share one computation of each
backbone: ``extract`` runs the backbones, ``fuse`` applies a modality presence and fuses,
``heads`` runs the FPN, RPN and RoI heads on a batch. ``forward`` is one pass (training);
``detect_passes`` is the MC-scored call, the passes' heads run as one batch. The tensor
bookkeeping between the parts is pure functions below the class.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable

import torch
from torch import nn
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import RoIHeads
from torchvision.models.detection.rpn import RegionProposalNetwork
from torchvision.ops import FeaturePyramidNetwork

from model_export.model.backbone import Features
from model_export.model.config import ModelConfig
from model_export.model.fusion import Fusion, GateWeights
from service.contract import CONDITIONS, MODALITIES, Condition, Modality

Detections = list[dict[str, torch.Tensor]]

GATE_SCALE = "1"  # stride 8: the scale whose gate weights leave the model (the gate map)


class MMRNet(nn.Module):
    """The model composed from built parts.

    ``backbones``: one trunk per modality, keyed by ``Modality`` value, in the contract's
    modality order; ``fusion`` takes their features to the FPN's ``in_channels``. ``config``
    is the preset the parts were built from: forward never reads it, but export, training
    checkpoints and model cards record it, so it travels with the model. The parts keep the
    attribute names of the layout before the parts refactor, so checkpoints load unchanged.
    """

    def __init__(
        self,
        backbones: nn.ModuleDict,
        fusion: Fusion,
        fpn: FeaturePyramidNetwork,
        rpn: RegionProposalNetwork,
        roi_heads: RoIHeads,
        *,
        config: ModelConfig,
    ) -> None:
        super().__init__()
        if tuple(backbones) != tuple(config.modalities):
            raise ValueError(
                f"backbones {list(backbones)} are not the config's {list(config.modalities)}"
            )
        self.config = config
        self.backbones = backbones
        self.fusion = fusion
        self.fpn = fpn
        self.rpn = rpn
        self.roi_heads = roi_heads
        # The columns of a presence [B, 2] (contract order) that belong to the backbones.
        self.presence_columns = presence_columns(backbones)

    @property
    def has_gate_map(self) -> bool:
        """Whether ``detect_passes`` returns a gate map (the ONNX graph's gate output)."""
        return self.fusion.gated

    def extract(
        self, rgb: torch.Tensor, depth: torch.Tensor, presence: torch.Tensor
    ) -> list[Features]:
        """Run each backbone once, on zeros for an absent modality.

        rgb [B, 3, H, W], depth [B, 1, H, W], presence [B, 2] (rgb, depth) of 0/1.
        """
        inputs = {Modality.RGB: rgb, Modality.DEPTH: depth}
        return [
            backbone(inputs[Modality(name)] * presence[:, column, None, None, None])
            for (name, backbone), column in zip(
                self.backbones.items(), self.presence_columns, strict=True
            )
        ]

    def fuse(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, GateWeights]:
        """Zero absent modalities' features and fuse them: (fused features, gate weights).

        ``unimodal``: the caller knows at most one modality is present (an RGB-only or
        depth-only pass), so fusion may take its exact shortcut. A flag, not a test of
        ``presence``, because a traced graph cannot branch on input values.
        """
        # Zeroing absent features here, not in extract, lets passes with different presence
        # share one extraction: each pass sees exactly what a separate unimodal run would.
        present = presence[:, self.presence_columns]
        return self.fusion(mask_absent(features, present), present, unimodal)

    def heads(
        self,
        fused: Features,
        image_shape: tuple[int, int],
        targets: list[dict[str, torch.Tensor]] | None = None,
    ) -> tuple[Detections, dict[str, torch.Tensor]]:
        """FPN -> RPN -> RoI heads on a batch of fused features: (detections, losses).

        Detection masks are box-frame probabilities [N, 1, 28, 28], not pasted into the image.
        """
        pyramid = self.fpn(fused)
        anchor_ref = next(iter(pyramid.values()))
        batch = anchor_ref.shape[0]
        images = ImageList(anchor_ref.new_zeros((batch, 1, *image_shape)), [image_shape] * batch)
        proposals, rpn_losses = self.rpn(images, pyramid, targets)
        detections, roi_losses = self.roi_heads(pyramid, proposals, images.image_sizes, targets)
        return detections, {**rpn_losses, **roi_losses}

    def detect_passes(
        self,
        features: list[Features],
        presence: torch.Tensor,
        image_shape: tuple[int, int],
        passes: tuple[str, ...] = CONDITIONS,
    ) -> tuple[dict[str, dict[str, torch.Tensor]], torch.Tensor | None]:
        """The passes of one image (``presence`` [1, 2]) from one extraction.

        Each pass is a ``Condition``, or for now its ONNX prefix (``fused``, ``rgb``,
        ``depth``: the names export/graph.py and evaluation/predict.py pass); the detections are
        keyed by the names as given. Each pass fuses on its own presence (the request's, masked
        by the condition's); the heads then run once on the passes stacked as a batch, which
        onnxruntime spreads over its threads far better than one small pass after another.
        Returns (detections per pass, the fused pass's gate map [2, h, w] at ``GATE_SCALE``,
        or None without gates or without a fused pass).
        """
        fused_per_pass, gates = [], None
        for condition in map(as_condition, passes):
            mask = presence.new_tensor(condition.presence)
            fused, weights = self.fuse(
                features, presence * mask, unimodal=condition is not Condition.FUSED
            )
            fused_per_pass.append(fused)
            if condition is Condition.FUSED:
                gates = gate_map(weights)
        detections, _ = self.heads(stack_passes(fused_per_pass), image_shape)
        return dict(zip(passes, detections, strict=True)), gates

    def forward(
        self,
        rgb: torch.Tensor,
        depth: torch.Tensor,
        presence: torch.Tensor,
        targets: list[dict[str, torch.Tensor]] | None = None,
    ) -> tuple[Detections, dict[str, torch.Tensor]]:
        """One pass under ``presence`` [B, 2]: (detections, losses; losses when training)."""
        fused, _ = self.fuse(self.extract(rgb, depth, presence), presence)
        return self.heads(fused, rgb.shape[-2:], targets)


# A pass's name: the condition's value, or its ONNX prefix (what callers used before the
# shared contract; "fused" is both).
_PASS_NAMES: dict[str, Condition] = {c.onnx_prefix: c for c in CONDITIONS} | {
    c.value: c for c in CONDITIONS
}


def as_condition(name: str) -> Condition:
    """The condition a pass name means: a ``Condition`` value or an ONNX output prefix."""
    if name not in _PASS_NAMES:
        raise ValueError(f"unknown pass {name!r}; use one of {list(_PASS_NAMES)}")
    return _PASS_NAMES[name]


def presence_columns(modalities: Iterable[str]) -> list[int]:
    """The column of each modality in a presence [B, 2], which is in the contract's order."""
    return [MODALITIES.index(Modality(m)) for m in modalities]


def mask_absent(features: list[Features], present: torch.Tensor) -> list[Features]:
    """``features[m]`` times backbone m's presence ``present[:, m]``: zero where absent."""
    return [
        OrderedDict((k, v * present[:, i, None, None, None]) for k, v in f.items())
        for i, f in enumerate(features)
    ]


def stack_passes(fused_per_pass: list[Features]) -> Features:
    """The passes' fused features as one batch, pass after pass, for one run of the heads."""
    return OrderedDict((k, torch.cat([f[k] for f in fused_per_pass])) for k in fused_per_pass[0])


def gate_map(weights: GateWeights) -> torch.Tensor | None:
    """The first image's gate weights [2, h, w] at ``GATE_SCALE``, averaged over channels."""
    return weights[GATE_SCALE][0].mean(dim=1) if GATE_SCALE in weights else None

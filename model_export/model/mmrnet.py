"""MMRNet: modality backbones -> fusion -> one FPN -> RPN -> box and mask heads.

The forward pass is split so that the three passes of an MC-scored request (fused,
RGB-only, depth-only) share one computation of each backbone: ``extract`` runs the
backbones, ``fuse`` applies a modality presence and fuses, ``heads`` runs the FPN, RPN
and RoI heads on a batch. ``forward`` is one pass (training); ``detect_passes`` is the
MC-scored call, the passes' heads run as one batch.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.roi_heads import RoIHeads
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from model_export.model.backbone import FEATURE_NAMES, ResNetTrunk
from model_export.model.config import MODALITIES, ModelConfig
from model_export.model.fusion import ConcatFusion, SingleModality, SoftGateFusion
from model_export.model.norm import group_norm
from model_export.model.roi_pool import GatherMergedRoIAlign
from service.inference.session import PASS_PRESENCE

Features = OrderedDict[str, torch.Tensor]
Detections = list[dict[str, torch.Tensor]]

IN_CHANNELS = {"rgb": 3, "depth": 1}
GATE_SCALE = "1"  # stride 8: the scale whose gate weights leave the model (the gate map)


class MMRNet(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.backbones = nn.ModuleDict(
            {m: ResNetTrunk(IN_CHANNELS[m], c.backbone_depth) for m in c.modalities}
        )
        trunk_channels = next(iter(self.backbones.values())).out_channels
        if c.variant == "gated":
            self.fusion: nn.Module = SoftGateFusion(trunk_channels)
        elif c.variant == "concat":
            self.fusion = ConcatFusion(trunk_channels, len(MODALITIES))
        else:
            self.fusion = SingleModality(trunk_channels)
        self.fpn = FeaturePyramidNetwork(
            self.fusion.out_channels, c.fpn_channels, LastLevelMaxPool(), norm_layer=group_norm
        )
        anchors = AnchorGenerator(
            sizes=tuple((s,) for s in c.anchor_sizes),
            aspect_ratios=((0.5, 1.0, 2.0),) * len(c.anchor_sizes),
        )
        self.rpn = RegionProposalNetwork(
            anchors,
            RPNHead(c.fpn_channels, anchors.num_anchors_per_location()[0]),
            fg_iou_thresh=0.7,
            bg_iou_thresh=0.3,
            batch_size_per_image=c.rpn_batch_per_image,
            positive_fraction=0.5,
            pre_nms_top_n={"training": c.rpn_pre_nms_train, "testing": c.rpn_pre_nms_test},
            post_nms_top_n={"training": c.rpn_post_nms_train, "testing": c.rpn_post_nms_test},
            nms_thresh=0.7,
        )
        pool_names = list(FEATURE_NAMES)
        self.roi_heads = RoIHeads(
            box_roi_pool=GatherMergedRoIAlign(pool_names, output_size=7, sampling_ratio=2),
            # No normalisation in the RoI heads: GroupNorm's ONNX decomposition cannot
            # reshape an empty batch of RoIs, which is what an image without objects gives.
            box_head=TwoMLPHead(c.fpn_channels * 7 * 7, c.box_head_dim),
            box_predictor=FastRCNNPredictor(c.box_head_dim, c.num_classes),
            fg_iou_thresh=0.5,
            bg_iou_thresh=0.5,
            batch_size_per_image=c.roi_batch_per_image,
            positive_fraction=0.25,
            bbox_reg_weights=None,
            score_thresh=c.score_threshold,
            nms_thresh=0.5,
            detections_per_img=c.detections_per_image,
            mask_roi_pool=GatherMergedRoIAlign(pool_names, output_size=14, sampling_ratio=2),
            mask_head=MaskRCNNHeads(c.fpn_channels, [c.fpn_channels] * c.mask_head_layers, 1),
            mask_predictor=MaskRCNNPredictor(c.fpn_channels, c.fpn_channels, c.num_classes),
        )

    def extract(
        self, rgb: torch.Tensor, depth: torch.Tensor, presence: torch.Tensor
    ) -> list[Features]:
        """Run each backbone once, on zeros for an absent modality.

        rgb [B, 3, H, W], depth [B, 1, H, W], presence [B, 2] (rgb, depth) of 0/1.
        """
        inputs = {"rgb": rgb, "depth": depth}
        return [
            backbone(inputs[name] * presence[:, MODALITIES.index(name), None, None, None])
            for name, backbone in self.backbones.items()
        ]

    def fuse(
        self, features: list[Features], presence: torch.Tensor, unimodal: bool = False
    ) -> tuple[Features, dict[str, torch.Tensor]]:
        """Zero absent modalities' features and fuse them: (fused features, gate weights).

        ``unimodal``: the caller knows at most one modality is present (an RGB-only or
        depth-only pass), so fusion may take its exact shortcut. A flag, not a test of
        ``presence``, because a traced graph cannot branch on input values.
        """
        # Zeroing absent features here, not in extract, lets passes with different presence
        # share one extraction: each pass sees exactly what a separate unimodal run would.
        index = [MODALITIES.index(m) for m in self.config.modalities]
        present = presence[:, index]
        features = [
            OrderedDict((k, v * present[:, i, None, None, None]) for k, v in f.items())
            for i, f in enumerate(features)
        ]
        return self.fusion(features, present, unimodal)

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
        passes: tuple[str, ...] = tuple(PASS_PRESENCE),
    ) -> tuple[dict[str, dict[str, torch.Tensor]], torch.Tensor | None]:
        """The passes of one image (``presence`` [1, 2]) from one extraction.

        Each pass fuses on its own presence (the request's, masked by ``PASS_PRESENCE``);
        the heads then run once on the passes stacked as a batch, which onnxruntime
        spreads over its threads far better than one small pass after another. Returns
        (detections per pass, the fused pass's gate map [2, h, w] at ``GATE_SCALE``, or
        None without gates).
        """
        fused_per_pass, gate_map = [], None
        for name in passes:
            mask = presence.new_tensor(PASS_PRESENCE[name])
            fused, weights = self.fuse(features, presence * mask, unimodal=name != "fused")
            fused_per_pass.append(fused)
            if name == "fused" and GATE_SCALE in weights:
                gate_map = weights[GATE_SCALE][0].mean(dim=1)
        batch = OrderedDict(
            (k, torch.cat([f[k] for f in fused_per_pass])) for k in fused_per_pass[0]
        )
        detections, _ = self.heads(batch, image_shape)
        return dict(zip(passes, detections, strict=True)), gate_map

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


def build_model(config: ModelConfig | None = None) -> MMRNet:
    return MMRNet(config or ModelConfig())

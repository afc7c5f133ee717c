"""The presets of MMRNet: a ``ModelConfig`` to the model's parts, and the parts to a model.

What a config varies (variant, backbone depth, head sizes, RPN and test-time thresholds) is
read here and nowhere else; what no config varies is named below. The parts are built in the
order the model was always built in, so a seeded run initialises the same weights as before
the parts refactor. The fusion of a variant comes from the ``fusion.FUSIONS`` registry.
"""

from __future__ import annotations

from torch import nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.roi_heads import RoIHeads
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from model_export.model.backbone import FEATURE_NAMES, IN_CHANNELS, ResNetTrunk
from model_export.model.config import ModelConfig
from model_export.model.efficientnet_lite import LiteTrunk
from model_export.model.fusion import FUSIONS, Fusion
from model_export.model.mmrnet import MMRNet
from model_export.model.norm import group_norm
from model_export.model.roi_pool import GatherMergedRoIAlign
from service.contract import Modality

# Fixed presets: torchvision's Mask R-CNN defaults except where a comment says otherwise.
ASPECT_RATIOS = (0.5, 1.0, 2.0)
RPN_FG_IOU, RPN_BG_IOU, RPN_POSITIVE_FRACTION, RPN_NMS = 0.7, 0.3, 0.5, 0.7
ROI_FG_IOU, ROI_BG_IOU, ROI_POSITIVE_FRACTION, ROI_NMS = 0.5, 0.5, 0.25, 0.5
BOX_POOL, MASK_POOL, POOL_SAMPLING_RATIO = 7, 14, 2


def build_model(config: ModelConfig | None = None, *, imagenet: bool = False) -> MMRNet:
    """The MMRNet of ``config`` (default: ``ModelConfig()``), freshly initialised.

    ``imagenet``: a pretrained trunk starts from its ImageNet weights (what training starts
    from; export and recovery overwrite every weight, so they skip the read)."""
    config = config if config is not None else ModelConfig()
    backbones = build_backbones(config, imagenet)
    trunk_channels = next(iter(backbones.values())).out_channels
    fusion = build_fusion(config, trunk_channels)
    return MMRNet(
        backbones,
        fusion,
        build_fpn(config, fusion.out_channels),
        build_rpn(config),
        build_roi_heads(config),
        config=config,
    )


def build_backbones(config: ModelConfig, imagenet: bool = False) -> nn.ModuleDict:
    """One trunk per modality of the variant, keyed by modality, in contract order."""
    return nn.ModuleDict({str(m): build_trunk(config, m, imagenet) for m in config.modalities})


def build_trunk(config: ModelConfig, modality: Modality, imagenet: bool = False) -> nn.Module:
    """The config's trunk for ``modality``'s channels; ImageNet weights if ``imagenet`` and the
    trunk has them (depth: the same weights adapted to one channel)."""
    if config.trunk == "resnet":
        return ResNetTrunk(IN_CHANNELS[modality], config.backbone_depth)
    frozen = modality == Modality.RGB or config.freeze_depth_trunk
    trunk = LiteTrunk(
        config.trunk.removeprefix("efficientnet_"),
        IN_CHANNELS[modality],
        freeze_blocks=config.frozen_trunk_blocks if frozen else None,
        train_norm_affine=config.trunk_norm == "affine",
    )
    if imagenet:
        trunk.load_imagenet()
    return trunk


def build_fusion(config: ModelConfig, trunk_channels: list[int]) -> Fusion:
    """The variant's fusion, looked up in ``FUSIONS``."""
    if config.variant not in FUSIONS:
        raise ValueError(f"no fusion registered for {config.variant!r}; have {list(FUSIONS)}")
    return FUSIONS[config.variant](trunk_channels, len(config.modalities))


def build_fpn(config: ModelConfig, in_channels: list[int]) -> FeaturePyramidNetwork:
    """One FPN over the fused scales, plus a max-pooled stride-32 level for the RPN."""
    norm = group_norm if config.fpn_norm == "group" else None
    return FeaturePyramidNetwork(in_channels, config.fpn_channels, LastLevelMaxPool(), norm)


def build_rpn(config: ModelConfig) -> RegionProposalNetwork:
    """The RPN: one anchor size per pyramid level, three aspect ratios each."""
    anchors = AnchorGenerator(
        sizes=tuple((s,) for s in config.anchor_sizes),
        aspect_ratios=(ASPECT_RATIOS,) * len(config.anchor_sizes),
    )
    return RegionProposalNetwork(
        anchors,
        RPNHead(config.fpn_channels, anchors.num_anchors_per_location()[0]),
        fg_iou_thresh=RPN_FG_IOU,
        bg_iou_thresh=RPN_BG_IOU,
        batch_size_per_image=config.rpn_batch_per_image,
        positive_fraction=RPN_POSITIVE_FRACTION,
        pre_nms_top_n={"training": config.rpn_pre_nms_train, "testing": config.rpn_pre_nms_test},
        post_nms_top_n={
            "training": config.rpn_post_nms_train,
            "testing": config.rpn_post_nms_test,
        },
        nms_thresh=RPN_NMS,
    )


def build_roi_heads(config: ModelConfig) -> RoIHeads:
    """Box and mask heads on RoIs pooled from the trunk scales (not the max-pooled level)."""
    c = config
    pool_names = list(FEATURE_NAMES)
    return RoIHeads(
        box_roi_pool=GatherMergedRoIAlign(pool_names, BOX_POOL, POOL_SAMPLING_RATIO),
        # No normalisation in the RoI heads: GroupNorm's ONNX decomposition cannot
        # reshape an empty batch of RoIs, which is what an image without objects gives.
        box_head=TwoMLPHead(c.fpn_channels * BOX_POOL * BOX_POOL, c.box_head_dim),
        box_predictor=FastRCNNPredictor(c.box_head_dim, c.num_classes),
        fg_iou_thresh=ROI_FG_IOU,
        bg_iou_thresh=ROI_BG_IOU,
        batch_size_per_image=c.roi_batch_per_image,
        positive_fraction=ROI_POSITIVE_FRACTION,
        bbox_reg_weights=None,
        score_thresh=c.score_threshold,
        nms_thresh=ROI_NMS,
        detections_per_img=c.detections_per_image,
        mask_roi_pool=GatherMergedRoIAlign(pool_names, MASK_POOL, POOL_SAMPLING_RATIO),
        mask_head=MaskRCNNHeads(c.fpn_channels, [c.fpn_channels] * c.mask_head_layers, 1),
        mask_predictor=MaskRCNNPredictor(c.fpn_channels, c.fpn_channels, c.num_classes),
    )

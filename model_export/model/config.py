"""Model hyper-parameters: one dataclass, saved in every checkpoint and model card.

Torch-free, so cards, the study and the CLI read a config without building a model; the
builder (``builder.py``) turns one into the model's parts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from service.contract import MODALITIES, Modality

# rgb / depth: one backbone. concat: UOAIS-style fusion (concat + 1x1 conv per scale).
# gated: the paper's multi-scale soft-gate (MSG) fusion. Each names a fusion factory in
# ``fusion.FUSIONS``.
VARIANTS = ("rgb", "depth", "concat", "gated")
# resnet: ResNet-``backbone_depth`` with GroupNorm from random weights (models up to 0.4.2).
# efficientnet_lite0..2: EfficientNet-Lite from ImageNet weights, BatchNorm frozen (the paper's
# starting point).
TRUNKS = ("resnet", "efficientnet_lite0", "efficientnet_lite1", "efficientnet_lite2")
FPN_NORMS = ("group", "none")
# An EfficientNet-Lite trunk's BatchNorm: "frozen" keeps ImageNet's statistics, scale and shift;
# "affine" trains each channel's scale and shift over ImageNet's statistics. Both fold into the
# convolutions at export (the trunk's convolutions have no bias of their own, so under "frozen"
# every channel's offset stays ImageNet's, also for depth, whose statistics are not a photo's).
TRUNK_NORMS = ("frozen", "affine")


@dataclass
class ModelConfig:
    variant: str = "gated"
    # The defaults of trunk and fpn_norm are what configs written before they existed meant.
    trunk: str = "resnet"
    backbone_depth: int = 18  # trunk "resnet": ResNet-18, truncated after layer3 (strides 4, 8, 16)
    frozen_trunk_blocks: int = (
        1  # EfficientNet-Lite: the stem and these first blocks stay ImageNet's
    )
    trunk_norm: str = "frozen"
    # False: the depth trunk trains from its stem on (its stem is adapted from RGB's weights,
    # nothing ImageNet taught about depth).
    freeze_depth_trunk: bool = True
    fpn_channels: int = 64
    fpn_norm: str = "group"
    # True: exported with dynamic height and width, fed uploads at their own aspect ratio with
    # the short side min(input_height, input_width) (service.perception.letterbox).
    dynamic_input: bool = False
    box_head_dim: int = 256
    mask_head_layers: int = 2
    num_classes: int = 2  # object vs background (class-agnostic)
    input_height: int = 240
    input_width: int = 320
    anchor_sizes: tuple[int, ...] = (16, 32, 64, 128)
    rpn_pre_nms_train: int = 600
    rpn_post_nms_train: int = 300
    rpn_pre_nms_test: int = 300
    rpn_post_nms_test: int = 100
    rpn_batch_per_image: int = 128
    roi_batch_per_image: int = 128
    score_threshold: float = 0.3
    detections_per_image: int = 50
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {VARIANTS}")
        if self.trunk not in TRUNKS:
            raise ValueError(f"unknown trunk {self.trunk!r}; choose one of {TRUNKS}")
        if self.trunk_norm not in TRUNK_NORMS:
            raise ValueError(f"unknown trunk_norm {self.trunk_norm!r}; choose one of {TRUNK_NORMS}")
        if self.fpn_norm not in FPN_NORMS:
            raise ValueError(f"unknown fpn_norm {self.fpn_norm!r}; choose one of {FPN_NORMS}")
        # A checkpoint's JSON round trip gives a list; the anchor generator wants a tuple.
        self.anchor_sizes = tuple(self.anchor_sizes)

    @property
    def modalities(self) -> tuple[Modality, ...]:
        """The backbones this variant has: its one modality, or both for a fused variant."""
        return (Modality(self.variant),) if self.variant in MODALITIES else MODALITIES

    @property
    def short_side(self) -> int | None:
        """The short side a dynamic-input model is fed scenes at (the size it was trained at);
        None for a fixed-input model, which letterboxes them."""
        return min(self.input_height, self.input_width) if self.dynamic_input else None

    @property
    def pretrained(self) -> bool:
        """Whether the trunks start from ImageNet weights (and have frozen BatchNorm)."""
        return self.trunk != "resnet"

    @property
    def has_group_norm(self) -> bool:
        """Whether the graph holds GroupNorm (the ResNet trunks', or the FPN's)."""
        return self.trunk == "resnet" or self.fpn_norm == "group"

    @property
    def trunk_label(self) -> str:
        """The trunk as the model card names it."""
        if self.trunk == "resnet":
            return f"ResNet-{self.backbone_depth} to layer3 (GroupNorm, random init)"
        lite = self.trunk.removeprefix("efficientnet_lite")
        norm = "frozen BatchNorm" if self.trunk_norm == "frozen" else "BatchNorm, affine trained"
        depth = "" if self.freeze_depth_trunk else "; depth trunk trained from its stem"
        return f"EfficientNet-Lite{lite} to stride 16 (ImageNet init, {norm}{depth})"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def model_config(variant: str, trunk: str, size: tuple[int, int]) -> ModelConfig:
    """The preset of a fresh model: a pretrained trunk comes with no norm in the FPN (frozen
    BatchNorm trunks need none, and GroupNorm is what INT8 trips over) and a dynamic input
    size; the ResNet trunk is the GroupNorm model of 0.4.2, at a fixed size."""
    pretrained = trunk != "resnet"
    return ModelConfig(
        variant=variant,
        trunk=trunk,
        fpn_norm="none" if pretrained else "group",
        dynamic_input=pretrained,
        input_height=size[0],
        input_width=size[1],
    )

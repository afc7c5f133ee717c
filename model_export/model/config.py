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


@dataclass
class ModelConfig:
    variant: str = "gated"
    backbone_depth: int = 18  # ResNet-18, truncated after layer3 (strides 4, 8, 16)
    fpn_channels: int = 64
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
        # A checkpoint's JSON round trip gives a list; the anchor generator wants a tuple.
        self.anchor_sizes = tuple(self.anchor_sizes)

    @property
    def modalities(self) -> tuple[Modality, ...]:
        """The backbones this variant has: its one modality, or both for a fused variant."""
        return (Modality(self.variant),) if self.variant in MODALITIES else MODALITIES

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

"""The model contract both sides share: modalities, input conditions, ONNX tensor names.

No torch and no onnxruntime here, so training, export, evaluation and the service import the
same words. One vocabulary everywhere (code, JSON, metric labels, cards, the study, docs):

- a **modality** is a camera stream: ``rgb`` or ``depth``;
- a **condition** is which modalities a model pass sees: ``fused`` (both), ``rgb_only`` (depth
  off) or ``depth_only`` (RGB off). The dynamic-ensemble training draws one per step, the
  evaluation reports AP per condition, the service's ``mode`` is the condition its request
  allows, and an MC-scored call runs the model once per condition.

The ONNX graph's output names keep their short prefixes (``fused_boxes``, ``rgb_boxes``,
``depth_boxes``: docs/contracts.md section 3), so deployed models keep loading; only
:func:`output_name` spells them.
"""

from __future__ import annotations

from enum import StrEnum


class Modality(StrEnum):
    RGB = "rgb"
    DEPTH = "depth"


MODALITIES: tuple[Modality, ...] = tuple(Modality)


class Condition(StrEnum):
    """Which modalities a pass of the model sees."""

    FUSED = "fused"
    RGB_ONLY = "rgb_only"
    DEPTH_ONLY = "depth_only"

    @property
    def presence(self) -> tuple[float, float]:
        """The model's ``presence`` input (rgb, depth) for this condition, 1 = present."""
        return _PRESENCE[self]

    @property
    def modalities(self) -> tuple[Modality, ...]:
        """The modalities this condition sees."""
        return tuple(m for m, p in zip(MODALITIES, self.presence, strict=True) if p)

    @property
    def label(self) -> str:
        """How reports and dashboards name it."""
        return _LABEL[self]

    @property
    def onnx_prefix(self) -> str:
        """The prefix of this condition's outputs in the ONNX graph (the wire contract)."""
        return _ONNX_PREFIX[self]

    @classmethod
    def of(cls, rgb: bool, depth: bool) -> Condition:
        """The condition of a request with these modalities usable (at least one)."""
        if not (rgb or depth):
            raise ValueError("no modality present")
        return cls.FUSED if rgb and depth else cls.RGB_ONLY if rgb else cls.DEPTH_ONLY


CONDITIONS: tuple[Condition, ...] = tuple(Condition)


def unimodal(modality: Modality) -> Condition:
    """The condition that sees ``modality`` alone (its pass is what MC compares with fused)."""
    return Condition.RGB_ONLY if modality is Modality.RGB else Condition.DEPTH_ONLY


_PRESENCE = {
    Condition.FUSED: (1.0, 1.0),
    Condition.RGB_ONLY: (1.0, 0.0),
    Condition.DEPTH_ONLY: (0.0, 1.0),
}
_LABEL = {
    Condition.FUSED: "fused",
    Condition.RGB_ONLY: "RGB only (depth off)",
    Condition.DEPTH_ONLY: "depth only (RGB off)",
}
_ONNX_PREFIX = {Condition.FUSED: "fused", Condition.RGB_ONLY: "rgb", Condition.DEPTH_ONLY: "depth"}

# ONNX inputs, in order: rgb [1, 3, H, W], depth [1, 1, H, W], presence [2] of 0/1.
INPUT_NAMES: tuple[str, ...] = ("rgb", "depth", "presence")
# Per condition: boxes [N, 4] xyxy model pixels, scores [N], masks [N, M, M] box-frame.
PASS_TENSORS: tuple[str, ...] = ("boxes", "scores", "masks")
# The fused pass's gate weights [2, h, w] at stride 8, in gated models only.
GATE_OUTPUT = "gate_weights"


def output_name(condition: Condition, tensor: str) -> str:
    """The ONNX output name of ``tensor`` (one of ``PASS_TENSORS``) of ``condition``'s pass."""
    return f"{condition.onnx_prefix}_{tensor}"


def output_names(conditions: tuple[Condition, ...] = CONDITIONS) -> tuple[str, ...]:
    """The pass outputs of a graph that runs ``conditions``, in graph order."""
    return tuple(output_name(c, t) for c in conditions for t in PASS_TENSORS)

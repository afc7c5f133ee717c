"""Multi-scale RoIAlign whose level merge is a row gather, not an element-wise scatter.

torchvision's ``MultiScaleRoIAlign`` merges the per-level results of a traced (ONNX) graph
with a ScatterElements over every pooled element; in onnxruntime that merge cost ~10% of an
MC-scored call. Here each level's RoIs are pooled, concatenated, and put back in RoI order
by one gather of rows. The pooled values are the same.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchvision.ops import MultiScaleRoIAlign, roi_align
from torchvision.ops.poolers import _convert_to_roi_format, _filter_input, _setup_scales


def inverse_permutation(position: Tensor) -> Tensor:
    """The inverse of the permutation ``position`` [N]: ``position[inverse[i]] == i``.

    A scatter of N indices, so putting pooled rows back in RoI order costs one row gather
    instead of a scatter of every pooled element.
    """
    return torch.zeros_like(position).scatter(
        0, position, torch.arange(position.shape[0], device=position.device)
    )


class GatherMergedRoIAlign(MultiScaleRoIAlign):
    """``MultiScaleRoIAlign`` (same parameters, same values) with a row-gather level merge."""

    def forward(
        self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]
    ) -> Tensor:
        features = _filter_input(x, self.featmap_names)
        if self.scales is None or self.map_levels is None:
            self.scales, self.map_levels = _setup_scales(
                features, image_shapes, self.canonical_scale, self.canonical_level
            )
        rois = _convert_to_roi_format(boxes)
        levels = self.map_levels(boxes)
        pooled, order = [], []
        for level, (feature, scale) in enumerate(zip(features, self.scales, strict=True)):
            in_level = torch.where(levels == level)[0]
            pooled.append(
                roi_align(feature, rois[in_level], self.output_size, scale, self.sampling_ratio)
            )
            order.append(in_level)
        # torch.cat(order)[k] is the RoI of pooled row k; the inverse puts row k back there.
        return torch.cat(pooled)[inverse_permutation(torch.cat(order))]

"""Predicted IoU: a small head that estimates how well each detection's mask covers an object.

Like Mask Scoring R-CNN's MaskIoU head (Huang et al., CVPR 2019), it reads a detection's RoI
features beside its own mask and regresses the mask's IoU with the object. Here it is fitted
after the detector, on the frozen detector's own detections (``model_export/training/
predicted_iou.py``), and its target is the best mask IoU with any ground-truth object: the
quantity whose value below 0.5 makes a detection bad (``service/perception/risk.py``), which
the pick risk reads as one feature. Most bad detections are near-misses (best IoU 0.3-0.5)
that confidence, MC and the depth evidence do not separate; the mask head's own features are
where that information is left.

The target and the head are here, the wiring in ``mmrnet.py``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from service.perception.masks import paste_masks


class PredictedIoUHead(nn.Module):
    """RoI features [N, C, 14, 14] and mask probabilities [N, 1, 28, 28] -> IoU logits [N].

    Small on purpose: it runs on every detection of every pass of a request. A 1x1 reduction,
    two strided 3x3 convolutions (14 -> 7 -> 4) and two linear layers: about 1 M multiply-adds
    per detection, against 14.5 M for the mask head it sits beside.
    """

    def __init__(self, in_channels: int, channels: int = 32, hidden: int = 128) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(in_channels + 1, channels, 1)
        self.conv1 = nn.Conv2d(channels, channels, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, stride=2, padding=1)
        self.fc1 = nn.Linear(channels * 4 * 4, hidden)
        self.fc2 = nn.Linear(hidden, 1)

    def forward(self, features: Tensor, masks: Tensor) -> Tensor:
        x = torch.cat([features, F.max_pool2d(masks, 2)], dim=1)
        x = F.relu(self.reduce(x))
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.fc1(x.flatten(1)))
        return self.fc2(x)[:, 0]


def best_mask_iou(
    masks: Tensor, boxes: Tensor, gt_masks: Tensor, image_shape: tuple[int, int]
) -> Tensor:
    """The best IoU of each detection's mask with any ground-truth mask: the head's target.

    ``masks`` [N, 1, M, M] box-frame probabilities, ``boxes`` [N, 4] xyxy, pasted into
    ``image_shape`` as the service pastes them (``service.perception.masks``); ``gt_masks``
    [G, H, W] of 0/1 at that size. 0 for every detection of an image without objects.
    """
    n = masks.shape[0]
    if n == 0 or gt_masks.shape[0] == 0:
        return masks.new_zeros(n)
    pasted = paste_masks(boxes.numpy(), masks[:, 0].numpy(), *image_shape)
    predicted = torch.from_numpy(pasted).flatten(1).float()
    truth = gt_masks.flatten(1).float()
    inter = predicted @ truth.T
    union = predicted.sum(1, keepdim=True) + truth.sum(1)[None] - inter
    return (inter / union.clamp(min=1.0)).max(dim=1).values

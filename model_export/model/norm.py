"""GroupNorm with an ONNX form that onnxruntime runs faster than torch's own."""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

_TORCH_FORM = contextvars.ContextVar("group_norm_torch_onnx_form", default=False)


@contextlib.contextmanager
def torch_onnx_form() -> Iterator[None]:
    """Export GroupNorm in torch's own ONNX form inside this block (Reshape ->
    InstanceNormalization -> Reshape): each activation then has one consumer, which
    quantizes better (onnxruntime dequantizes once per float consumer: MC-scored INT8 1.19x
    float against 1.11x in ours, ``bench/bench_model.py``), and it is how 0.2.0 was exported."""
    token = _TORCH_FORM.set(True)
    try:
        yield
    finally:
        _TORCH_FORM.reset(token)


class GroupNorm(nn.GroupNorm):
    """``nn.GroupNorm`` (same parameters, same eager kernel) with a faster ONNX form.

    torch exports GroupNorm as Reshape -> InstanceNormalization -> Reshape. Here the group
    statistics come from per-channel means of ``x`` and ``x * x`` (GlobalAveragePool, which
    onnxruntime runs in its blocked NCHWc layout straight on the convolution's output), and
    the norm is one per-channel multiply-add: 2-4% faster in onnxruntime
    (``bench/bench_model.py`` times both forms). ``is_in_onnx_export`` holds under the
    TorchScript exporter that ``model_export/export/cli.py`` uses.
    """

    def __init__(self, num_groups: int, num_channels: int, eps: float = 1e-5) -> None:
        super().__init__(num_groups, num_channels, eps, affine=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.onnx.is_in_onnx_export() or _TORCH_FORM.get():
            return super().forward(x)
        return group_norm_from_channel_means(x, self.num_groups, self.weight, self.bias, self.eps)


def group_norm_from_channel_means(
    x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> torch.Tensor:
    """GroupNorm of ``x`` [N, C, H, W] as one per-channel scale and shift.

    The variance is E[x^2] - E[x]^2: in float32 its relative error grows as (mean / std)^2
    (~1e-3 at mean / std = 100, far beyond the trained model's features).
    """
    channels = weight.shape[0]
    mean_c = F.adaptive_avg_pool2d(x, 1).reshape(-1, groups, channels // groups)
    mean_sq_c = F.adaptive_avg_pool2d(x * x, 1).reshape(-1, groups, channels // groups)
    mean = mean_c.mean(dim=2, keepdim=True)
    # E[x^2] - E[x]^2 can round below zero for a constant group.
    var = (mean_sq_c.mean(dim=2, keepdim=True) - mean * mean).clamp_min(0)
    scale = torch.rsqrt(var + eps) * weight.reshape(1, groups, -1)
    shift = bias.reshape(1, groups, -1) - mean * scale
    return x * scale.reshape(-1, channels, 1, 1) + shift.reshape(-1, channels, 1, 1)


def group_norm(channels: int) -> GroupNorm:
    # GroupNorm instead of BatchNorm: trains from scratch at batch 2 (He et al., 2019).
    return GroupNorm(min(32, channels // 2), channels)

"""The model: soft-gate semantics, modality presence, and one training step per variant."""

from __future__ import annotations

from collections import OrderedDict

import pytest

torch = pytest.importorskip("torch")

from model_export.model import ModelConfig, build_model  # noqa: E402
from model_export.model.fusion import SoftGateFusion  # noqa: E402
from service.contract import CONDITIONS  # noqa: E402


def features(batch: int, channels: list[int], seed: int) -> OrderedDict:
    g = torch.Generator().manual_seed(seed)
    return OrderedDict(
        (str(i), torch.randn(batch, c, 8 >> i, 8 >> i, generator=g)) for i, c in enumerate(channels)
    )


def test_gate_weights_are_a_softmax_over_modalities() -> None:
    gate = SoftGateFusion([4, 6])
    f = [features(2, [4, 6], 0), features(2, [4, 6], 1)]
    _, weights = gate(f, torch.ones(2, 2))
    for w in weights.values():
        assert torch.allclose(w.sum(dim=1), torch.ones_like(w[:, 0]))
        assert (w > 0).all() and (w < 1).all()


def test_gate_weights_are_the_papers_softmax_of_per_modality_logits() -> None:
    torch.manual_seed(0)
    gate = SoftGateFusion([4, 6])
    f = [features(2, [4, 6], 0), features(2, [4, 6], 1)]
    fused, weights = gate(f, torch.ones(2, 2))
    for (name, w), convs in zip(weights.items(), gate.gates, strict=True):
        stacked = torch.cat([f[0][name], f[1][name]], dim=1)
        expected = torch.softmax(torch.stack([c(stacked) for c in convs], dim=1), dim=1)
        assert torch.allclose(w, expected, atol=1e-6)
        scaled = torch.cat([f[0][name] * expected[:, 0], f[1][name] * expected[:, 1]], dim=1)
        assert torch.allclose(fused[name], scaled, atol=1e-6)


@pytest.mark.parametrize("present", [0, 1])
def test_unimodal_pass_gives_the_present_modality_weight_exactly_one(present: int) -> None:
    gate = SoftGateFusion([4, 6])
    f = [features(1, [4, 6], 0), features(1, [4, 6], 1)]
    presence = torch.zeros(1, 2)
    presence[0, present] = 1.0
    fused, weights = gate(f, presence)
    for name, w in weights.items():
        assert torch.equal(w[:, present], torch.ones_like(w[:, present]))
        assert torch.equal(w[:, 1 - present], torch.zeros_like(w[:, present]))
        c = f[0][name].shape[1]
        # The fused features are the present modality's features, unscaled, next to zeros.
        kept = fused[name][:, present * c : (present + 1) * c]
        assert torch.equal(kept, f[present][name])


def test_an_absent_modality_input_changes_nothing() -> None:
    model = build_model(ModelConfig(input_height=64, input_width=96)).eval()
    model.roi_heads.score_thresh = 0.0
    rgb = torch.randn(1, 3, 64, 96)
    rgb_only = torch.tensor([[1.0, 0.0]])
    with torch.no_grad():
        a, _ = model(rgb, torch.rand(1, 1, 64, 96), rgb_only)
        b, _ = model(rgb, torch.rand(1, 1, 64, 96) * 5, rgb_only)
    assert len(a[0]["scores"]) > 0
    for key in ("boxes", "scores", "masks"):
        assert torch.equal(a[0][key], b[0][key])


@pytest.mark.parametrize("variant", ["rgb", "depth", "concat", "gated"])
def test_every_variant_trains_a_step_with_finite_losses(variant: str) -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(variant=variant, input_height=64, input_width=96)).train()
    masks = torch.zeros(2, 64, 96, dtype=torch.uint8)
    masks[0, 10:30, 10:40] = 1
    masks[1, 30:60, 50:90] = 1
    targets = [
        {
            "boxes": torch.tensor([[10.0, 10, 40, 30], [50, 30, 90, 60]]),
            "labels": torch.ones(2, dtype=torch.int64),
            "masks": masks,
        }
    ]
    _, losses = model(
        torch.randn(1, 3, 64, 96), torch.rand(1, 1, 64, 96), torch.ones(1, 2), targets
    )
    assert set(losses) >= {"loss_objectness", "loss_classifier", "loss_mask"}
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("variant", ["rgb", "depth", "concat", "gated"])
def test_passes_sharing_one_extraction_equal_separate_runs(variant: str) -> None:
    """The MC-scored call reuses one backbone run, takes the exact unimodal shortcut and runs
    the heads of all passes as one batch: each pass must equal its own full run."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(variant=variant, input_height=64, input_width=96)).eval()
    model.roi_heads.score_thresh = 0.0  # keep every detection, so the comparison is not empty
    rgb, depth = torch.randn(1, 3, 64, 96), torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        both = torch.ones(1, 2)
        passes, _ = model.detect_passes(model.extract(rgb, depth, both), both, (64, 96))
        assert list(passes) == list(CONDITIONS)  # fused, RGB only, depth only
        for condition in CONDITIONS:
            separate, _ = model(rgb, depth, torch.tensor([condition.presence]))
            assert len(separate[0]["scores"]) > 0
            for key in ("boxes", "scores", "masks"):
                assert torch.allclose(passes[condition][key], separate[0][key], atol=1e-5), key


def test_group_norm_from_channel_means_equals_torchs_group_norm() -> None:
    from model_export.model.norm import group_norm_from_channel_means

    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 16, 12, 20, generator=g) * 4 + 2
    x[1, :4] = 7.0  # a constant group: its variance must not round below zero
    weight, bias = torch.randn(16, generator=g), torch.randn(16, generator=g)
    ours = group_norm_from_channel_means(x, 8, weight, bias, 1e-5)
    reference = torch.nn.functional.group_norm(x, 8, weight, bias, 1e-5)
    assert torch.allclose(ours, reference, atol=1e-4)
    assert torch.allclose(ours[1, :4], bias[:4].reshape(4, 1, 1).expand(4, 12, 20), atol=1e-4)
    # Far from zero mean (mean / std ~ 25) the E[x^2] - E[x]^2 variance loses precision.
    shifted = x * 0.1 + 10
    ours = group_norm_from_channel_means(shifted, 8, weight, bias, 1e-5)
    reference = torch.nn.functional.group_norm(shifted, 8, weight, bias, 1e-5)
    assert torch.allclose(ours, reference, atol=2e-3)


def test_gather_merged_roi_align_equals_torchvisions_multiscale_roi_align() -> None:
    from torchvision.ops import MultiScaleRoIAlign

    from model_export.model.roi_pool import GatherMergedRoIAlign

    g = torch.Generator().manual_seed(0)
    maps = OrderedDict((str(i), torch.randn(1, 8, 64 >> i, 96 >> i, generator=g)) for i in range(3))
    xy = torch.rand(40, 2, generator=g) * torch.tensor([80.0, 50.0])
    wh = torch.rand(40, 2, generator=g) * torch.tensor([300.0, 250.0]) + 2
    boxes = [torch.cat([xy, xy + wh], dim=1)]
    pool = GatherMergedRoIAlign(list(maps), 7, 2)
    ours = pool(maps, boxes, [(256, 384)])
    assert pool.map_levels(boxes).unique().numel() == 3  # RoIs on every level
    reference = MultiScaleRoIAlign(list(maps), 7, 2)(maps, boxes, [(256, 384)])
    assert torch.equal(ours, reference)
    assert pool(maps, [torch.zeros(0, 4)], [(256, 384)]).shape == (0, 8, 7, 7)

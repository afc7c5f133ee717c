"""The model composed from parts: the builder, the fusion registry, the checkpoint layout,
the pass names, and the pure functions between the parts."""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import pytest

torch = pytest.importorskip("torch")

from model_export.model import FUSIONS, VARIANTS, MMRNet, ModelConfig, build_model  # noqa: E402
from model_export.model.builder import (  # noqa: E402
    build_backbones,
    build_fpn,
    build_fusion,
    build_roi_heads,
    build_rpn,
)
from model_export.model.fusion import (  # noqa: E402
    ConcatFusion,
    Fusion,
    SingleModality,
    SoftGateFusion,
    absent_logit_difference,
    concat_scales,
)
from model_export.model.mmrnet import as_condition, mask_absent, stack_passes  # noqa: E402
from model_export.model.roi_pool import inverse_permutation  # noqa: E402
from service.contract import CONDITIONS, Condition, Modality  # noqa: E402

# sha256 of the "key shape" lines of each variant's state_dict, in order, as the model had them
# before the parts refactor (2026-12). Checkpoints, committed weights and the export fixture
# (tests/arch_fixture.py seeds weights by key) are in this layout: a rename must come with a
# key map for old checkpoints, and then this pin changes.
STATE_DICT_LAYOUT = {
    "rgb": (85, "4e7975262750cd6d77f63bc9db1c725c24adfd375107820b94dfdf89c7b135e1"),
    "depth": (85, "8c5525dd1b584c872db6030dcdd06f2714e929c3aa106d82200e3bd2e88b46ea"),
    "concat": (136, "4b9a86e436006be2e28a786bf0a23d39cdb8afd149e4d70c3f905d8caa9de47e"),
    "gated": (142, "317d87c395369e5b970582c04da325c8f00770dfa0df22bb3bbbca6ed00f1df2"),
}
FUSION_CLASS = {
    "rgb": SingleModality,
    "depth": SingleModality,
    "concat": ConcatFusion,
    "gated": SoftGateFusion,
}
SMALL = {"input_height": 64, "input_width": 96}


def layout(model: torch.nn.Module) -> list[str]:
    return [f"{k} {tuple(v.shape)}" for k, v in model.state_dict().items()]


@pytest.mark.parametrize("variant", VARIANTS)
def test_state_dict_keys_are_the_checkpoint_layout(variant: str) -> None:
    lines = layout(build_model(ModelConfig(variant=variant)))
    count, digest = STATE_DICT_LAYOUT[variant]
    prefixes = {line.split(".")[0] for line in lines}
    assert prefixes == {"backbones", "fusion", "fpn", "rpn", "roi_heads"} - (
        set() if variant in ("concat", "gated") else {"fusion"}
    )
    assert len(lines) == count
    assert hashlib.sha256("\n".join(lines).encode()).hexdigest() == digest, (
        "state_dict keys or shapes changed: old checkpoints will not load without a key map"
    )


def test_every_variant_has_a_registered_fusion() -> None:
    assert set(FUSIONS) == set(VARIANTS)
    for variant in VARIANTS:
        model = build_model(ModelConfig(variant=variant, **SMALL))
        assert type(model.fusion) is FUSION_CLASS[variant]
        assert model.has_gate_map == (variant == "gated")
        assert list(model.backbones) == list(model.config.modalities)


def test_the_builder_looks_the_fusion_up_in_the_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """A registered factory is what the variant gets: no variant is special-cased elsewhere."""

    def factory(channels: list[int], num_modalities: int) -> Fusion:
        assert (channels, num_modalities) == ([64, 128, 256], 2)
        return ConcatFusion(channels, num_modalities)

    monkeypatch.setitem(FUSIONS, "gated", factory)
    model = build_model(ModelConfig(variant="gated", **SMALL))
    assert type(model.fusion) is ConcatFusion and not model.has_gate_map
    config = ModelConfig()
    config.variant = "unregistered"  # past ModelConfig's own check
    with pytest.raises(ValueError, match="no fusion registered"):
        build_model(config)


def test_fusion_factories_refuse_the_wrong_number_of_backbones() -> None:
    with pytest.raises(ValueError, match="takes 2 backbones"):
        FUSIONS["gated"]([4], 1)
    with pytest.raises(ValueError, match="takes 1 backbones"):
        FUSIONS["rgb"]([4], 2)


def test_mmrnet_composes_the_parts_it_is_given() -> None:
    config = ModelConfig(**SMALL)
    backbones = build_backbones(config)
    fusion = build_fusion(config, backbones["rgb"].out_channels)
    parts = (backbones, fusion, build_fpn(config, fusion.out_channels))
    model = MMRNet(*parts, build_rpn(config), build_roi_heads(config), config=config)
    assert model.config is config
    assert model.fusion is fusion and model.backbones is backbones
    assert layout(model) == layout(build_model(config))
    with pytest.raises(ValueError, match="not the config's"):
        MMRNet(*parts, build_rpn(config), build_roi_heads(config), config=ModelConfig("rgb"))


def test_config_modalities_are_the_contracts() -> None:
    assert ModelConfig("gated").modalities == (Modality.RGB, Modality.DEPTH)
    assert ModelConfig("depth").modalities == (Modality.DEPTH,)
    assert ModelConfig("concat").to_dict()["variant"] == "concat"


def test_pass_names_are_conditions_or_their_onnx_prefixes() -> None:
    for condition in CONDITIONS:
        assert as_condition(condition) is condition
        assert as_condition(str(condition.value)) is condition
        assert as_condition(condition.onnx_prefix) is condition
    with pytest.raises(ValueError, match="unknown pass"):
        as_condition("both")


@pytest.mark.parametrize("variant", ["gated", "concat"])
def test_legacy_pass_names_give_the_same_passes_keyed_as_given(variant: str) -> None:
    """export/graph.py and evaluation/predict.py still pass ("fused", "rgb", "depth") and read
    those keys."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(variant=variant, **SMALL)).eval()
    model.roi_heads.score_thresh = 0.0
    rgb, depth, both = torch.randn(1, 3, 64, 96), torch.rand(1, 1, 64, 96), torch.ones(1, 2)
    with torch.no_grad():
        features = model.extract(rgb, depth, both)
        new, new_gates = model.detect_passes(features, both, (64, 96), CONDITIONS)
        old, old_gates = model.detect_passes(features, both, (64, 96), ("fused", "rgb", "depth"))
        alone, alone_gates = model.detect_passes(features, both, (64, 96), ("depth_only",))
    assert list(old) == ["fused", "rgb", "depth"] and list(alone) == ["depth_only"]
    for legacy, condition in zip(old, CONDITIONS, strict=True):
        assert len(new[condition]["scores"]) > 0
        for key in ("boxes", "scores", "masks"):
            assert torch.equal(old[legacy][key], new[condition][key]), key
    # One pass alone runs the heads on a batch of 1, not 3: equal up to float rounding.
    only, among = alone["depth_only"]["scores"], new[Condition.DEPTH_ONLY]["scores"]
    assert only.shape == among.shape and torch.allclose(only, among, atol=1e-5)
    assert alone_gates is None  # no fused pass, no gate map
    if variant == "gated":
        assert new_gates.shape == (2, 8, 12) and torch.equal(old_gates, new_gates)
    else:
        assert new_gates is None and old_gates is None


def test_mask_absent_zeroes_each_backbones_features_by_its_presence() -> None:
    f = [OrderedDict(a=torch.ones(2, 3, 4, 4)), OrderedDict(a=torch.full((2, 3, 4, 4), 2.0))]
    masked = mask_absent(f, torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    assert torch.equal(masked[0]["a"][0], f[0]["a"][0]) and not masked[0]["a"][1].any()
    assert not masked[1]["a"][0].any() and torch.equal(masked[1]["a"][1], f[1]["a"][1])


def test_stack_passes_and_concat_scales_keep_scale_order() -> None:
    a = OrderedDict((k, torch.full((1, 2, 3, 3), float(i))) for i, k in enumerate("012"))
    b = OrderedDict((k, v + 10) for k, v in a.items())
    stacked = stack_passes([a, b])
    assert list(stacked) == ["0", "1", "2"] and stacked["1"].shape == (2, 2, 3, 3)
    assert torch.equal(stacked["1"][1], b["1"][0])
    concatenated = concat_scales([a, b])
    assert list(concatenated) == ["0", "1", "2"] and concatenated["2"].shape == (1, 4, 3, 3)


def test_absent_logit_difference_masks_only_a_missing_modality() -> None:
    offset = absent_logit_difference(torch.tensor([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    assert offset.shape == (3, 1, 1, 1)
    assert offset.flatten().tolist() == [0.0, 1.0e4, -1.0e4]


def test_inverse_permutation_inverts() -> None:
    position = torch.randperm(17, generator=torch.Generator().manual_seed(0))
    inverse = inverse_permutation(position)
    assert torch.equal(position[inverse], torch.arange(17))
    assert inverse_permutation(torch.zeros(0, dtype=torch.int64)).shape == (0,)

"""EfficientNet-Lite: the converted ImageNet weights classify real photographs, the trunk adapts
them to depth, and export folds the frozen BatchNorm into the convolutions."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
skimage_data = pytest.importorskip("skimage.data")

import cv2  # noqa: E402

from model_export.model import ModelConfig, build_model  # noqa: E402
from model_export.model.efficientnet_lite import (  # noqa: E402
    IMAGENET_MEAN,
    IMAGENET_STD,
    LITE_VARIANTS,
    EfficientNetLite,
    LiteTrunk,
    fold_batchnorm,
    imagenet_state_dict,
)

EGYPTIAN_CAT, ESPRESSO = 285, 967


def imagenet_input(image: np.ndarray, size: int) -> torch.Tensor:
    """A uint8 photograph as the classifier's input: resized, ImageNet-normalised."""
    x = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    x = (x - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
    return torch.from_numpy(x.transpose(2, 0, 1)[None].copy())


@pytest.mark.parametrize("name", sorted(LITE_VARIANTS))
def test_the_imagenet_weights_name_real_photographs(name: str) -> None:
    """A wrong name mapping, padding or normalisation misclassifies these (symmetric padding
    instead of TensorFlow's "same" already drops the cat's probability, see below)."""
    model = EfficientNetLite(name).eval()
    model.load_state_dict(imagenet_state_dict(name))  # strict: every weight is mapped
    size = LITE_VARIANTS[name].resolution
    for photo, label in (("chelsea", EGYPTIAN_CAT), ("coffee", ESPRESSO)):
        with torch.no_grad():
            p = model(imagenet_input(getattr(skimage_data, photo)(), size)).softmax(1)[0]
        assert int(p.argmax()) == label, (photo, int(p.argmax()), float(p.max()))
        assert float(p[label]) > 0.5


def test_tensorflow_same_padding_matters() -> None:
    """The check above is sharp enough to catch torch's symmetric padding."""
    model = EfficientNetLite("lite0").eval()
    model.load_state_dict(imagenet_state_dict("lite0"))
    x = imagenet_input(skimage_data.chelsea(), 224)
    with torch.no_grad():
        right = model(x).softmax(1)[0, EGYPTIAN_CAT]
        for conv_bn in model.modules():  # symmetric padding: torch's default
            if isinstance(conv_bn, torch.nn.Sequential) and isinstance(
                conv_bn[0], torch.nn.ZeroPad2d
            ):
                conv_bn[0] = torch.nn.Identity()
                conv_bn[1].padding = (conv_bn[1].kernel_size[0] // 2,) * 2
        wrong = model(x).softmax(1)[0, EGYPTIAN_CAT]
    assert right - wrong > 0.1, (float(right), float(wrong))


def test_trunk_taps_strides_4_8_16_with_imagenet_weights() -> None:
    trunk = LiteTrunk("lite0", 3)
    trunk.load_imagenet()
    classifier = imagenet_state_dict("lite0")
    assert torch.equal(
        trunk.state_dict()["blocks.10.project.1.weight"], classifier["blocks.10.project.1.weight"]
    )
    features = trunk(torch.zeros(1, 3, 240, 320))
    assert [tuple(f.shape[1:]) for f in features.values()] == [
        (24, 60, 80),
        (40, 30, 40),
        (112, 15, 20),
    ]
    assert trunk.out_channels == [24, 40, 112]
    # The stem and the first block keep ImageNet's weights; the rest trains.
    assert not any(p.requires_grad for p in trunk.stem.parameters())
    assert all(p.requires_grad for p in trunk.blocks[1].parameters())


def test_depth_stem_sees_depth_as_the_grey_photograph_it_would_be() -> None:
    """A one-channel d in [0, 1] through the depth stem equals the RGB stem on the ImageNet
    normalisation of the grey image (d, d, d), away from the zero-padded border."""
    rgb, depth = LiteTrunk("lite0", 3).eval(), LiteTrunk("lite0", 1).eval()
    rgb.load_imagenet()
    depth.load_imagenet()
    d = torch.rand(1, 1, 32, 32)
    grey = (d.repeat(1, 3, 1, 1) - torch.tensor(IMAGENET_MEAN)[:, None, None]) / torch.tensor(
        IMAGENET_STD
    )[:, None, None]
    with torch.no_grad():
        a, b = rgb.stem(grey), depth.stem(d)
    assert torch.allclose(a[..., 1:-1, 1:-1], b[..., 1:-1, 1:-1], atol=1e-4)


def assert_same_rgb_features(model: torch.nn.Module, folded: torch.nn.Module) -> None:
    """The RGB trunk of ``folded`` computes what ``model``'s does, at every level."""
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        a, b = model.backbones["rgb"](x), folded.backbones["rgb"](x)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-4)


def test_fold_batchnorm_keeps_the_outputs_and_leaves_no_norm() -> None:
    model = build_model(
        ModelConfig(trunk="efficientnet_lite0", fpn_norm="none", dynamic_input=True), imagenet=True
    ).eval()
    folded = fold_batchnorm(copy.deepcopy(model))
    assert not any(
        isinstance(m, torch.nn.modules.batchnorm._NormBase | type(model.backbones["rgb"].stem[2]))
        for m in folded.modules()
    )
    assert_same_rgb_features(model, folded)


def test_affine_trunk_norm_trains_scale_and_shift_and_still_folds() -> None:
    """``trunk_norm="affine"``: BatchNorm's scale and shift get gradients (the frozen stem's
    stay frozen), its statistics stay ImageNet's, the state dict keeps its names, and export
    folds the trained affine exactly."""
    config = ModelConfig(
        trunk="efficientnet_lite0", fpn_norm="none", dynamic_input=True, trunk_norm="affine"
    )
    model = build_model(config, imagenet=True)
    frozen_names = set(build_model(replace(config, trunk_norm="frozen")).state_dict())
    assert set(model.state_dict()) == frozen_names
    rgb = model.backbones["rgb"]
    bn = rgb.blocks[1].project[2]
    assert bn.weight.requires_grad and bn.bias.requires_grad
    assert not bn.running_mean.requires_grad
    assert not rgb.stem[2].weight.requires_grad
    sum(f.sum() for f in rgb(torch.randn(1, 3, 64, 96)).values()).backward()
    assert bn.weight.grad is not None and bn.weight.grad.abs().sum() > 0
    with torch.no_grad():
        bn.bias.add_(0.5)  # a trained shift, which folding must carry
    model.eval()
    assert_same_rgb_features(model, fold_batchnorm(copy.deepcopy(model)))


def test_unfrozen_depth_trunk_trains_from_its_stem_and_rgb_keeps_its_frozen_blocks() -> None:
    config = ModelConfig(trunk="efficientnet_lite0", fpn_norm="none", freeze_depth_trunk=False)
    model = build_model(config)
    assert all(p.requires_grad for p in model.backbones["depth"].parameters())
    assert not any(p.requires_grad for p in model.backbones["rgb"].stem.parameters())
    assert "depth trunk trained" in config.trunk_label

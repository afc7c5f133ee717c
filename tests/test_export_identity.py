"""A fixed model exported now gives the outputs of its export before the refactor: the same
detections, equal to the reference bit for bit on the machine that made it and within float
rounding on others (their kernels round differently: on a 2-core AMD EPYC with AVX2 against the
Intel reference, boxes differed by up to 0.002 px, scores by 2e-5, mask probabilities by 1.2e-4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from arch_fixture import REFERENCE, run_onnx, seeded_state_dict


@pytest.mark.slow
def test_export_matches_the_pre_refactor_reference(tmp_path: Path) -> None:
    import torch

    from model_export.export.graph import export_onnx
    from model_export.model import ModelConfig, build_model

    model = build_model(ModelConfig()).eval()
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    state = seeded_state_dict(shapes)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    path = tmp_path / "fixture.onnx"
    export_onnx(model, path, ("fused", "rgb", "depth"), "arch-fixture", "0")
    got = run_onnx(path)
    reference = np.load(REFERENCE)
    assert set(got) == set(reference.files)
    assert sum(len(reference[k]) for k in reference.files if k.endswith("_scores")) > 100
    for key in reference.files:
        assert got[key].shape == reference[key].shape, key  # the same detections
        tol = 0.01 if key.endswith("_boxes") else 5e-4  # pixels; scores and probabilities
        np.testing.assert_allclose(got[key], reference[key], rtol=0, atol=tol, err_msg=key)

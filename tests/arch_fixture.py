"""A small, fixed model for export bit-identity across refactors (not the bundled model).

Its weights are a pure function of each parameter's *name* in the checkpoint layout of
2026-12 (``model_export/model`` before the parts refactor) and shape, so they survive any change
to the order in which modules are built; ``reference.npz`` holds what the ONNX export of those
weights gave on the sample scene before the refactor (``make_reference``).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "data" / "arch_reference" / "reference.npz"
SAMPLE = HERE / "data" / "sample"
PRESENCES = {"fused": (1.0, 1.0), "rgb_only": (1.0, 0.0), "depth_only": (0.0, 1.0)}


def seeded_state_dict(names_and_shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Deterministic weights per (name, shape): fan-in scaled convs and linears, GroupNorm
    scales near 1, small biases; float32."""
    out = {}
    for name, shape in names_and_shapes.items():
        rng = np.random.default_rng(zlib.crc32(name.encode()))
        if len(shape) >= 2:
            fan_in = int(np.prod(shape[1:]))
            value = rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)
        elif name.endswith(".weight"):  # GroupNorm scale
            value = 1.0 + 0.1 * rng.standard_normal(shape)
        else:
            value = 0.05 * rng.standard_normal(shape)
        out[name] = value.astype(np.float32)
    return out


def sample_inputs() -> tuple[np.ndarray, np.ndarray]:
    """The sample scene through the dataset path: rgb [1, 3, H, W], depth [1, 1, H, W]."""
    from model_export.data.dataset import BinPickingDataset

    sample = BinPickingDataset(SAMPLE, (240, 320))[0]
    return sample.rgb[None], sample.depth[None]


def run_onnx(path: Path) -> dict[str, np.ndarray]:
    """Every output of the exported graph, per presence, keyed ``<presence>/<output>``."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rgb, depth = sample_inputs()
    names = [o.name for o in session.get_outputs()]
    results = {}
    for key, presence in PRESENCES.items():
        feed = {"rgb": rgb, "depth": depth, "presence": np.asarray(presence, np.float32)}
        for name, value in zip(names, session.run(None, feed), strict=True):
            results[f"{key}/{name}"] = value
    return results

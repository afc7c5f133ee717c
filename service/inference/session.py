"""onnxruntime wrapper that follows the ONNX contract (docs/contracts.md, section 3).

One ``run`` call feeds ``rgb``, ``depth`` and ``presence`` and returns the fused, RGB-only and
depth-only passes together (the model shares the backbone computation between them). Tensor
names and conditions come from ``service.contract``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.contract import (
    CONDITIONS,
    GATE_OUTPUT,
    INPUT_NAMES,
    Condition,
    output_name,
    output_names,
)
from service.perception.letterbox import Letterbox
from service.perception.preprocess import METADATA_KEY, PreprocessParams

log = logging.getLogger("mmrnet.inference")
RGB_INPUT, DEPTH_INPUT, PRESENCE_INPUT = INPUT_NAMES


class ModelLoadError(RuntimeError):
    """The model file is missing, unreadable, or does not follow the contract."""


@dataclass(frozen=True)
class ModelInfo:
    """What the model says about itself (ONNX ``metadata_props``) plus its I/O signature."""

    path: str
    name: str
    version: str
    variant: str
    input_height: int
    input_width: int
    mask_size: int
    score_threshold: float
    inputs: dict[str, list[Any]] = field(default_factory=dict)
    outputs: dict[str, list[Any]] = field(default_factory=dict)
    # What the model was trained to see (metadata ``preprocessing``); the service applies it.
    preprocessing: PreprocessParams = field(default_factory=PreprocessParams)
    # "int8" for a model `mmrnet quantize` wrote (metadata ``quantization``), else "float32".
    precision: str = "float32"
    # A graph of dynamic height and width (metadata ``input_stride``): fed the upload at its own
    # aspect ratio, padded to a multiple of this. None: a fixed input_height x input_width.
    input_stride: int | None = None

    @property
    def short_side(self) -> int:
        """The short side the model was trained at: a dynamic-input model's default."""
        return min(self.input_height, self.input_width)

    @property
    def dynamic_short_side(self) -> int | None:
        """``short_side`` for a dynamic-input model, None for a fixed-input one (letterboxed)."""
        return self.short_side if self.input_stride is not None else None

    @property
    def input_label(self) -> str:
        """The input as logs and operators read it: WxH, or any shape at its short side."""
        if self.input_stride is None:
            return f"{self.input_width}x{self.input_height}"
        return f"any shape, short side {self.short_side}"

    def letterbox(self, width: int, height: int, short_side: int | None = None) -> Letterbox:
        """How a ``width`` x ``height`` upload maps into this model's input: at its own aspect
        ratio with ``short_side`` (default ``self.short_side``) for a dynamic-input model, else
        letterboxed into the fixed input."""
        if self.input_stride is None:
            return Letterbox.fit(width, height, self.input_width, self.input_height)
        return Letterbox.at_short_side(
            width, height, short_side or self.short_side, self.input_stride
        )


@dataclass(frozen=True)
class PassOutput:
    """One pass in model-input pixels: boxes [N, 4] xyxy, scores [N], masks [N, M, M]."""

    boxes: np.ndarray
    scores: np.ndarray
    masks: np.ndarray


@dataclass(frozen=True)
class ModelOutput:
    """Every pass of one call, by ``Condition``, and the fused pass's gate weights."""

    passes: Mapping[Condition, PassOutput]
    gate_weights: np.ndarray | None  # float32 [2, h, w], fused pass


class OnnxModel:
    """A loaded MMRNet ONNX model; ``run`` is safe to call from one thread at a time per slot."""

    def __init__(
        self,
        path: str | Path,
        intra_op_threads: int,
        inter_op_threads: int = 1,
        providers: list[str] | None = None,
    ) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ModelLoadError(f"model file not found: {path}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = inter_op_threads
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Spin while a run lasts (fast hand-offs between ops), then stop: spinning workers
        # would otherwise take the cores from the next request's decoding and preprocessing
        # (measured: decode + preprocess 15.9 -> 10.6 ms, inference unchanged).
        opts.add_session_config_entry("session.force_spinning_stop", "1")
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=opts, providers=providers or ["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises several types for a bad file
            raise ModelLoadError(f"cannot load ONNX model {path}: {exc}") from exc
        self.info = self._read_info(path)
        # The conditions the graph runs (a fused-only export has just the fused pass).
        self.conditions = tuple(
            c for c in CONDITIONS if output_name(c, "boxes") in self.info.outputs
        )
        self._output_names = list(output_names(self.conditions))
        if GATE_OUTPUT in self.info.outputs:
            self._output_names.append(GATE_OUTPUT)

    def _read_info(self, path: Path) -> ModelInfo:
        inputs = {i.name: list(i.shape) for i in self.session.get_inputs()}
        outputs = {o.name: list(o.shape) for o in self.session.get_outputs()}
        missing = [n for n in INPUT_NAMES if n not in inputs]
        # A fused-only export (benchmarks) has just the fused outputs; the service needs all.
        missing += [n for n in output_names((Condition.FUSED,)) if n not in outputs]
        if missing:
            raise ModelLoadError(f"{path} does not follow the ONNX contract; missing {missing}")
        meta = self.session.get_modelmeta().custom_metadata_map
        rgb_shape = inputs[RGB_INPUT]

        def _int(key: str, fallback: Any) -> int:
            value = meta.get(key, fallback)
            try:
                return int(value)
            except (TypeError, ValueError) as exc:
                raise ModelLoadError(f"{path}: metadata {key}={value!r} is not an integer") from exc

        if METADATA_KEY in meta:
            try:
                preprocessing = PreprocessParams.from_json(meta[METADATA_KEY])
            except ValueError as exc:
                raise ModelLoadError(f"{path}: metadata {METADATA_KEY} {exc}") from exc
        else:  # exported before the metadata (the bundled 0.3.0): trained with the defaults
            log.warning(
                "%s has no %s metadata: preprocessing with the defaults every model exported "
                "without it was trained with",
                path,
                METADATA_KEY,
            )
            preprocessing = PreprocessParams()
        return ModelInfo(
            path=str(path),
            name=meta.get("name", path.stem),
            version=meta.get("version", "unknown"),
            variant=meta.get("variant", "unknown"),
            precision="int8" if meta.get("quantization") == "int8-qdq" else "float32",
            input_height=_int("input_height", rgb_shape[2]),
            input_width=_int("input_width", rgb_shape[3]),
            mask_size=_int("mask_size", 28),
            input_stride=_int("input_stride", None) if "input_stride" in meta else None,
            score_threshold=float(meta.get("score_threshold", 0.5)),
            inputs=inputs,
            outputs=outputs,
            preprocessing=preprocessing,
        )

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:
        """rgb float32 [3, H, W] and depth float32 [H, W] at the model size; None = absent.

        ``presence`` is (rgb, depth), as ``Condition.presence``. Returns every pass the graph
        has, keyed by ``Condition``, in model-input pixels. An absent modality is fed zeros of
        the present one's size (a dynamic-input model takes any size ``letterbox`` gives)."""
        if rgb is not None:
            h, w = rgb.shape[1:]
        elif depth is not None:
            h, w = depth.shape
        else:
            h, w = self.info.input_height, self.info.input_width
        feeds = {
            RGB_INPUT: (rgb if rgb is not None else np.zeros((3, h, w), np.float32))[None],
            DEPTH_INPUT: (depth if depth is not None else np.zeros((h, w), np.float32))[None, None],
            PRESENCE_INPUT: np.asarray(presence, dtype=np.float32),
        }
        values = dict(
            zip(self._output_names, self.session.run(self._output_names, feeds), strict=True)
        )
        m = self.info.mask_size
        passes = {
            c: PassOutput(
                boxes=values[output_name(c, "boxes")].reshape(-1, 4),
                scores=values[output_name(c, "scores")].reshape(-1),
                masks=values[output_name(c, "masks")].reshape(-1, m, m),
            )
            for c in self.conditions
        }
        return ModelOutput(passes, values.get(GATE_OUTPUT))

    def warmup(self, runs: int) -> None:
        """Run the model on synthetic input so the first request does not pay for allocation."""
        h, w = self.info.input_height, self.info.input_width
        rng = np.random.default_rng(0)
        rgb = rng.standard_normal((3, h, w), dtype=np.float32)
        depth = rng.random((h, w), dtype=np.float32)
        for _ in range(runs):
            self.run(rgb, depth, Condition.FUSED.presence)

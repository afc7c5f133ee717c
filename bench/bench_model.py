"""Model latency, measured side by side in one run (this machine is noisy: read the ratios).

For one checkpoint, at its input size, on real scenes:

- fused-only pass in onnxruntime (goal <= 0.15 s on 2 cores)
- MC-scored call: fused + RGB-only + depth-only passes sharing backbones, one ONNX call
  (goal <= 1.5x fused-only)
- three independent full passes (the naive way to get the same three outputs, ~3x)
- eager torch vs onnxruntime, fused-only and MC-scored (goal: onnxruntime >= 1.5x faster)
- both exports again with GroupNorm in torch's own ONNX form, against ours (model/norm.py)
- INT8: both exports in torch's GroupNorm form quantized as `mmrnet quantize` does (calibrated
  on ``--data``), the MC-scored one of our GroupNorm form for comparison, and the
  shipped INT8 file if there is one (goal: MC-scored >= 1.6x faster than float, and
  <= 1.5x the INT8 fused-only pass)

Timings are interleaved round-robin so that background load hits every variant alike.

    .venv/bin/python bench/bench_model.py [--checkpoint runs/default/last.pt] [--reps 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _timing import TIMED_PER_ROUND, interleaved_times, machine  # noqa: E402

from model_export.checkpoint.load import load_checkpoint  # noqa: E402
from model_export.checkpoint.meta import (  # noqa: E402
    add_test_time_arguments,
    test_time_overrides,
)
from model_export.data.dataset import BinPickingDataset  # noqa: E402
from model_export.evaluation.predict import OnnxPredictor, TorchPredictor  # noqa: E402
from model_export.export.graph import export_onnx  # noqa: E402
from model_export.model import MMRNet  # noqa: E402
from model_export.model.norm import torch_onnx_form  # noqa: E402
from model_export.quantization.cli import calibration_feeds, quantize  # noqa: E402
from service.contract import CONDITIONS, Condition  # noqa: E402

PRESENCES = tuple(np.asarray(c.presence, np.float32) for c in CONDITIONS)
BOTH = np.asarray(Condition.FUSED.presence, np.float32)
OURS_INT8 = "MC-scored, INT8 of our GroupNorm export"


def export_both(model: MMRNet, folder: Path, threads: int) -> tuple[OnnxPredictor, OnnxPredictor]:
    """The fused-only and the MC-scored (three-pass) export of ``model``, loaded."""
    folder.mkdir(parents=True, exist_ok=True)
    fused_path, mc_path = folder / "fused.onnx", folder / "mc.onnx"
    export_onnx(model, fused_path, (Condition.FUSED,), "bench", "0")
    export_onnx(model, mc_path, CONDITIONS, "bench", "0")
    return OnnxPredictor(fused_path, threads), OnnxPredictor(mc_path, threads)


def int8_of(predictor: OnnxPredictor, scenes: BinPickingDataset, threads: int) -> OnnxPredictor:
    """``predictor``'s model quantized as `mmrnet quantize` does, loaded."""
    source = Path(predictor.model.info.path)
    out = source.with_name(f"{source.stem}.int8.onnx")
    quantize(source, out, calibration_feeds(scenes), ())
    return OnnxPredictor(out, threads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", type=Path, default=REPO / "models/mmrnet_default.weights.pt"
    )
    parser.add_argument(
        "--shipped-int8",
        type=Path,
        default=REPO / "models/mmrnet_default.int8.onnx",
        help="the INT8 model file to time beside the bench's own quantization (if it exists)",
    )
    parser.add_argument("--data", type=Path, default=REPO / "tests/data/sample")
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    add_test_time_arguments(parser)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    print(machine())
    model, _ = load_checkpoint(args.checkpoint, test_time_overrides(args))
    c = model.config
    with tempfile.TemporaryDirectory() as tmp:
        fused, mc = export_both(model, Path(tmp), args.threads)
        # The same model with GroupNorm in torch's own export form (InstanceNormalization).
        with torch_onnx_form():
            fused_torch_gn, mc_torch_gn = export_both(model, Path(tmp) / "torch_gn", args.threads)
        eager = TorchPredictor(model, conditions=(Condition.FUSED,))
        eager_mc = TorchPredictor(model)
        scenes = BinPickingDataset(args.data, (c.input_height, c.input_width))
        # INT8 as `mmrnet quantize` makes it (torch's GroupNorm form), and of our form.
        fused_int8, mc_int8 = (
            int8_of(p, scenes, args.threads) for p in (fused_torch_gn, mc_torch_gn)
        )
        mc_ours_int8 = int8_of(mc, scenes, args.threads)
        sample = scenes[0]
        x = (sample.rgb, sample.depth)

        variants: dict[str, Callable[[], object]] = {
            "fused-only (onnxruntime)": lambda: fused(*x, BOTH),
            "MC-scored: 3 passes, shared backbones": lambda: mc(*x, BOTH),
            "3 independent full passes": lambda: [fused(*x, p) for p in PRESENCES],
            "fused-only (eager torch)": lambda: eager(*x, BOTH),
            "MC-scored (eager torch)": lambda: eager_mc(*x, BOTH),
            "fused-only, torch's GroupNorm export": lambda: fused_torch_gn(*x, BOTH),
            "MC-scored, torch's GroupNorm export": lambda: mc_torch_gn(*x, BOTH),
            "fused-only, INT8": lambda: fused_int8(*x, BOTH),
            "MC-scored, INT8": lambda: mc_int8(*x, BOTH),
            OURS_INT8: lambda: mc_ours_int8(*x, BOTH),
        }
        if args.shipped_int8.is_file():
            shipped = OnnxPredictor(args.shipped_int8, args.threads)
            variants[f"MC-scored, {args.shipped_int8.name}"] = lambda: shipped(*x, BOTH)
        times = interleaved_times(variants, args.reps)
        n = len(mc(*x, BOTH).passes[Condition.FUSED].scores)

    med = {name: statistics.median(t) for name, t in times.items()}
    base = med["fused-only (onnxruntime)"]
    print(f"{c.variant} model, {c.rpn_post_nms_test} proposals, input {c.input_height}x"
          f"{c.input_width}, {args.threads} threads, {args.reps} interleaved rounds of "
          f"{TIMED_PER_ROUND} timed calls, "
          f"{n} fused detections on the scene")  # fmt: skip
    print(f"{'variant':40s} {'median ms':>10s} {'x fused':>8s}")
    for name, m in med.items():
        print(f"{name:40s} {m * 1000:10.1f} {m / base:8.2f}")
    print()
    print(f"fused-only pass: {base:.3f} s (goal <= 0.15 s)")
    mc_name = "MC-scored: 3 passes, shared backbones"
    mc_ratio = med[mc_name] / base
    print(f"MC-scored / fused-only: {mc_ratio:.2f}x (goal <= 1.5x)")
    print(f"3 independent passes / fused-only: {med['3 independent full passes'] / base:.2f}x")
    eager_mc = med["MC-scored (eager torch)"] / med[mc_name]
    print(
        f"eager torch / onnxruntime: fused-only {med['fused-only (eager torch)'] / base:.2f}x, "
        f"MC-scored {eager_mc:.2f}x (goal >= 1.5x)"
    )
    torch_gn = med["fused-only, torch's GroupNorm export"] / base
    torch_gn_mc = med["MC-scored, torch's GroupNorm export"] / med[mc_name]
    print(
        f"torch's GroupNorm export / ours: fused-only {torch_gn:.2f}x, MC-scored {torch_gn_mc:.2f}x"
    )

    int8_mc = med["MC-scored, INT8"]
    print(
        f"INT8: MC-scored {med[mc_name] / int8_mc:.2f}x faster than float (goal >= 1.6x), "
        f"{int8_mc / med['fused-only, INT8']:.2f}x its own fused-only pass (goal <= 1.5x); "
        f"of our GroupNorm export {med[mc_name] / med[OURS_INT8]:.2f}x faster"
    )
    if args.shipped_int8.is_file():
        shipped_mc = med[f"MC-scored, {args.shipped_int8.name}"]
        print(f"{args.shipped_int8.name}: MC-scored {med[mc_name] / shipped_mc:.2f}x faster")


if __name__ == "__main__":
    main()

"""Our model against the peers a user would compare it with, side by side in one run.

Every variant runs the repo's sample scene at our model's input size (240x320), with the same
intra-op threads (``--threads``: torch.set_num_threads and onnxruntime's intra_op_num_threads),
and is printed as a ratio to our fused-only pass:

- ours, fused-only pass in onnxruntime: the reference (1.00)
- ours, the MC-scored call: fused + RGB-only + depth-only passes in one ONNX graph
- ours, three separate passes: the fused-only graph called once per condition's presence (the
  naive way to get the same three outputs)
- ours in eager torch, fused-only and MC-scored, for context
- torchvision's Mask R-CNN ResNet-50-FPN, eager and exported to ONNX (opset 17, TorchScript
  exporter, as ours). Random weights: timing only. Its transform is set to run at exactly our
  input size, and box_score_thresh 0.0 makes it always return its detections_per_img
  detections, so that its mask head runs in full whatever the random scores.

Timings are interleaved round-robin (bench/_timing.py, as bench_model.py), so that background
load hits every variant alike; no round starts once --max-seconds have passed since the start.

    nice -n 15 .venv/bin/python bench/bench_peers.py [--reps 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torchvision
from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _timing import TIMED_PER_ROUND, interleaved_times, machine  # noqa: E402
from bench_model import BOTH, PRESENCES, export_both  # noqa: E402

from model_export.checkpoint.load import load_checkpoint  # noqa: E402
from model_export.checkpoint.meta import (  # noqa: E402
    add_test_time_arguments,
    test_time_overrides,
)
from model_export.data.dataset import BinPickingDataset  # noqa: E402
from model_export.evaluation.predict import TorchPredictor  # noqa: E402
from model_export.export.graph import MASK_SIZE, OPSET  # noqa: E402
from service.contract import Condition  # noqa: E402
from service.perception.preprocess import PreprocessParams  # noqa: E402

REFERENCE = "ours: fused-only (onnxruntime)"
MC = "ours: MC-scored call, 3 passes in one graph"
PEER_EAGER = "torchvision R50-FPN (eager torch)"
PEER_ONNX = "torchvision R50-FPN (onnxruntime)"
PEER_OUTPUTS = ["boxes", "labels", "scores", "masks"]
# The transform pads to a multiple of this by default (240 -> 256); 1 keeps our exact size.
# The R50-FPN runs at any size: its FPN upsamples to each lateral's own shape.
PEER_SIZE_DIVISIBLE = 1


def peer_model(height: int, width: int, num_classes: int) -> MaskRCNN:
    """torchvision's Mask R-CNN ResNet-50-FPN, random weights, running at ``height`` x ``width``
    (min_size/max_size chosen so that the transform's resize is the identity)."""
    torch.manual_seed(0)
    return maskrcnn_resnet50_fpn(
        weights=None,
        weights_backbone=None,
        num_classes=num_classes,
        min_size=min(height, width),
        max_size=max(height, width),
        size_divisible=PEER_SIZE_DIVISIBLE,
        box_score_thresh=0.0,
    ).eval()


def peer_session(
    model: MaskRCNN, image: torch.Tensor, path: Path, threads: int
) -> ort.InferenceSession:
    """``model`` exported to ``path`` and loaded in onnxruntime with the session options that
    the service's OnnxModel gives ours, so that the two graphs run alike."""
    with warnings.catch_warnings():
        # Tracer warnings about torchvision's data-dependent shapes, which its own ONNX
        # export path expects; they would bury the progress lines.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            ([image],),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            input_names=["image"],
            output_names=PEER_OUTPUTS,
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.force_spinning_stop", "1")
    # Errors only: the mask-paste loop warns on every iteration that its output outgrows the
    # traced shape (one mask at export time), which is how a loop's output is meant to grow.
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def main() -> None:
    start = time.perf_counter()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", type=Path, default=REPO / "models/mmrnet_default.weights.pt"
    )
    parser.add_argument("--data", type=Path, default=REPO / "tests/data/sample")
    parser.add_argument("--reps", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=2, help="intra-op threads, every variant")
    parser.add_argument(
        "--max-seconds",
        type=float,
        default=900.0,
        help="no timing round starts after this long from the start (exports included)",
    )
    parser.add_argument(
        "--peer-classes",
        type=int,
        help="torchvision's num_classes (default: ours, class-agnostic; its COCO default 91 "
        "with box_score_thresh 0 puts 90 x 1000 candidate boxes through NMS)",
    )
    add_test_time_arguments(parser)
    args = parser.parse_args()

    def progress(message: str) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {message}", file=sys.stderr, flush=True)

    torch.set_num_threads(args.threads)
    progress(f"loading {args.checkpoint}")
    model, _ = load_checkpoint(args.checkpoint, test_time_overrides(args))
    c = model.config
    h, w = c.input_height, c.input_width
    peer_classes = args.peer_classes or c.num_classes
    sample = BinPickingDataset(args.data, (h, w))[0]
    x = (sample.rgb, sample.depth)
    # The same pixels on the [0, 1] scale: torchvision's transform normalises them itself.
    p = PreprocessParams()
    mean, std = (np.asarray(v, np.float32)[:, None, None] for v in (p.rgb_mean, p.rgb_std))
    image = torch.from_numpy(sample.rgb * std + mean)

    with tempfile.TemporaryDirectory() as tmp:
        progress("exporting ours: fused-only and MC-scored graphs")
        fused, mc = export_both(model, Path(tmp), args.threads)
        eager = TorchPredictor(model, conditions=(Condition.FUSED,))
        eager_mc = TorchPredictor(model)
        peer = peer_model(h, w, peer_classes)

        def peer_eager() -> list[dict[str, torch.Tensor]]:
            with torch.inference_mode():
                return peer([image])

        variants: dict[str, Callable[[], object]] = {
            REFERENCE: lambda: fused(*x, BOTH),
            MC: lambda: mc(*x, BOTH),
            "ours: 3 separate passes, fused-only graph x3": lambda: [
                fused(*x, q) for q in PRESENCES
            ],
            "ours: fused-only (eager torch)": lambda: eager(*x, BOTH),
            "ours: MC-scored (eager torch)": lambda: eager_mc(*x, BOTH),
            PEER_EAGER: peer_eager,
        }
        progress(f"exporting torchvision's Mask R-CNN R50-FPN to ONNX (opset {OPSET})")
        try:
            session = peer_session(peer, image, Path(tmp) / "peer.onnx", args.threads)
        except Exception as exc:  # the exporter and onnxruntime raise many types
            onnx_failed = f"{type(exc).__name__}: {exc}"
            progress(f"torchvision ONNX export failed, timing it eager only: {onnx_failed}")
        else:
            onnx_failed = None
            feeds = {"image": image.numpy()}
            variants[PEER_ONNX] = lambda: session.run(PEER_OUTPUTS, feeds)

        progress(f"warm-up, then {args.reps} interleaved rounds of {len(variants)} variants")
        times = interleaved_times(
            variants,
            args.reps,
            deadline=start + args.max_seconds,
            progress=lambda done: progress(f"round {done}/{args.reps} done"),
        )
        n_ours = len(fused(*x, BOTH).passes[Condition.FUSED].scores)
        n_peer = f"{len(peer_eager()[0]['scores'])} detections (eager)"
        if onnx_failed is None:
            n_peer += f", {len(session.run(['scores'], feeds)[0])} (onnxruntime)"

    rounds = len(times[REFERENCE]) // TIMED_PER_ROUND
    stopped = f" (stopped by --max-seconds {args.max_seconds:g})" if rounds < args.reps else ""
    rpn, roi = peer.rpn, peer.roi_heads
    print(
        f"{machine()}; torch {torch.__version__}, torchvision {torchvision.__version__}, "
        f"onnxruntime {ort.__version__}; {args.threads} intra-op threads for every variant"
    )
    print(f"input {h}x{w}; {rounds} interleaved rounds of {TIMED_PER_ROUND} timed calls{stopped}")
    print(
        f"ours ({c.variant}, {args.checkpoint.name}): {c.rpn_pre_nms_test} proposals per level "
        f"before NMS, {c.rpn_post_nms_test} after, score threshold {c.score_threshold}, at most "
        f"{c.detections_per_image} detections; {n_ours} fused detections on the scene, "
        f"{MASK_SIZE}x{MASK_SIZE} RoI masks"
    )
    print(
        f"torchvision maskrcnn_resnet50_fpn (random weights, {peer_classes} classes): "
        f"min_size {min(h, w)}, max_size {max(h, w)}, size_divisible {PEER_SIZE_DIVISIBLE} "
        f"(runs at {h}x{w}: no resize, no padding); {rpn.pre_nms_top_n()} proposals per level "
        f"before NMS, {rpn.post_nms_top_n()} after, box_score_thresh {roi.score_thresh}, "
        f"detections_per_img {roi.detections_per_img}; {n_peer}, masks pasted to {h}x{w} "
        "inside the call"
    )
    if onnx_failed is not None:
        print(f"torchvision ONNX export failed: {onnx_failed}")
    med = {name: statistics.median(t) for name, t in times.items()}
    base = med[REFERENCE]
    print(f"\n{'variant':45s} {'median ms':>10s} {'x fused-only':>13s}")
    for name, m in med.items():
        print(f"{name:45s} {m * 1000:10.1f} {m / base:13.2f}")
    print()
    for name in (PEER_EAGER, PEER_ONNX):
        if name in med:
            print(f"{name} / our MC-scored call: {med[name] / med[MC]:.1f}x")


if __name__ == "__main__":
    main()

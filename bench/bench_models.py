"""Several exported models' MC-scored calls, side by side in one run (read the ratios).

Each model gets the same real scenes the way the service feeds them (``ModelInfo.letterbox``: a
fixed-input model letterboxed into its input, a dynamic-input one at the scene's own aspect
ratio), as one onnxruntime run of every pass, interleaved round-robin so that background load
hits every model alike. The first model is the reference of the ratios. An older bundled model
is in git: ``git show 84709cf:models/mmrnet_default.onnx > /tmp/mmrnet_0.2.0.onnx``.

    .venv/bin/python bench/bench_models.py models/mmrnet_lite0.onnx models/mmrnet_default.onnx \\
        /tmp/mmrnet_0.2.0.onnx [--data data/test] [--scenes 12] [--reps 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _timing import interleaved_times, machine  # noqa: E402

from model_export.data.dataset import BinPickingDataset  # noqa: E402
from service.contract import Condition  # noqa: E402
from service.inference.session import OnnxModel  # noqa: E402


def scene_inputs(model: OnnxModel, data: Path, scenes: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The model's (rgb, depth) inputs for the first ``scenes`` scenes of ``data``."""
    info = model.info
    size = (info.input_height, info.input_width)
    dataset = BinPickingDataset(data, size, limit=scenes, short_side=info.dynamic_short_side)
    return [(s.rgb, s.depth[0]) for s in (dataset[i] for i in range(len(dataset)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", type=Path, nargs="+", help="ONNX files; the first is the reference")
    ap.add_argument("--data", type=Path, default=REPO / "tests/data/sample")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--reps", type=int, default=10, help="rounds over every model")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    args = ap.parse_args()
    print(machine())
    models = {str(p): OnnxModel(p, intra_op_threads=args.threads) for p in args.models}
    inputs = {name: scene_inputs(m, args.data, args.scenes) for name, m in models.items()}
    both = Condition.FUSED.presence

    def call(name: str) -> None:
        for rgb, depth in inputs[name]:
            models[name].run(rgb, depth, both)

    times = interleaved_times({name: lambda n=name: call(n) for name in models}, args.reps)
    reference = args.models[0].as_posix()
    ref_ms = 1e3 * statistics.median(times[str(args.models[0])]) / len(inputs[str(args.models[0])])
    print(f"MC-scored call (every pass, one run), median over {args.reps} rounds of "
          f"{args.scenes} scenes of {args.data}, {args.threads} threads:")  # fmt: skip
    for name, model in models.items():
        info = model.info
        ms = 1e3 * statistics.median(times[name]) / len(inputs[name])
        shape = "x".join(str(v) for v in inputs[name][0][0].shape[1:])
        print(
            f"  {name}: {info.name} {info.version} ({info.precision}), input {shape}: "
            f"{ms:.1f} ms; {reference} is {ms / ref_ms:.2f}x faster"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

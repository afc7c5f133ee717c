"""Service benchmarks, measured side by side in one run on this machine.

1. Service overhead (decode, health, preprocess, mask paste + RLE, MC, JSON) as a share of
   model time, for a 480x640 upload with PNG and with JPEG RGB (goal <= 10%), and each
   modality's input chain (decode, health, preprocess) timed alone.
2. MC computation (box + mask, two modalities) at 50 fused objects.
3. Requests/s at saturation through real HTTP (uvicorn, one worker) vs the raw model's rate
   in the same configuration (goal >= 0.9), with one pipeline of --threads threads and with
   --threads one-thread pipelines, in alternating rounds (bench/_saturation.py); the CPU a
   served request and a raw run each cost, and the ceiling their ratio sets; and what one HTTP
   round trip adds to the pipeline's own time.
4. The 3D step (centroid, extent, pick point per object, pick order) as a share of a fused
   request's server time at 480x640 with 20 objects (goal <= 5%): its own stage time, and the
   request with intrinsics against the same request without (3D off), interleaved.
5. Upload sizes: each stage of a request at 640x480, 1280x720 and 1944x1200 (interleaved), the
   model input each is fed, and the model's time against the pixels it is fed (a dynamic-input
   model's should grow in proportion, within 10%); what the service adds for a large upload
   (decode, resize, mask paste + RLE at the upload's size) is the rest of the total.

    .venv/bin/python bench/bench_service.py [--model models/mmrnet_default.onnx] [--seconds 15]
        [--rounds 3]
    .venv/bin/python bench/bench_service.py --only-3d     # section 4 alone
    .venv/bin/python bench/bench_service.py --only-sizes  # section 5 alone
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _saturation import http_round_trip, saturation_rounds, serving  # noqa: E402
from _timing import machine  # noqa: E402

from service.api.schemas import SegmentResponse  # noqa: E402
from service.contract import Condition  # noqa: E402
from service.dataplane.decode import rgb_size  # noqa: E402
from service.dataplane.inputs import depth_input, rgb_input  # noqa: E402
from service.dataplane.result import SegmentParams  # noqa: E402
from service.dataplane.rle import masks_to_rles  # noqa: E402
from service.dataplane.segment import run_segment  # noqa: E402
from service.dataplane.timing import StageTimer  # noqa: E402
from service.inference.provenance import file_sha256, load_risk_model  # noqa: E402
from service.inference.session import (  # noqa: E402
    ModelLoadError,
    ModelOutput,
    OnnxModel,
    PassOutput,
)
from service.perception.calibration import Intrinsics  # noqa: E402
from service.perception.consistency import mc_scores  # noqa: E402
from service.perception.risk import RiskModel  # noqa: E402
from service.settings import Settings  # noqa: E402

SAMPLE_INTRINSICS = Intrinsics(286.02055158979795, 286.02055158979795, 159.5, 119.5, 320, 240)


@functools.cache
def load_scene(height: int, width: int, rgb_format: str = ".png") -> tuple[bytes, bytes]:
    """The repo's sample scene resized to ``height`` x ``width``: RGB as ``rgb_format``
    (".png" or ".jpg", quality 90), depth as 16-bit PNG."""
    d = REPO / "tests" / "data" / "sample"
    rgb = cv2.imread(str(d / "rgb.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(d / "depth.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if rgb_format == ".jpg" else []
    rgb_bytes = cv2.imencode(rgb_format, rgb, params)[1].tobytes()
    return rgb_bytes, cv2.imencode(".png", depth)[1].tobytes()


def request_params(settings: Settings, model: OnnxModel) -> SegmentParams:
    """What a request that sets no parameters gets: the service's defaults, as section 3's."""
    return SegmentParams.defaults(settings, model.info.score_threshold)


def interleaved(
    runs: dict[str, Callable[[], dict[str, float]]], reps: int
) -> dict[str, list[dict[str, float]]]:
    """``reps`` rounds of every run in turn (so background load hits all alike), after one
    untimed round that warms caches: the rows each run returned, per run."""
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in runs}
    for i in range(reps + 1):
        for name, run in runs.items():
            row = run()
            if i:
                rows[name].append(row)
    return rows


def medians(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def bench_overhead(
    model: OnnxModel, settings: Settings, risk: RiskModel | None, reps: int
) -> dict[str, dict]:
    """Stage medians of a 480x640 request, per RGB upload format."""
    params = request_params(settings, model)
    runs = {
        fmt: functools.partial(
            _timed_request, model, settings, params, *load_scene(480, 640, fmt), risk
        )
        for fmt in (".png", ".jpg")
    }
    out = {}
    for fmt, rows in interleaved(runs, reps).items():
        med = medians(rows)
        # Per run, then the median: the model's own jitter (+-3 ms) would swamp a difference
        # of two medians.
        med["overhead"] = statistics.median(r["total"] - r["inference"] for r in rows)
        out[fmt] = med
    return out


def bench_input_chains(settings: Settings, model: OnnxModel, reps: int) -> dict[str, dict]:
    """Stage medians (s) of each modality's input chain alone, one after the other: what the
    side-by-side input stage of a 480x640 request is made of."""
    info = model.info
    params = request_params(settings, model)
    png_rgb, depth = load_scene(480, 640, ".png")
    jpeg_rgb, _ = load_scene(480, 640, ".jpg")
    frame = rgb_size(png_rgb, settings.max_pixels)

    def with_total(timer: StageTimer) -> dict[str, float]:
        return {**timer.times, "total": sum(timer.times.values())}

    runs = {
        "RGB PNG": lambda: with_total(rgb_input(png_rgb, frame, settings, info).timer),
        "RGB JPEG": lambda: with_total(rgb_input(jpeg_rgb, frame, settings, info).timer),
        "depth PNG": lambda: with_total(
            depth_input(depth, frame, settings, params.depth_scale, info).timer
        ),
    }
    return {name: medians(rows) for name, rows in interleaved(runs, reps).items()}


def _timed_request(
    model: OnnxModel,
    settings: Settings,
    params: SegmentParams,
    rgb: bytes,
    depth: bytes,
    risk: RiskModel | None = None,
) -> dict[str, float]:
    t0 = time.perf_counter()
    result = run_segment(model, settings, params, rgb, depth, "bench", risk)
    t1 = time.perf_counter()
    body = SegmentResponse.from_result(result)
    t2 = time.perf_counter()
    body.model_dump_json()
    t3 = time.perf_counter()
    return {
        "geometry": 0.0,
        **result.timings,
        "encode": t2 - t1,
        "json": t3 - t2,
        "total": t3 - t0,
        "n_objects": float(len(result.objects)),
        "n_picks": float(len(result.pick_order)),
    }


class PaddedModel:
    """The real model, with its fused pass topped up to ``n`` detections from its RGB-only and
    depth-only passes (real boxes and masks of the same scene; their scores set to the lowest
    fused score). The bundled model finds at most ~19 objects in any simulated scene (17 in
    the sample); the 3D goal is stated at 20. Everything after the model runs on them."""

    def __init__(self, model: OnnxModel, n: int, threshold: float) -> None:
        self.model, self.n, self.info, self.threshold = model, n, model.info, threshold

    def run(
        self, rgb: np.ndarray | None, depth: np.ndarray | None, presence: tuple[float, float]
    ) -> ModelOutput:  # the SegmentationModel protocol
        out = self.model.run(rgb, depth, presence)
        fused = out.passes[Condition.FUSED]
        keep = fused.scores >= self.threshold  # the request's: these are its objects
        extra = [out.passes[c] for c in (Condition.RGB_ONLY, Condition.DEPTH_ONLY)]
        boxes = np.concatenate([fused.boxes[keep], *(p.boxes for p in extra)])[: self.n]
        masks = np.concatenate([fused.masks[keep], *(p.masks for p in extra)])[: self.n]
        low = float(fused.scores[keep].min()) if keep.any() else 0.99
        scores = np.concatenate([fused.scores[keep], np.full(len(boxes), low)])[: len(boxes)]
        passes = dict(out.passes)
        passes[Condition.FUSED] = PassOutput(boxes, scores.astype(np.float32), masks)
        return ModelOutput(passes, out.gate_weights)


def bench_geometry(
    model: OnnxModel, settings: Settings, risk: RiskModel | None, reps: int, n: int = 20
) -> dict[str, float]:
    """The 3D step at 480x640 with ``n`` objects: per run, its stage time over the request's
    server time (the pipeline, the response model and its JSON), and the request with
    intrinsics against the same request without them (3D off), interleaved."""
    rgb, depth = load_scene(480, 640, ".png")
    base = request_params(settings, model)
    padded = PaddedModel(model, n, base.score_threshold)
    on = dataclasses.replace(base, intrinsics=SAMPLE_INTRINSICS)
    run_on = functools.partial(_timed_request, padded, settings, on, rgb, depth, risk)
    run_off = functools.partial(_timed_request, padded, settings, base, rgb, depth, risk)
    run_on(), run_off()  # warm
    on_rows, off_rows = [], []
    for i in range(reps):  # pairs in alternating order (ABBA), so neither always goes first
        if i % 2:
            off_rows.append(run_off())
            on_rows.append(run_on())
        else:
            on_rows.append(run_on())
            off_rows.append(run_off())
    return {
        "n_objects": on_rows[0]["n_objects"],
        "n_picks": statistics.median(r["n_picks"] for r in on_rows),
        "geometry_ms": statistics.median(r["geometry"] for r in on_rows) * 1e3,
        "total_ms": statistics.median(r["total"] for r in on_rows) * 1e3,
        "share": statistics.median(r["geometry"] / r["total"] for r in on_rows),
        # On a shared machine the fastest run is the least disturbed one, stage and request.
        "min_geometry_ms": min(r["geometry"] for r in on_rows) * 1e3,
        "min_total_ms": min(r["total"] for r in on_rows) * 1e3,
        # Paired, round by round: what the 3D adds to the request outside the model (JSON and
        # any indirect cost included); the model's own jitter under load (tens of ms) is left
        # out, it would swamp a difference of a few ms.
        "added_ms": statistics.median(
            (a["total"] - a["inference"] - b["total"] + b["inference"]) * 1e3
            for a, b in zip(on_rows, off_rows, strict=True)
        ),
        "added_share": statistics.median(
            (a["total"] - a["inference"] - b["total"] + b["inference"]) / b["total"]
            for a, b in zip(on_rows, off_rows, strict=True)
        ),
        "json_added_ms": statistics.median(
            (a["encode"] + a["json"] - b["encode"] - b["json"]) * 1e3
            for a, b in zip(on_rows, off_rows, strict=True)
        ),
        "off_geometry_ms": statistics.median(r["geometry"] for r in off_rows) * 1e3,
    }


def print_geometry(g: dict[str, float], reps: int) -> None:
    print(
        f"\n[4] 3D step, 480x640 fused request, {g['n_objects']:.0f} objects "
        f"({g['n_picks']:.0f} in the pick order), median of {reps}:"
    )
    print(
        f"    geometry stage {g['geometry_ms']:.2f} ms of {g['total_ms']:.1f} ms server time = "
        f"{g['share']:.1%} (goal <= 5%); with 3D off the stage takes {g['off_geometry_ms']:.2f} ms"
    )
    print(
        f"    fastest runs: geometry {g['min_geometry_ms']:.2f} ms of {g['min_total_ms']:.1f} ms "
        f"= {g['min_geometry_ms'] / g['min_total_ms']:.1%}"
    )
    print(
        f"    request with intrinsics vs without, paired, outside the model: "
        f"{g['added_ms']:+.2f} ms = {g['added_share']:+.1%} of the request (of which response "
        f"model + JSON {g['json_added_ms']:+.2f} ms)"
    )


def load_risk(settings: Settings) -> tuple[Settings, RiskModel | None]:
    """The model's risk model, as the service loads it; the MC policy when there is none."""
    try:
        return settings, load_risk_model(settings, file_sha256(settings.model_path))
    except ModelLoadError as exc:
        print(f"note: {exc}; using MMRNET_SAFETY_POLICY=mc", file=sys.stderr)
        return settings.model_copy(update={"safety_policy": "mc"}), None


UPLOAD_SIZES = ((480, 640), (720, 1280), (1200, 1944))  # height, width: 4:3, 16:9, 16:10


def bench_sizes(
    model: OnnxModel, settings: Settings, risk: RiskModel | None, reps: int
) -> dict[tuple[int, int], dict[str, float]]:
    """Stage medians (s) of a request per upload size, interleaved, with the model input
    (``input_pixels``) each is fed."""
    params = request_params(settings, model)
    runs = {
        size: functools.partial(_timed_request, model, settings, params, *load_scene(*size), risk)
        for size in UPLOAD_SIZES
    }
    out = {}
    for (h, w), rows in interleaved(runs, reps).items():
        box = model.info.letterbox(w, h, settings.input_short_side)
        out[(h, w)] = {**medians(rows), "input_pixels": box.input_width * box.input_height}
        out[(h, w)]["input"] = f"{box.input_height}x{box.input_width}"  # type: ignore[assignment]
    return out


def print_sizes(sizes: dict[tuple[int, int], dict[str, float]], reps: int) -> None:
    print(f"\n[5] upload sizes, RGB PNG + 16-bit PNG depth, median of {reps} (ms):")
    print("    " + f"{'stage':12s}" + "".join(f"{f'{w}x{h}':>11s}" for h, w in sizes))
    stages = ("decode", "health", "preprocess", "inference", "postprocess", "consistency")
    for k in (*stages, "risk", "encode", "json", "total"):
        print("    " + f"{k:12s}" + "".join(f"{r[k] * 1e3:11.1f}" for r in sizes.values()))
    print("    " + f"{'model input':12s}" + "".join(f"{r['input']:>11s}" for r in sizes.values()))
    base = next(iter(sizes.values()))
    for (h, w), r in sizes.items():
        pixels = r["input_pixels"] / base["input_pixels"]
        model_time = r["inference"] / base["inference"]
        print(
            f"    {w}x{h}: model input {pixels:.2f}x the pixels of 640x480's, model time "
            f"{model_time:.2f}x ({model_time / pixels:.2f} of proportional; goal within 10%); "
            f"the service adds {(r['total'] - r['inference']) * 1e3:.1f} ms "
            f"(decode {r['decode'] * 1e3:.1f}, preprocess {r['preprocess'] * 1e3:.1f}, "
            f"paste + RLE {r['postprocess'] * 1e3:.1f})"
        )


def bench_mc(n: int, reps: int) -> tuple[float, float]:
    """Median ms of (paste + RLE of 3 x n masks at 480x640) and of the MC score itself."""
    rng = np.random.default_rng(0)

    def dets() -> tuple[np.ndarray, np.ndarray]:
        x0, y0 = rng.uniform(0, 280, n), rng.uniform(0, 200, n)
        boxes = np.stack([x0, y0, x0 + rng.uniform(15, 40, n), y0 + rng.uniform(15, 40, n)], 1)
        return boxes.astype(np.float32), rng.random((n, 28, 28)).astype(np.float32)

    sets = [dets() for _ in range(3)]
    encode, score = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = [(b * 2, masks_to_rles(b, m, 480, 640, (2.0, 2.0))[0]) for b, m in sets]
        t1 = time.perf_counter()
        mc_scores(out[0][0], out[0][1], {"rgb": out[1], "depth": out[2]})
        t2 = time.perf_counter()
        encode.append(t1 - t0)
        score.append(t2 - t1)
    return statistics.median(encode) * 1e3, statistics.median(score) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "models" / "mmrnet_default.onnx")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=15.0, help="per throughput measurement")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3, help="raw/served rounds per configuration")
    ap.add_argument("--only-3d", action="store_true", help="run section 4 alone")
    ap.add_argument("--only-sizes", action="store_true", help="run section 5 alone")
    ap.add_argument(
        "--short-side", type=int, help="MMRNET_INPUT_SHORT_SIDE (a dynamic-input model's)"
    )
    args = ap.parse_args()

    settings, risk = load_risk(
        Settings(
            model_path=args.model,
            intra_op_threads=args.threads,
            input_short_side=args.short_side,
        )
    )
    cv2.setNumThreads(settings.opencv_threads)  # as the service's lifespan does
    model = OnnxModel(args.model, intra_op_threads=args.threads)
    model.warmup(2)
    info = model.info
    print(machine())
    print(
        f"model {info.name} {info.version} ({info.variant}), input {info.input_width}x"
        f"{info.input_height}, {args.threads} intra-op threads, {os.cpu_count()} CPUs"
    )
    if args.only_3d:
        print_geometry(bench_geometry(model, settings, risk, args.reps), args.reps)
        return 0
    if args.only_sizes:
        print_sizes(bench_sizes(model, settings, risk, args.reps), args.reps)
        return 0

    overhead = bench_overhead(model, settings, risk, args.reps)
    png, jpg = overhead[".png"], overhead[".jpg"]
    print(
        f"\n[1] 480x640 request, {png['n_objects']:.0f} objects, 16-bit PNG depth, median of "
        f"{args.reps} (ms):"
    )
    print(f"    {'stage':12s} {'RGB PNG':>8s} {'RGB JPEG':>9s}")
    stages = ("decode", "health", "preprocess", "inference", "postprocess", "consistency", "risk")
    for k in (*stages, "encode", "json", "total"):
        print(f"    {k:12s} {png[k] * 1e3:8.2f} {jpg[k] * 1e3:9.2f}")
    for name, o in (("RGB PNG", png), ("RGB JPEG", jpg)):
        print(
            f"    service overhead, {name}: {o['overhead'] * 1e3:.2f} ms = "
            f"{o['overhead'] / o['inference']:.1%} of model time (goal <= 10%)"
        )

    chains = bench_input_chains(settings, model, args.reps)
    print("    each input chain alone (ms):")
    for name, c in chains.items():
        print(
            f"      {name:10s} decode {c['decode'] * 1e3:5.2f}  health {c['health'] * 1e3:5.2f}  "
            f"preprocess {c['preprocess'] * 1e3:5.2f}  total {c['total'] * 1e3:5.2f}"
        )

    enc, mc = bench_mc(50, args.reps)
    print(
        f"\n[2] 50 fused objects + 50 per modality at 480x640: mask paste + RLE of all three "
        f"passes {enc:.2f} ms; MC score (box + mask) {mc:.2f} ms"
    )

    geometry = bench_geometry(model, settings, risk, args.reps)
    sizes = bench_sizes(model, settings, risk, args.reps)

    # The raw model runs on this upload's own tensors, so its heads see the served detections.
    rgb_bytes, depth_bytes = load_scene(480, 640)
    frame = rgb_size(rgb_bytes, settings.max_pixels)
    inputs = (
        rgb_input(rgb_bytes, frame, settings, info).model_input,
        depth_input(depth_bytes, frame, settings, None, info).model_input,
    )
    files = {"rgb": ("rgb.png", rgb_bytes), "depth": ("depth.png", depth_bytes)}
    del model  # its memory: the server and the raw model load their own sessions
    print(f"\n[3] saturation, {args.clients} clients, one uvicorn worker (goal: >= 0.9 of raw)")
    # Latency-first (one pipeline using every thread) vs throughput-first (one pipeline per
    # core, single-threaded): MMRNET_MAX_CONCURRENCY x MMRNET_INTRA_OP_THREADS, each against
    # the raw model in the same configuration, measured in turn.
    configs = ((1, args.threads), (args.threads, 1))
    for concurrency, threads in configs:
        name = f"max_concurrency {concurrency} x {threads} intra-op threads"
        raw_model = OnnxModel(args.model, intra_op_threads=threads)
        raw_model.warmup(1)
        policy = settings.safety_policy
        with serving(args.model, threads, concurrency, args.clients * 2, policy) as (base, pid):
            if concurrency == 1:
                wall, added = http_round_trip(base, files, args.reps)
                print(
                    f"    one request at a time: {wall:.1f} ms at the client, {added:.1f} ms "
                    "more than the pipeline's timings_ms.total (HTTP, multipart, JSON)"
                )
            rounds = saturation_rounds(
                base, pid, raw_model, concurrency, inputs, files, args.seconds, args.clients,
                args.rounds,
            )  # fmt: skip
        del raw_model
        print(f"    {name}, {len(rounds)} rounds of raw model then HTTP, {args.seconds:g} s each:")
        for r in rounds:
            print(
                f"      raw {r.raw.per_s:.2f} runs/s ({r.raw.cpu_s * 1e3:.0f} ms CPU a run), "
                f"served {r.served.per_s:.2f} requests/s (server {r.served.cpu_s * 1e3:.0f} + "
                f"load generator {r.served.client_cpu_s * 1e3:.0f} ms CPU a request; codes "
                f"{r.served.codes}): {r.ratio:.2f} of raw, CPU ceiling {r.ceiling:.2f}"
            )
        # Both sides fill the cores, so CPU per unit bounds the ratio: what a request spends
        # beyond the model's run is taken from the model.
        print(
            f"    {name}: served/raw {statistics.median(r.ratio for r in rounds):.2f} "
            f"(median; goal >= 0.9), the CPU allows "
            f"{statistics.median(r.ceiling for r in rounds):.2f}"
        )
    print_geometry(geometry, args.reps)
    print_sizes(sizes, args.reps)
    return 0


if __name__ == "__main__":
    sys.exit(main())

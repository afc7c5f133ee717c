"""Parallel, resumable, deterministic dataset generation in the layout of docs/contracts.md s.1.

Each finished scene leaves ``DIR/rgb/<i>.png``, ``DIR/depth/<i>.png`` and then, last and
atomically, a sidecar ``DIR/.parts/<i>.json``. A scene counts as done only when its sidecar
exists, so an interrupted run resumes by skipping those and redoing the rest. At the end the
sidecars are merged, in scene order, into ``DIR/annotations.json``. The sidecars are kept so a
later run with a larger ``--scenes`` extends the dataset (scene ``i`` does not depend on N).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from model_export.sim.cell import Cell, draw_cell
from model_export.sim.plan import split_scene
from model_export.sim.pools import SPLITS, check_size, pool_description

FORMAT_VERSION = 3  # bump when a change would make old sidecars inconsistent with new scenes
PARTS_DIR = ".parts"


class SimError(RuntimeError):
    """A generation request that cannot be honoured (bad arguments, mismatched resume)."""


def _dump(obj: Any) -> str:
    # Sorted keys and fixed separators: the same content always gives the same bytes.
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _atomic_write_png(path: Path, image: np.ndarray) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")  # cv2 picks the encoder from the extension
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)


def generator_name() -> str:
    """Recorded in ``info.generator``: what produced the data."""
    try:
        pb = metadata.version("pybullet")
    except metadata.PackageNotFoundError:
        pb = "unknown"
    return f"mmrnet sim v{FORMAT_VERSION} (pybullet {pb}, ER_TINY_RENDERER)"


def encode_objects(objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Masks -> COCO compressed RLE, bbox and area (annotation fields without ids)."""
    from pycocotools import mask as mask_utils

    anns = []
    for obj in objects:
        m = np.asfortranarray(obj["mask"].astype(np.uint8))
        rle = mask_utils.encode(m)
        anns.append(
            {
                "segmentation": {
                    "size": [int(rle["size"][0]), int(rle["size"][1])],
                    "counts": rle["counts"].decode("ascii"),
                },
                "bbox": [float(v) for v in mask_utils.toBbox(rle)],
                "area": int(mask_utils.area(rle)),
                "iscrowd": 0,
                "category_id": 1,
                "material": obj["material"],
                "object_id": int(obj["object_id"]),
                "kind": obj["kind"],
                "pose": {k: [round(float(x), 6) for x in v] for k, v in obj["pose"].items()},
                "visible_centroid_m": [round(float(x), 6) for x in obj["visible_centroid_m"]],
                "visible_normal": (
                    [round(float(x), 6) for x in obj["visible_normal"]]
                    if obj.get("visible_normal") is not None
                    else None
                ),
                # Cell scenes only: which catalogue product this is (a split's has no key).
                **({"catalogue_item": obj["catalogue_item"]} if "catalogue_item" in obj else {}),
            }
        )
    return anns


# -- worker side -------------------------------------------------------------------------------

_SIM: Any = None  # the per-process SceneSimulator (one pybullet client per worker)
_CELL: Cell | None = None  # the cell being generated, drawn once per worker
_JOB: dict[str, Any] = {}


def _init_worker(job: dict[str, Any], ignore_sigint: bool) -> None:
    global _SIM, _CELL
    if ignore_sigint:
        # The parent handles Ctrl-C and terminates the pool; finished scenes stay on disk.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    from model_export.sim.scene import SceneSimulator

    # One thread per worker: the workers are the parallelism, extra OpenCV threads only contend.
    cv2.setNumThreads(1)

    _JOB.clear()
    _JOB.update(job)
    _CELL = draw_cell(job["seed"], job["split"], job["cell"]) if "cell" in job else None
    _SIM = SceneSimulator(scratch_dir=job["scratch"])


def _close_worker() -> None:
    global _SIM
    if _SIM is not None:
        _SIM.close()
        _SIM = None


def _render_one(index: int) -> tuple[int, dict[str, float]]:
    """Render scene ``index`` and write its PNGs, then its sidecar. Returns timings."""
    out = Path(_JOB["out"])
    if _CELL is None:
        rng, plan = split_scene(_JOB["seed"], _JOB["split"], index)
    else:
        rng, plan = _CELL.scene(index)
    res = _SIM.render(rng, plan, _JOB["height"], _JOB["width"])
    t0 = time.perf_counter()
    name = f"{index:06d}.png"
    _atomic_write_png(out / "rgb" / name, np.ascontiguousarray(res.rgb[:, :, ::-1]))
    _atomic_write_png(out / "depth" / name, res.depth_mm)
    part = {
        "index": index,
        "image": {
            "file_name": f"rgb/{name}",
            "depth_file_name": f"depth/{name}",
            "width": _JOB["width"],
            "height": _JOB["height"],
            "intrinsics": res.intrinsics,
            "camera_to_world": res.camera_to_world,
            "depth_unit_m": 0.001,
        },
        "annotations": encode_objects(res.objects),
    }
    _atomic_write_text(out / PARTS_DIR / f"{index:06d}.json", _dump(part))
    timings = dict(res.timings)
    timings["write"] = time.perf_counter() - t0
    timings["objects"] = float(len(res.objects))
    return index, timings


# -- parent side -------------------------------------------------------------------------------


def _check_config(out: Path, config: dict[str, Any]) -> None:
    """Refuse to resume into a folder generated with other settings (it would mix datasets)."""
    path = out / PARTS_DIR / "config.json"
    if path.exists():
        old = json.loads(path.read_text(encoding="utf-8"))
        if old != config:
            # Over both key sets: a cell folder resumed without --cell names its cell too.
            diff = ", ".join(
                f"{k}: {old.get(k)!r} -> {config.get(k)!r}"
                for k in sorted(old.keys() | config.keys())
                if old.get(k) != config.get(k)
            )
            raise SimError(
                f"{out} holds scenes generated with other settings ({diff}); "
                "use another --out or delete that folder"
            )
    else:
        _atomic_write_text(path, _dump(config))


def pending_scenes(out: Path, num_scenes: int) -> list[int]:
    """Scene indices in [0, num_scenes) whose sidecar is missing."""
    parts = out / PARTS_DIR
    return [i for i in range(num_scenes) if not (parts / f"{i:06d}.json").exists()]


def _run_serial(job: dict[str, Any], todo: list[int]) -> Iterator[tuple[int, dict[str, float]]]:
    _init_worker(job, ignore_sigint=False)
    try:
        for i in todo:
            yield _render_one(i)
    finally:
        _close_worker()


def _run_pool(
    job: dict[str, Any], todo: list[int], workers: int
) -> Iterator[tuple[int, dict[str, float]]]:
    # Not fork: a parent that has run OpenCV or onnxruntime threads (a test session, a notebook)
    # can hand a forked worker a lock held by a thread that does not exist there: the workers
    # then hang. The fork server is a clean process that forks the workers instead.
    ctx = mp.get_context("forkserver" if sys.platform.startswith("linux") else "spawn")
    pool = ctx.Pool(workers, initializer=_init_worker, initargs=(job, True))
    try:
        yield from pool.imap_unordered(_render_one, todo, chunksize=1)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def merge_annotations(out: Path, config: dict[str, Any], num_scenes: int) -> dict[str, Any]:
    """Merge the sidecars of scenes 0..num_scenes-1 into DIR/annotations.json (atomically)."""
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    ann_id = 1  # COCO evaluation treats annotation id 0 as "no match": start at 1
    for i in range(num_scenes):
        part = json.loads((out / PARTS_DIR / f"{i:06d}.json").read_text(encoding="utf-8"))
        image = {"id": i, **part["image"]}
        images.append(image)
        for ann in part["annotations"]:
            annotations.append({"id": ann_id, "image_id": i, **ann})
            ann_id += 1
    info = {
        "split": config["split"],
        "seed": config["seed"],
        "num_scenes": num_scenes,
        "height": config["height"],
        "width": config["width"],
        "object_pool": pool_description(config["split"]),
        "generator": config["generator"],
    }
    if "cell" in config:  # a split's info has no such key: its annotations.json is unchanged
        info["cell"] = draw_cell(config["seed"], config["split"], config["cell"]).record()
    coco = {
        "info": info,
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "object"}],
    }
    _atomic_write_text(out / "annotations.json", _dump(coco))
    return coco


def generate(
    out: str | os.PathLike[str],
    split: str,
    num_scenes: int,
    seed: int,
    height: int = 240,
    width: int = 320,
    workers: int = 2,
    progress: bool = True,
    on_scene: Callable[[int, dict[str, float]], None] | None = None,
    limit: int | None = None,
    cell: int | None = None,
) -> Path:
    """Generate (or resume) a dataset; return the path of annotations.json.

    ``cell``: the scenes of that cell (model_export/sim/cell.py) of ``split``, a shifted one,
    instead of the split's own. ``limit`` renders at most that many pending scenes and skips the
    merge (used by tests and to stop early on purpose); ``on_scene`` is called with each finished
    scene's timings.
    """
    if split not in SPLITS:
        raise SimError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if num_scenes < 1:
        raise SimError("--scenes must be at least 1")
    if workers < 1:
        raise SimError("--workers must be at least 1")
    try:
        check_size(height, width)
        if cell is not None:
            draw_cell(seed, split, cell)  # a split or id a cell cannot have is refused here
    except ValueError as exc:
        raise SimError(str(exc)) from None
    out_path = Path(out)
    for sub in ("rgb", "depth", PARTS_DIR):
        (out_path / sub).mkdir(parents=True, exist_ok=True)
    config = {
        "split": split,
        "seed": int(seed),
        "height": int(height),
        "width": int(width),
        "generator": generator_name(),
        # Only for a cell: a split's config.json stays as it was, so its folders resume.
        **({} if cell is None else {"cell": int(cell)}),
    }
    _check_config(out_path, config)
    # A run killed mid-write can leave *.tmp files (never a truncated final file): drop them.
    for sub in ("rgb", "depth", PARTS_DIR):
        for stale in (out_path / sub).glob("*.tmp*"):
            stale.unlink(missing_ok=True)
    todo = pending_scenes(out_path, num_scenes)
    partial = limit is not None and limit < len(todo)
    if limit is not None:
        todo = todo[:limit]
    workers = min(workers, max(1, len(todo)))
    # The parent owns the scratch folder: pool workers exit without running any cleanup.
    scratch = tempfile.mkdtemp(prefix="mmrnet-sim-")
    job = {"out": str(out_path), "scratch": scratch, **config}
    try:
        _run_all(job, todo, workers, progress, on_scene)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    if partial:
        return out_path / "annotations.json"
    merge_annotations(out_path, config, num_scenes)
    return out_path / "annotations.json"


def _run_all(
    job: dict[str, Any],
    todo: list[int],
    workers: int,
    progress: bool,
    on_scene: Callable[[int, dict[str, float]], None] | None,
) -> None:
    """Render the scenes ``todo`` with a progress bar (serially when ``workers`` is 1)."""
    if todo:
        from tqdm import tqdm

        bar = tqdm(
            total=len(todo),
            unit="scene",
            desc=f"sim {job['split']}" + (f" cell {job['cell']}" if "cell" in job else ""),
            disable=not progress,
            dynamic_ncols=True,
        )
        it: Iterable[tuple[int, dict[str, float]]] = (
            _run_serial(job, todo) if workers == 1 else _run_pool(job, todo, workers)
        )
        try:
            for index, timings in it:
                bar.update(1)
                if on_scene is not None:
                    on_scene(index, timings)
        finally:
            bar.close()

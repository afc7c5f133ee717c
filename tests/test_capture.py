"""The request capture without HTTP: selection, the on-disk dataset (layout, bounds, atomic
files, recovery) and the writer that never blocks a request."""

from __future__ import annotations

import json
import random
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from api_helpers import npy_bytes, png_bytes, synthetic_scene

from service.dataplane import capture_store
from service.dataplane.capture import (
    Capture,
    CaptureConfig,
    CaptureItem,
    CaptureWorker,
    flagged_reasons,
    intrinsics_of,
    prepare,
)
from service.dataplane.capture_store import (
    CaptureDirError,
    CaptureStore,
    PreparedCapture,
    write_atomic,
)

H, W = 48, 64
SCENE_FILES = (("rgb", "png"), ("depth", "png"), ("responses", "json"))


class Counters:
    """Records what the capture reports (stands in for the Prometheus counters)."""

    def __init__(self) -> None:
        self.stored_: list[str] = []
        self.dropped_: list[str] = []
        self.evicted_ = 0

    def stored(self, reason: str) -> None:
        self.stored_.append(reason)

    def dropped(self, reason: str) -> None:
        self.dropped_.append(reason)

    def evicted(self, n: int) -> None:
        self.evicted_ += n


@pytest.fixture(scope="module")
def uploads() -> dict[str, bytes]:
    rgb, depth = synthetic_scene(H, W, seed=3)
    return {"rgb": png_bytes(rgb), "depth": png_bytes(depth)}


def config(root: Path, **kw: Any) -> CaptureConfig:
    base: dict[str, Any] = {
        "root": root,
        "image_mc_threshold": 0.5,
        "risk_threshold": 0.5,
        "sample_fraction": 0.0,
        "max_count": 100,
        "max_bytes": 64 * 1024 * 1024,
        "queue_size": 4,
        "depth_png_scale_m": 0.001,
        "max_pixels": 4096 * 4096,
    }
    base.update(kw)
    return CaptureConfig(**base)


def item(uploads: dict[str, bytes], request_id: str = "r1", **kw: Any) -> CaptureItem:
    base: dict[str, Any] = {
        "request_id": request_id,
        "timestamp": 1738324800.123,
        "reasons": ("low_mc",),
        "rgb": uploads["rgb"],
        "depth": uploads["depth"],
        "depth_scale_m": None,
        "mode": "fused",
        "model": {"name": "m", "version": "1.2.3", "variant": "gated"},
        "response": lambda: {"request_id": request_id, "objects": []},
    }
    base.update(kw)
    return CaptureItem(**base)


def scene(nbytes: int = 100, tag: str = "x") -> PreparedCapture:
    third = max(1, nbytes // 3)
    return PreparedCapture(
        rgb_png=b"r" * third,
        depth_png=b"d" * third,
        response_json=b"j" * (nbytes - 2 * third),
        width=W,
        height=H,
        depth_unit_m=0.001,
        capture={"request_id": tag, "reasons": ["sampled"]},
    )


def index(root: Path) -> dict[str, Any]:
    return json.loads((root / "annotations.json").read_text())


def files_under(root: Path) -> set[str]:
    """Every file under ``root`` but the store's lock file."""
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and p.name != ".lock"}


def result_of(image_mc_mask: float | None, risks: list[float | None], **kw: Any) -> Any:
    """The parts of a SegmentResult the selection and ``offer`` read."""
    mc = (
        None
        if image_mc_mask is None
        else SimpleNamespace(mask=SimpleNamespace(image_mc=image_mc_mask))
    )
    return SimpleNamespace(
        request_id=kw.get("request_id", "req"),
        mc=mc,
        objects=[SimpleNamespace(risk=r) for r in risks],
        model=SimpleNamespace(name="m", version="1.2.3", variant="gated"),
        params=kw.get("params", SimpleNamespace(depth_scale=None)),
        mode=SimpleNamespace(value="fused"),
        calibration=kw.get("calibration"),
    )


# --- selection -------------------------------------------------------------------------------


def test_flagged_reasons() -> None:
    assert flagged_reasons(result_of(0.8, [0.1]), 0.5, 0.5) == []
    assert flagged_reasons(result_of(0.4, [0.1]), 0.5, 0.5) == ["low_mc"]
    assert flagged_reasons(result_of(0.8, [0.1, 0.5]), 0.5, 0.5) == ["high_risk"]
    assert flagged_reasons(result_of(0.2, [0.9]), 0.5, 0.5) == ["low_mc", "high_risk"]
    # degraded mode: no MC and no risk, only sampling can pick it
    assert flagged_reasons(result_of(None, [None, None]), 0.5, 0.5) == []


def test_offer_samples_a_fraction_of_the_rest(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    counters = Counters()
    cap = Capture(
        config(tmp_path, sample_fraction=0.25, queue_size=1000), counters, random.Random(0)
    )
    picked = [
        cap.offer(result_of(0.9, [0.01]), uploads["rgb"], uploads["depth"], dict, 0.0)
        for _ in range(400)
    ]
    n = picked.count("sampled")
    assert set(picked) <= {"sampled", None}
    assert 60 <= n <= 140  # 25% of 400, loosely
    assert (
        cap.offer(result_of(0.1, [0.01]), uploads["rgb"], uploads["depth"], dict, 0.0) == "low_mc"
    )


def test_offer_needs_both_inputs(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    counters = Counters()
    cap = Capture(config(tmp_path), counters)
    assert cap.offer(result_of(0.1, []), uploads["rgb"], None, dict, 0.0) is None
    assert counters.dropped_ == ["incomplete"]


def test_intrinsics_when_the_request_has_them() -> None:
    from service.perception.geometry import Intrinsics

    assert intrinsics_of(SimpleNamespace(calibration=None)) is None
    # the calibration the 3D stage used, at the upload size
    calibration = SimpleNamespace(intrinsics=Intrinsics(600, 601, 320, 240, 640, 480))
    assert intrinsics_of(SimpleNamespace(calibration=calibration)) == {
        "fx": 600.0, "fy": 601.0, "cx": 320.0, "cy": 240.0
    }  # fmt: skip


# --- preparing the files ---------------------------------------------------------------------


def test_png_uploads_are_kept_byte_for_byte(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    s = prepare(item(uploads), config(tmp_path))
    assert s.rgb_png == uploads["rgb"] and s.depth_png == uploads["depth"]
    assert (s.width, s.height, s.depth_unit_m) == (W, H, 0.001)
    assert json.loads(s.response_json)["request_id"] == "r1"
    assert s.capture["model"]["version"] == "1.2.3"
    assert s.capture["time"] == "2025-01-31T12:00:00.123Z"


def test_other_formats_are_reencoded(tmp_path: Path) -> None:
    rgb, depth_mm = synthetic_scene(H, W, seed=4)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    depth_m = depth_mm.astype(np.float32) / 1000
    depth_m[0, 0] = np.nan  # a hole marked the camera's way
    up = {"rgb": jpeg.tobytes(), "depth": npy_bytes(depth_m)}
    s = prepare(item(up), config(tmp_path))
    assert s.rgb_png.startswith(b"\x89PNG")
    back = cv2.imdecode(np.frombuffer(s.depth_png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16 and back.shape == (H, W)
    assert back[0, 0] == 0 and abs(int(back[10, 10]) - int(depth_mm[10, 10])) <= 1
    assert s.depth_unit_m == 0.001


def test_depth_in_other_units_and_sizes(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    _, depth_mm = synthetic_scene(H // 2, W // 2, seed=5)  # half size, same aspect
    s = prepare(item(uploads, depth=png_bytes(depth_mm), depth_scale_m=0.0001), config(tmp_path))
    back = cv2.imdecode(np.frombuffer(s.depth_png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.shape == (H, W)  # registered to the RGB frame, as the service does
    assert s.depth_unit_m == 0.0001  # the request's depth_scale, recorded, not converted


def test_undecodable_depth_is_not_a_scene(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    counters = Counters()
    worker = CaptureWorker(CaptureStore(tmp_path, 10, 10**9), config(tmp_path), counters)
    worker.store.open()
    worker.submit(item(uploads, depth=b"\x89PNG\r\n\x1a\n garbage"))
    worker.drain()
    assert counters.dropped_ == ["incomplete"] and worker.store.count == 0


# --- the store -------------------------------------------------------------------------------


def test_layout_loads_with_pycocotools_and_the_dataset_reader(
    tmp_path: Path, uploads: dict[str, bytes]
) -> None:
    from pycocotools.coco import COCO

    from model_export.data.dataset import BinPickingDataset

    counters = Counters()
    cap = Capture(config(tmp_path), counters)
    cap.store.open()
    for k in range(3):
        cap.worker.submit(item(uploads, request_id=f"r{k}"))
    cap.worker.drain()
    assert counters.stored_ == ["low_mc"] * 3

    coco = COCO(str(tmp_path / "annotations.json"))
    assert sorted(coco.getImgIds()) == [0, 1, 2] and coco.getAnnIds() == []
    im = coco.loadImgs(1)[0]
    assert im["file_name"] == "rgb/000001.png" and im["depth_file_name"] == "depth/000001.png"
    assert (im["width"], im["height"], im["depth_unit_m"]) == (W, H, 0.001)
    assert im["capture"]["request_id"] == "r1" and im["capture"]["reasons"] == ["low_mc"]
    assert im["capture"]["model"] == {"name": "m", "version": "1.2.3", "variant": "gated"}
    assert (tmp_path / im["file_name"]).read_bytes() == uploads["rgb"]
    assert (tmp_path / im["depth_file_name"]).read_bytes() == uploads["depth"]
    response = json.loads((tmp_path / im["capture"]["response_file"]).read_text())
    assert response["request_id"] == "r1"
    info = index(tmp_path)["info"]
    assert info["split"] == "capture" and info["num_scenes"] == 3

    data = BinPickingDataset(tmp_path)  # what `mmrnet eval` and training read
    assert len(data) == 3
    sample = data[0]
    assert sample.rgb.shape == (3, H, W) and sample.boxes.shape == (0, 4)


def test_count_bound_drops_the_oldest(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path, max_count=3, max_bytes=10**9)
    store.open()
    evicted = [store.add(scene(tag=f"s{k}"))[1] for k in range(5)]
    assert evicted == [0, 0, 0, 1, 1]
    assert [im["id"] for im in index(tmp_path)["images"]] == [2, 3, 4]
    assert files_under(tmp_path) == {
        "annotations.json",
        *(f"{d}/{k:06d}.{ext}" for k in (2, 3, 4) for d, ext in SCENE_FILES),
    }


def test_size_bound_drops_the_oldest_and_refuses_one_too_large(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path, max_count=100, max_bytes=1000)
    store.open()
    for k in range(4):
        store.add(scene(300, tag=f"s{k}"))
    assert store.count == 3 and store.nbytes == 900  # the 4th pushed out the 1st
    assert [im["id"] for im in index(tmp_path)["images"]] == [1, 2, 3]
    with pytest.raises(ValueError, match="exceeds"):
        store.add(scene(1001))
    assert store.count == 3  # nothing evicted for a scene that can never fit


def test_worker_counts_evictions_and_too_large(tmp_path: Path, uploads: dict[str, bytes]) -> None:
    counters = Counters()
    cfg = config(tmp_path, max_count=2)
    worker = CaptureWorker(CaptureStore(tmp_path, 2, 10**9), cfg, counters)
    worker.store.open()
    for k in range(3):
        worker.submit(item(uploads, request_id=f"r{k}", reasons=("high_risk", "low_mc")))
    worker.drain()
    assert counters.stored_ == ["high_risk"] * 3 and counters.evicted_ == 1

    small = CaptureWorker(CaptureStore(tmp_path / "small", 2, 1024 * 1024), cfg, counters)
    small.store.open()
    big = synthetic_scene(600, 800, seed=1)
    noise = np.random.default_rng(0).integers(0, 255, (600, 800, 3), dtype=np.uint8)
    small.submit(item({"rgb": png_bytes(noise), "depth": png_bytes(big[1])}))
    small.drain()
    assert counters.dropped_ == ["too_large"] and small.store.count == 0


def test_write_atomic_leaves_the_old_file_when_interrupted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "annotations.json"
    write_atomic(target, b"old")

    def broken_replace(src: Any, dst: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(capture_store.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, b"new")
    assert target.read_bytes() == b"old"
    assert files_under(tmp_path) == {"annotations.json"}  # no temporary left behind


def test_a_failed_write_keeps_the_index_consistent(
    tmp_path: Path, uploads: dict[str, bytes], monkeypatch: pytest.MonkeyPatch
) -> None:
    counters = Counters()
    worker = CaptureWorker(CaptureStore(tmp_path, 10, 10**9), config(tmp_path), counters)
    worker.store.open()
    worker.submit(item(uploads, request_id="ok"))
    worker.drain()
    real = capture_store.write_atomic

    def fail_on_depth(path: Path, data: bytes) -> None:
        if path.parent.name == "depth":
            raise OSError("disk full")
        real(path, data)

    monkeypatch.setattr(capture_store, "write_atomic", fail_on_depth)
    worker.submit(item(uploads, request_id="fails"))
    worker.drain()  # the writer survives and counts it
    assert counters.dropped_ == ["write_error"]
    images = index(tmp_path)["images"]
    assert [im["capture"]["request_id"] for im in images] == ["ok"]
    for im in images:  # every file the index names exists
        assert (tmp_path / im["file_name"]).is_file()
        assert (tmp_path / im["depth_file_name"]).is_file()
    monkeypatch.setattr(capture_store, "write_atomic", real)
    reopened = CaptureStore(tmp_path, 10, 10**9)
    reopened.open()  # the stray rgb file of the failed scene is cleaned up
    assert files_under(tmp_path) == {
        "annotations.json",
        "rgb/000000.png",
        "depth/000000.png",
        "responses/000000.json",
    }


def test_reopen_continues_and_recovers(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path, 10, 10**9)
    store.open()
    for k in range(3):
        store.add(scene(tag=f"s{k}"))
    (tmp_path / "depth" / "000001.png").unlink()  # someone deleted a file by hand
    (tmp_path / "rgb" / "stray.png").write_bytes(b"x")  # a crash between files and index
    (tmp_path / ".annotations.json.1234abcd.tmp").write_bytes(b"{")  # a crash mid-write

    again = CaptureStore(tmp_path, 10, 10**9)
    again.open()
    assert [im["id"] for im in index(tmp_path)["images"]] == [0, 2]
    assert not (tmp_path / "rgb" / "stray.png").exists()
    assert not (tmp_path / "rgb" / "000001.png").exists()
    assert not list(tmp_path.glob("*.tmp"))
    assert again.add(scene())[0] == 3  # ids are never reused


def test_writers_of_several_processes_share_the_directory(tmp_path: Path) -> None:
    """``--workers N``: one store per process on one directory (here: per thread, each with
    its own lock file handle, as separate processes would have)."""
    stores = [CaptureStore(tmp_path, max_count=30, max_bytes=10**9) for _ in range(2)]
    for store in stores:
        store.open()

    def write(store: CaptureStore, tag: str) -> None:
        for k in range(20):
            store.add(scene(tag=f"{tag}{k}"))

    threads = [
        threading.Thread(target=write, args=(st, t)) for st, t in zip(stores, "ab", strict=True)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    images = index(tmp_path)["images"]
    assert len(images) == 30  # 40 written, the 10 oldest evicted
    assert len({im["id"] for im in images}) == 30
    assert sorted(im["id"] for im in images) == list(range(10, 40))
    assert files_under(tmp_path) == {
        "annotations.json",
        *(f"{d}/{im['id']:06d}.{ext}" for im in images for d, ext in SCENE_FILES),
    }


def test_refuses_a_directory_it_did_not_write(tmp_path: Path) -> None:
    (tmp_path / "annotations.json").write_text(json.dumps({"info": {"generator": "sim"}}))
    with pytest.raises(CaptureDirError, match="not written by the capture"):
        CaptureStore(tmp_path, 10, 10**9).open()
    (tmp_path / "annotations.json").write_text("{not json")
    with pytest.raises(CaptureDirError, match="unreadable"):
        CaptureStore(tmp_path, 10, 10**9).open()


# --- never blocking --------------------------------------------------------------------------


def test_full_queue_drops_and_counts_without_waiting(
    tmp_path: Path, uploads: dict[str, bytes]
) -> None:
    counters = Counters()
    cfg = config(tmp_path, queue_size=2)
    store = CaptureStore(tmp_path, 10, 10**9)
    store.open()
    entered, release = threading.Event(), threading.Event()
    real_add = store.add

    def slow_add(s: PreparedCapture) -> tuple[int, int]:
        entered.set()
        assert release.wait(30)
        return real_add(s)

    store.add = slow_add  # type: ignore[method-assign]
    worker = CaptureWorker(store, cfg, counters)
    worker.start()
    try:
        assert worker.submit(item(uploads, request_id="writing"))
        assert entered.wait(30)  # the writer holds that one; the queue is empty again
        assert worker.submit(item(uploads, request_id="q1"))
        assert worker.submit(item(uploads, request_id="q2"))
        t0 = time.perf_counter()
        accepted = worker.submit(item(uploads, request_id="dropped"))
        assert time.perf_counter() - t0 < 0.05
        assert not accepted and counters.dropped_ == ["queue_full"]
    finally:
        release.set()
        worker.stop(30)
    assert [im["capture"]["request_id"] for im in index(tmp_path)["images"]] == [
        "writing",
        "q1",
        "q2",
    ]  # stop() wrote what was queued
    assert counters.stored_ == ["low_mc"] * 3

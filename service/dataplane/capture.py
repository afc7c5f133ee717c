"""Optional capture of requests for labelling: what looked wrong, plus a sample of the rest.

Why: the frames worth labelling are the ones where the service was unsure or a camera was
silently off, and only the running service sees them. With ``MMRNET_CAPTURE_DIR`` set, a
request is kept when its image mask MC is below ``MMRNET_CAPTURE_MC_THRESHOLD`` (``low_mc``),
when any object's pick risk reaches ``MMRNET_CAPTURE_RISK_THRESHOLD`` (``high_risk``), or, for a
``MMRNET_CAPTURE_SAMPLE_FRACTION`` of the others, by chance (``sampled``: without it the set
would hold only failures, and a model retrained on it would learn a skewed world). Both inputs
are stored as uploaded (re-encoded to PNG only where they were not PNG), with the response and
the model version, in the dataset layout of docs/contracts.md section 1
(``capture_store.CaptureStore``).

A request never waits for it: ``Capture.offer`` decides from numbers the request already
computed (no I/O), then hands the item to one writer thread through a bounded queue without
blocking; a full queue drops the item and counts it (``mmrnet_capture_dropped_total``). Decoding,
encoding, the response JSON and every disk write happen in the writer thread. No HTTP here: the
API passes the response builder and the counters in.
"""

from __future__ import annotations

import json
import logging
import queue
import random
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from service.dataplane.capture_store import CaptureStore, PreparedCapture
from service.dataplane.decode import decode_depth, sniff
from service.dataplane.errors import InputError
from service.dataplane.result import SegmentResult
from service.settings import Settings

log = logging.getLogger("mmrnet.capture")

STORED_DEPTH_UNIT_M = 0.001  # non-PNG depth is stored as 16-bit millimetres, like the sim's


class CaptureCounters(Protocol):
    """Where the capture reports what it did (the API's Prometheus counters)."""

    def stored(self, reason: str) -> None: ...

    def dropped(self, reason: str) -> None: ...

    def evicted(self, n: int) -> None: ...


class CaptureSkipped(Exception):
    """An item that cannot be stored; ``reason`` (``incomplete``, ``too_large``,
    ``write_error``; a full queue is ``queue_full``) labels ``mmrnet_capture_dropped_total``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class CaptureConfig:
    """The capture's settings (``MMRNET_CAPTURE_*``)."""

    root: Path
    image_mc_threshold: float  # image mask MC below this: low_mc
    risk_threshold: float  # any object's risk at or above this: high_risk
    sample_fraction: float  # share of the other requests kept
    max_count: int
    max_bytes: int
    queue_size: int
    depth_png_scale_m: float  # metres per unit of a 16-bit depth upload without depth_scale
    max_pixels: int

    @classmethod
    def from_settings(cls, s: Settings) -> CaptureConfig | None:
        """None when capture is off (no ``MMRNET_CAPTURE_DIR``)."""
        if s.capture_dir is None:
            return None
        return cls(
            root=s.capture_dir,
            image_mc_threshold=s.capture_mc_threshold,
            risk_threshold=s.capture_risk_threshold,
            sample_fraction=s.capture_sample_fraction,
            max_count=s.capture_max_count,
            max_bytes=s.capture_max_bytes,
            queue_size=s.capture_queue_size,
            depth_png_scale_m=s.depth_png_scale_m,
            max_pixels=s.max_pixels,
        )


@dataclass(frozen=True)
class CaptureItem:
    """A request picked for capture, as handed to the writer (bytes are the uploads'; the
    response is built in the writer thread)."""

    request_id: str
    timestamp: float
    reasons: tuple[str, ...]
    rgb: bytes
    depth: bytes
    depth_scale_m: float | None  # the request's depth_scale (metres per stored unit)
    mode: str
    model: dict[str, str]
    response: Callable[[], Mapping[str, Any]]
    intrinsics: dict[str, float] | None = None


def flagged_reasons(
    result: SegmentResult, image_mc_threshold: float, risk_threshold: float
) -> list[str]:
    """``low_mc`` and/or ``high_risk`` for ``result`` (the rule, without the sampling, whose
    reason is ``sampled``); the first labels ``mmrnet_captured_total``."""
    reasons = []
    mc = result.mc
    if mc is not None and mc.mask.image_mc is not None and mc.mask.image_mc < image_mc_threshold:
        reasons.append("low_mc")
    if any(o.risk is not None and o.risk >= risk_threshold for o in result.objects):
        reasons.append("high_risk")
    return reasons


def intrinsics_of(result: SegmentResult) -> dict[str, float] | None:
    """The camera intrinsics the request was calibrated with, at the upload size (``fx, fy,
    cx, cy``: the request's or the settings', as the 3D stage scaled them), or None: the layout
    stores them "if known"."""
    if result.calibration is None:
        return None
    return {k: float(v) for k, v in result.calibration.intrinsics.as_dict().items()}


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise CaptureSkipped("write_error", "PNG encoding failed")
    return buf.tobytes()


def prepare(item: CaptureItem, config: CaptureConfig) -> PreparedCapture:
    """Both inputs as PNG (the uploaded bytes where they are PNG already), depth at the RGB
    size, and the response JSON. Runs in the writer thread. Raises ``CaptureSkipped``
    (``incomplete``) for a part that does not decode: the scene would not load for training."""
    # IMREAD_UNCHANGED as the service decodes it: IMREAD_COLOR would apply a JPEG's EXIF
    # orientation, and the stored frame would no longer match the response's masks.
    bgr = cv2.imdecode(np.frombuffer(item.rgb, np.uint8), cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] not in (3, 4):
        raise CaptureSkipped("incomplete", "the RGB upload does not decode to 8-bit colour")
    if bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    height, width = bgr.shape[:2]
    rgb_png = item.rgb if sniff(item.rgb) == "png" else _png(bgr)

    depth_png: bytes
    if sniff(item.depth) == "png":
        raw = cv2.imdecode(np.frombuffer(item.depth, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise CaptureSkipped("incomplete", "the depth upload is not a 16-bit PNG")
        unit = item.depth_scale_m or config.depth_png_scale_m
        if raw.shape != (height, width):  # the service registers depth to RGB by resizing
            raw = cv2.resize(raw, (width, height), interpolation=cv2.INTER_NEAREST)
            depth_png = _png(raw)
        else:
            depth_png = item.depth
    else:
        try:
            metres = decode_depth(
                item.depth, config.max_pixels, item.depth_scale_m, config.depth_png_scale_m, True
            )
        except InputError as exc:
            raise CaptureSkipped("incomplete", f"the depth upload does not decode: {exc}") from exc
        if metres.shape != (height, width):
            metres = cv2.resize(metres, (width, height), interpolation=cv2.INTER_NEAREST)
        units = np.nan_to_num(metres / STORED_DEPTH_UNIT_M, nan=0.0, posinf=0.0, neginf=0.0)
        depth_png = _png(np.clip(np.rint(units), 0, 65535).astype(np.uint16))
        unit = STORED_DEPTH_UNIT_M

    response = json.dumps(item.response(), separators=(",", ":")).encode("utf-8")
    return PreparedCapture(
        rgb_png=rgb_png,
        depth_png=depth_png,
        response_json=response,
        width=int(width),
        height=int(height),
        depth_unit_m=float(unit),
        capture={
            "request_id": item.request_id,
            "time": datetime.fromtimestamp(item.timestamp, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "reasons": list(item.reasons),
            "mode": item.mode,
            "model": item.model,
        },
        intrinsics=item.intrinsics,
    )


class CaptureWorker:
    """One writer thread behind a bounded queue; ``submit`` never blocks."""

    def __init__(
        self, store: CaptureStore, config: CaptureConfig, counters: CaptureCounters
    ) -> None:
        self.store = store
        self.config = config
        self.counters = counters
        self._queue: queue.Queue[CaptureItem | None] = queue.Queue(maxsize=config.queue_size)
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mmrnet-capture", daemon=True)
        self._thread.start()

    def submit(self, item: CaptureItem) -> bool:
        """Queue ``item`` for writing; False (and counted) when the queue is full."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counters.dropped("queue_full")
            return False
        return True

    def stop(self, timeout_s: float) -> None:
        """Write what is queued, then end the thread (waits at most about ``timeout_s``)."""
        if self._thread is None:
            return
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            log.warning("capture writer is stuck; %d queued captures lost", self._queue.qsize())
        self._thread.join(timeout_s)
        self._thread = None

    def drain(self) -> None:
        """Write everything queued now, in the caller's thread (tests; no thread started)."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                self._write(item)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            self._write(item)

    def _write(self, item: CaptureItem) -> None:
        try:
            scene = prepare(item, self.config)
            if scene.nbytes > self.store.max_bytes:
                raise CaptureSkipped("too_large", f"{scene.nbytes} bytes > capture_max_bytes")
            _, evicted = self.store.add(scene)
        except CaptureSkipped as exc:
            log.info("capture of request %s skipped: %s", item.request_id, exc)
            self.counters.dropped(exc.reason)
            return
        except Exception:  # a full disk must not kill the writer; the next item may fit
            log.exception("capture of request %s failed", item.request_id)
            self.counters.dropped("write_error")
            return
        self.counters.stored(item.reasons[0])
        if evicted:
            self.counters.evicted(evicted)


class Capture:
    """What the service holds when capture is on: the selection rule and the writer."""

    def __init__(
        self,
        config: CaptureConfig,
        counters: CaptureCounters,
        rng: random.Random | None = None,
    ) -> None:
        self.config = config
        self.counters = counters
        self.store = CaptureStore(config.root, config.max_count, config.max_bytes)
        self.worker = CaptureWorker(self.store, config, counters)
        self._rng = rng or random.Random()

    def start(self) -> None:
        """Open the directory (disk I/O: call it off the event loop) and start the writer.
        Raises ``capture_store.CaptureDirError`` or ``OSError`` when it cannot be used."""
        self.store.open()
        self.worker.start()
        log.info(
            "capturing to %s (%d scenes, %d bytes there; at most %d scenes, %d bytes)",
            self.config.root,
            self.store.count,
            self.store.nbytes,
            self.config.max_count,
            self.config.max_bytes,
        )

    def stop(self, timeout_s: float = 10.0) -> None:
        self.worker.stop(timeout_s)

    def offer(
        self,
        result: SegmentResult,
        rgb: bytes | None,
        depth: bytes | None,
        response: Callable[[], Mapping[str, Any]],
        timestamp: float,
    ) -> str | None:
        """Queue ``result`` for capture if the rule picks it; the reason it was queued under,
        or None. Cheap and never blocking: called on the request path."""
        reasons = flagged_reasons(
            result, self.config.image_mc_threshold, self.config.risk_threshold
        )
        if not reasons and self._rng.random() < self.config.sample_fraction:
            reasons = ["sampled"]
        if not reasons:
            return None
        if rgb is None or depth is None:  # a training scene needs both cameras' frames
            self.counters.dropped("incomplete")
            return None
        info = result.model
        item = CaptureItem(
            request_id=result.request_id,
            timestamp=timestamp,
            reasons=tuple(reasons),
            rgb=rgb,
            depth=depth,
            depth_scale_m=result.params.depth_scale,
            mode=result.mode.value,
            model={"name": info.name, "version": info.version, "variant": info.variant},
            response=response,
            intrinsics=intrinsics_of(result),
        )
        return reasons[0] if self.worker.submit(item) else None

"""Orchestration of one segment request: admission, form, pipeline in the pool, bookkeeping."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from functools import partial
from typing import TypeVar

from fastapi import Request

from service.api.errors import OverloadedError, ServiceError
from service.api.forms import parse_segment_form
from service.api.pipeline import Detections, SegmentResult, run_segment
from service.api.state import AppState
from service.api.window import WindowEntry, health_view, thresholds_view

T = TypeVar("T")


def _job(render: Callable[[SegmentResult], T], *args: object) -> tuple[SegmentResult, T]:
    result = run_segment(*args)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    payload = render(result)
    result.timings["encode"] = time.perf_counter() - t0
    return result, payload


async def handle_segment(
    request: Request,
    state: AppState,
    request_id: str,
    endpoint: str,
    render: Callable[[SegmentResult], T],
) -> tuple[SegmentResult, T, float]:
    """Run the pipeline and ``render`` (JSON view or PNG) in the pool.

    Returns the result, the rendered payload and the request's wall time in seconds.
    """
    model = state.model
    assert model is not None  # routes depend on require_model
    settings = state.settings
    loop = asyncio.get_running_loop()
    t0 = time.perf_counter()
    deadline = loop.time() + settings.request_timeout_s
    try:
        # Admission first: a full queue answers 503 before the body is even read.
        state.limiter.admit()
    except OverloadedError:
        state.metrics.rejected.labels("queue_full").inc()
        raise
    handed_over = False
    try:
        form = await parse_segment_form(request, settings, model.info.score_threshold, deadline)
        handed_over = True
        job = partial(_job, render, model, settings, form.params, form.rgb, form.depth, request_id)
        result, payload = await state.limiter.run(job, deadline)
    except ServiceError as exc:
        health = getattr(exc, "health", None)
        for modality, h in (health or {}).items():
            if not h.ok:
                state.metrics.modality_unavailable.labels(modality, h.reason).inc()
        raise
    finally:
        if not handed_over:
            state.limiter.leave()
    elapsed = time.perf_counter() - t0
    state.metrics.observe_segment(result)
    state.window.add(WindowEntry(result, endpoint, time.time(), elapsed))
    return result, payload, elapsed


def _detection_view(d: Detections) -> list[dict]:
    return [
        {
            "id": k,
            "score": float(d.scores[k]),
            "box": [round(float(v), 2) for v in d.boxes[k]],
            "area": int(d.areas[k]),
            "mask": d.rles[k],
        }
        for k in range(len(d))
    ]


def segment_view(result: SegmentResult) -> dict:
    """The JSON body of ``POST /v1/segment`` (``timings_ms`` is added once the total is known)."""
    thresholds = thresholds_view(result)
    thresholds["depth_scale"] = result.params.depth_scale
    body = {
        "request_id": result.request_id,
        "model": {
            "name": result.model.name,
            "version": result.model.version,
            "variant": result.model.variant,
        },
        "image": {"width": result.width, "height": result.height},
        "mode": result.mode,
        "health": health_view(result, detail=True),
        "thresholds": thresholds,
        "image_mc": result.image_mc(detail=True),
        "n_objects": len(result.objects),
        "n_unsafe": result.n_unsafe,
        "objects": [
            {
                "id": o.id,
                "score": o.score,
                "box": o.box,
                "area": o.area,
                "mask": o.rle,
                "mc": o.mc,
                "pick_safe": o.pick_safe,
                "reasons": o.reasons,
            }
            for o in result.objects
        ],
        "unimodal": (
            {m: _detection_view(d) for m, d in result.unimodal.items()}
            if result.params.include_unimodal
            else None
        ),
    }
    return body

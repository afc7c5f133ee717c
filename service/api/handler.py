"""Orchestration of one segment request: admission, form, dataplane in the pool, bookkeeping."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from functools import partial
from typing import TypeVar

from fastapi import Request

from service.api.errors import OverloadedError
from service.api.forms import parse_segment_form
from service.api.state import AppState
from service.dataplane.errors import NoUsableModalityError
from service.dataplane.model import SegmentationModel
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.segment import run_segment
from service.dataplane.window import WindowEntry
from service.settings import Settings

T = TypeVar("T")


def _job(
    render: Callable[[SegmentResult], T],
    model: SegmentationModel,
    settings: Settings,
    params: SegmentParams,
    rgb: bytes | None,
    depth: bytes | None,
    request_id: str,
) -> tuple[SegmentResult, T]:
    result = run_segment(model, settings, params, rgb, depth, request_id)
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
    """Run the dataplane and ``render`` (the JSON body or the PNG) in the pool.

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
    except NoUsableModalityError as exc:
        state.metrics.observe_unavailable(exc.health)
        raise
    finally:
        if not handed_over:
            state.limiter.leave()
    elapsed = time.perf_counter() - t0
    state.metrics.observe_segment(result)
    state.window.add(WindowEntry(result, endpoint, time.time(), elapsed))
    return result, payload, elapsed

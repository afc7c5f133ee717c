"""Orchestration of one segment request: form, admission, dataplane in the pool, bookkeeping."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from functools import partial
from typing import Any, TypeVar

from fastapi import Request

from service.api import memory
from service.api.errors import ClientGoneError, OverloadedError
from service.api.forms import parse_segment_form
from service.api.overlays import key_of
from service.api.schemas import SegmentResponse
from service.api.state import AppState
from service.api.uploads import BodyReader
from service.dataplane.errors import NoUsableModalityError
from service.dataplane.model import SegmentationModel
from service.dataplane.result import SegmentParams, SegmentResult
from service.dataplane.segment import run_segment
from service.dataplane.window import WindowEntry
from service.perception.risk import RiskModel
from service.settings import Settings

T = TypeVar("T")
log = logging.getLogger("mmrnet.api")
# An upload this large leaves tens of MB of freed buffers; glibc keeps them unless trimmed.
TRIM_AFTER_BYTES = 4 * 1024 * 1024


def _job(
    render: Callable[[SegmentResult], T],
    model: SegmentationModel,
    settings: Settings,
    params: SegmentParams,
    rgb: bytes | None,
    depth: bytes | None,
    request_id: str,
    risk_model: RiskModel | None,
) -> tuple[SegmentResult, T]:
    result = run_segment(model, settings, params, rgb, depth, request_id, risk_model)
    with result.timer("encode"):
        payload = render(result)
    return result, payload


def _response_json(result: SegmentResult, elapsed: float) -> dict[str, Any]:
    """The JSON body of ``POST /v1/segment`` for ``result``, as the capture stores it (built
    in the capture's writer thread, also for overlay requests)."""
    return SegmentResponse.from_result(result, elapsed).model_dump(mode="json")


async def _disconnected(request: Request) -> None:
    """Returns when the client has gone (the body is read: the server's next message is
    ``http.disconnect``, sent when the connection drops or, harmlessly, once the response is
    complete; the watcher is cancelled before that)."""
    while (await request.receive())["type"] != "http.disconnect":
        await asyncio.sleep(0.05)  # not a message a read body is followed by; do not spin


def _trim(loop: asyncio.AbstractEventLoop) -> None:
    # Off the event loop and off the inference pool; nobody waits for it.
    loop.run_in_executor(None, memory.trim)


def _count_refusal(state: AppState, check: Callable[[], None]) -> None:
    try:
        check()
    except OverloadedError as exc:
        state.metrics.rejected.labels(exc.code).inc()
        raise


async def handle_segment(
    request: Request,
    state: AppState,
    request_id: str,
    endpoint: str,
    render: Callable[[SegmentResult], T],
) -> tuple[SegmentResult, T, float]:
    """Read the form, then run the dataplane and ``render`` (the JSON body or the PNG) in the
    pool; the result joins the request window.

    The body is read before admission (uploads/``BodyReader``: own deadline, minimum rate,
    bytes-in-flight budget), so a slow upload never holds an inference slot; a request the
    limiter would refuse anyway is refused before its body is read. A client that leaves is
    answered 499 (metrics only), its queued job is dropped and a finished one not stored.
    Returns the result, the rendered payload and the request's wall time in seconds.
    """
    # Read once: a reload swaps state.served, and this request finishes on the one it began.
    served = state.served
    assert served is not None  # routes depend on require_model
    model = served.model
    settings = state.settings
    loop = asyncio.get_running_loop()
    t0 = time.perf_counter()
    _count_refusal(state, state.limiter.check)
    body = BodyReader(request, settings, state.uploads)
    rid = state.window.reserve(request_id)
    stored = False
    try:
        try:
            form = await parse_segment_form(request, settings, model.info.score_threshold, body)
        except OverloadedError as exc:  # uploads_busy
            state.metrics.rejected.labels(exc.code).inc()
            raise
        _count_refusal(state, state.limiter.admit)
        deadline = loop.time() + settings.request_timeout_s
        gone = asyncio.ensure_future(_disconnected(request))
        job = partial(
            _job, render, model, settings, form.params, form.rgb, form.depth, rid, served.risk
        )
        try:
            result, payload = await state.limiter.run(job, deadline, gone)
        except OverloadedError as exc:  # would_time_out when its turn came
            state.metrics.rejected.labels(exc.code).inc()
            raise
        finally:
            client_left = gone.done() and not gone.cancelled()
            gone.cancel()
        if client_left:
            raise ClientGoneError("client disconnected before its answer; result not stored")
        elapsed = time.perf_counter() - t0
        state.metrics.observe_segment(result)
        if state.tracing is not None:
            try:
                state.tracing.record_segment(result, elapsed)
            except Exception:  # a trace is never worth the answer it describes
                log.exception("tracing: could not record the spans of %s", result.request_id)
        entry = WindowEntry(result, endpoint, time.time(), elapsed)
        state.window.add(entry)
        stored = True
        if state.capture is not None:  # decides and queues; the writer thread does the rest
            response = partial(_response_json, result, elapsed)
            state.capture.offer(result, form.rgb, form.depth, response, entry.timestamp)
        if isinstance(payload, bytes):  # the overlay PNG: GET .../overlay.png needs no render
            state.overlays.put(key_of(entry), payload)
        return result, payload, elapsed
    except NoUsableModalityError as exc:
        state.metrics.observe_unavailable(exc.health)
        raise
    except ClientGoneError as exc:
        log.info("request %s: %s", rid, exc.message)
        raise
    finally:
        large = body.received >= TRIM_AFTER_BYTES
        body.release()
        if not stored:
            state.window.release(rid)
        if large:  # once this frame and its upload buffers are gone, hand memory back
            loop.call_soon(_trim, loop)

"""The FastAPI app: built by ``create_app``; the lifespan loads and warms the model, and
installs the SIGHUP reload (service/api/reload.py).

A missing or corrupt model does not stop the process: it logs the reason loudly, ``/healthz``
stays live and ``/readyz`` answers 503 until a reload loads a good model, so an orchestrator
never routes traffic to it.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

import cv2
from fastapi import Depends, FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import memory
from service.api.deps import require_api_key
from service.api.errors import install_error_handlers
from service.api.limiter import Limiter
from service.api.metrics import CaptureMetrics, Metrics
from service.api.overlays import OverlayCache
from service.api.protocol import ConnectionLimitMiddleware, HeadSizeMiddleware
from service.api.reload import SighupReload, load
from service.api.routes import dashboard, docs, health, metrics, model, requests, segment
from service.api.state import AppState
from service.api.tracing import TELEMETRY_OFF, TraceIdMiddleware, Tracing
from service.api.uploads import UploadBudget
from service.dataplane.capture import Capture, CaptureConfig
from service.dataplane.capture_store import CaptureDirError
from service.dataplane.window import RequestWindow
from service.inference.session import ModelLoadError
from service.settings import Settings, get_settings

if TYPE_CHECKING:
    from opentelemetry.sdk.trace.export import SpanExporter

log = logging.getLogger("mmrnet.api")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


def start_capture(state: AppState) -> Capture | None:
    """The request capture when ``MMRNET_CAPTURE_DIR`` is set and usable, else None. A
    directory it cannot use is logged and capture stays off: it is evidence for later, never
    a reason to refuse traffic."""
    config = CaptureConfig.from_settings(state.settings)
    if config is None:
        return None
    capture = Capture(config, CaptureMetrics(state.metrics))
    try:
        capture.start()
    except (CaptureDirError, OSError) as exc:
        log.error("CAPTURE OFF: %s cannot be used: %s", config.root, exc)
        return None
    return capture


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    state: AppState = app.state.mmrnet
    opencv_threads = cv2.getNumThreads()  # process-wide: restored when the app stops
    cv2.setNumThreads(state.settings.opencv_threads)
    try:
        async with state.reload_lock:
            await load(state)
    except ModelLoadError as exc:
        log.error(
            "MODEL NOT LOADED, service not ready until a reload loads a model "
            "(POST /v1/model/reload or SIGHUP): %s",
            exc,
        )
    state.capture = await asyncio.to_thread(start_capture, state)
    sighup = SighupReload(state)
    sighup.install()
    try:
        yield
    finally:
        state.stopping = True
        await sighup.uninstall()  # the default SIGHUP again; a reload it started has ended
        if state.capture is not None:  # after uvicorn's drain: writes what is queued
            await asyncio.to_thread(state.capture.stop, state.settings.shutdown_grace_s)
        # uvicorn has already drained in-flight requests; this joins the inference threads.
        await asyncio.to_thread(state.limiter.shutdown)
        if state.tracing is not None:  # last: the spans of the last requests are ended now
            await asyncio.to_thread(state.tracing.shutdown)
        cv2.setNumThreads(opencv_threads)


class ObservabilityMiddleware:
    """Request id, in-flight gauge, request counter and latency per route template."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers", ())).get(b"x-request-id", b"").decode("latin-1")
        rid = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        t0 = time.perf_counter()
        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            self.metrics.in_flight.dec()
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(endpoint, str(status)).inc()
            self.metrics.request_duration.labels(endpoint).observe(time.perf_counter() - t0)


def create_app(
    settings: Settings | None = None, *, span_exporter: SpanExporter | None = None
) -> FastAPI:
    """Build the app (uvicorn: ``service.api.main:create_app`` with ``--factory``).

    ``span_exporter``: where spans go instead of OTLP when tracing is on (tests)."""
    settings = settings or get_settings()
    metrics_ = Metrics(settings.latency_slo_s)
    tracing = Tracing.from_settings(settings, span_exporter)
    app = FastAPI(
        title="MMRNet",
        summary="RGB-D instance segmentation with multimodal consistency scores",
        version="1",
        lifespan=lifespan,
        # Served by routes/docs.py instead, behind the API key when one is set.
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        telemetry=tracing.telemetry() if tracing is not None else TELEMETRY_OFF,
    )
    app.state.mmrnet = AppState(
        settings=settings,
        metrics=metrics_,
        limiter=Limiter(
            settings.max_concurrency,
            settings.max_queue,
            settings.retry_after_s,
            settings.request_timeout_s,
        ),
        window=RequestWindow(settings.request_window),
        uploads=UploadBudget(settings.max_upload_bytes_in_flight, settings.retry_after_s),
        overlays=OverlayCache(settings.overlay_cache_bytes),
        tracing=tracing,
    )
    memory.configure_allocator()  # process-wide: large freed buffers go back to the OS
    install_error_handlers(app)
    app.include_router(health.router)
    # The dashboard page and its static files hold no data: a browser opens them without the
    # key, and the page's key form sends it with every data request (dashboard/static/api.js).
    app.include_router(dashboard.router)
    protected = [Depends(require_api_key)]
    for r in (segment.router, model.router, requests.router, metrics.router, docs.router):
        app.include_router(r, dependencies=protected)
    app.add_middleware(HeadSizeMiddleware)
    app.add_middleware(ConnectionLimitMiddleware, retry_after_s=settings.retry_after_s)
    if tracing is not None:  # runs inside ObservabilityMiddleware (added last, runs first)
        app.add_middleware(TraceIdMiddleware)
    app.add_middleware(ObservabilityMiddleware, metrics=metrics_)
    return app

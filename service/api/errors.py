"""The service's errors mapped to HTTP once: one status table (``HTTP_STATUS``), one handler each.

The HTTP layer's own errors (``ServiceError``: auth, forms, limits, readiness) and the
dataplane's (``service.dataplane.errors``: bad uploads, no usable modality) all answer
``{"error": {"code": ..., "message": ...}}``; ``code`` is a stable, machine-readable name of the
problem and ``message`` says what exactly was wrong.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.dataplane.errors import (
    CalibrationError,
    CorruptInputError,
    DataplaneError,
    InputError,
    InputTooLargeError,
    UnsupportedFormatError,
    UnusableInputError,
)

log = logging.getLogger("mmrnet.api")


class ServiceError(Exception):
    """Base of the errors the HTTP layer itself reports: auth, forms, limits, readiness."""

    code: str = "bad_request"

    def __init__(
        self, message: str, *, code: str | None = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.headers = headers or {}


class BadInputError(ServiceError):
    """The request is damaged: a malformed multipart body, an empty part."""

    code = "bad_input"


class UnauthorizedError(ServiceError):
    code = "unauthorized"


class NotFoundError(ServiceError):
    code = "not_found"


class PayloadTooLargeError(ServiceError):
    """Too many bytes in the body."""

    code = "payload_too_large"


class UnsupportedMediaError(ServiceError):
    """Not a multipart form."""

    code = "unsupported_media_type"


class UnprocessableInputError(ServiceError):
    """A well-formed request the service cannot use: unknown, repeated or invalid fields."""

    code = "unprocessable_input"


class OverloadedError(ServiceError):
    """The bounded queue is full: retry later."""

    code = "overloaded"


class NotReadyError(ServiceError):
    """The model is not loaded (missing or corrupt file) or not warmed yet."""

    code = "model_not_ready"


class ModelReloadError(ServiceError):
    """A reload found a model it cannot serve (unloadable, failed its sha256, card, risk or
    settings checks, or its warm-up); the model serving keeps serving."""

    code = "model_reload_failed"


class ReloadInProgressError(ServiceError):
    """Another reload is loading a model: one at a time."""

    code = "model_reload_in_progress"


class RequestTimeoutError(ServiceError):
    """The request ran past the per-request time limit."""

    code = "timeout"


class UploadTimeoutError(ServiceError):
    """The body did not arrive in time or arrived too slowly (408: the client's fault, so it
    is told apart from the server's 504)."""

    code = "upload_timeout"


class ClientGoneError(ServiceError):
    """The client closed the connection before its answer: counted as 499 (nginx's "client
    closed request"), not as a server error, and its queued work is skipped."""

    code = "client_disconnected"


class OutOfMemoryError(ServiceError):
    """An allocation failed while serving the request: a transient lack of server memory, so
    503 + Retry-After rather than a 500 and a traceback."""

    code = "out_of_memory"


# The one table from error classes to HTTP status: the HTTP layer's own errors and the
# dataplane's (domain) errors. The most specific class of an error decides.
HTTP_STATUS: dict[type[Exception], int] = {
    ServiceError: 400,
    BadInputError: 400,
    UnauthorizedError: 401,
    NotFoundError: 404,
    PayloadTooLargeError: 413,
    UnsupportedMediaError: 415,
    UnprocessableInputError: 422,
    OverloadedError: 503,
    NotReadyError: 503,
    ModelReloadError: 422,
    ReloadInProgressError: 409,
    RequestTimeoutError: 504,
    UploadTimeoutError: 408,
    ClientGoneError: 499,
    OutOfMemoryError: 503,
    DataplaneError: 400,
    InputError: 400,
    CorruptInputError: 400,
    InputTooLargeError: 413,
    UnsupportedFormatError: 415,
    UnusableInputError: 422,  # NoUsableModalityError too
    CalibrationError: 422,  # invalid_intrinsics, invalid_camera_to_robot: names the field
}


def http_status(exc: ServiceError | DataplaneError) -> int:
    """The status code of ``exc`` from ``HTTP_STATUS`` (its most specific listed class)."""
    return next(HTTP_STATUS[c] for c in type(exc).__mro__ if c in HTTP_STATUS)


def error_body(code: str, message: str) -> dict[str, dict[str, str]]:
    return {"error": {"code": code, "message": message}}


def internal_error() -> JSONResponse:
    return JSONResponse(
        error_body("internal_error", "internal error; see the service log"), status_code=500
    )


class UnhandledErrorMiddleware:
    """The last resort for a bug in a route: logged once with its traceback, answered 500, and
    ended here. (Starlette gives an ``Exception`` handler to its outermost middleware, which
    re-raises after answering, so the server logged every such bug a second time.)"""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def watch(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception:
            if started:  # too late to answer: the server logs it and closes the connection
                raise
            # A bug, not bad input: never leaked to the client.
            log.exception("unhandled error on %s %s", scope["method"], scope["path"])
            await internal_error()(scope, receive, send)


def install_error_handlers(app: FastAPI) -> None:
    """Map every error class to its HTTP response, once for the whole app. Call it before
    adding any other middleware: ``UnhandledErrorMiddleware`` must be the innermost."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(
            error_body(exc.code, exc.message), status_code=http_status(exc), headers=exc.headers
        )

    @app.exception_handler(DataplaneError)
    async def _dataplane_error(_: Request, exc: DataplaneError) -> JSONResponse:
        return JSONResponse(error_body(exc.code, exc.message), status_code=http_status(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "query"))
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return JSONResponse(
            error_body("invalid_request", "; ".join(parts) or "invalid request"), status_code=422
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        codes = {404: "not_found", 405: "method_not_allowed"}
        code = codes.get(exc.status_code, f"http_{exc.status_code}")
        return JSONResponse(
            error_body(code, str(exc.detail)),
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(ClientDisconnect)
    async def _client_gone(request: Request, _: ClientDisconnect) -> JSONResponse:
        # Nobody reads this answer; it gives the metrics their 499, and the log no traceback.
        log.info("client went away during %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body(ClientGoneError.code, "client disconnected"),
            status_code=HTTP_STATUS[ClientGoneError],
        )

    @app.exception_handler(MemoryError)
    async def _no_memory(request: Request, _: MemoryError) -> JSONResponse:
        # A specific handler (unlike the catch-all below) runs inside the app, so the error
        # is answered here and never reaches the server as an unhandled exception.
        log.warning("out of memory during %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body(OutOfMemoryError.code, "the server ran out of memory; retry later"),
            status_code=HTTP_STATUS[OutOfMemoryError],
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, __: Exception) -> JSONResponse:
        # Only a middleware's own bug gets here (the routes' are UnhandledErrorMiddleware's):
        # Starlette's outermost middleware re-raises it after this answer, and the server logs it.
        return internal_error()

    app.add_middleware(UnhandledErrorMiddleware)  # first added: the innermost middleware

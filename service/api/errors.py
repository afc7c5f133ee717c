"""One error hierarchy for the service, mapped to HTTP once (see ``install_error_handlers``).

Every error answers ``{"error": {"code": ..., "message": ...}}``; ``code`` is a stable,
machine-readable name of the problem and ``message`` says what exactly was wrong.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("mmrnet.api")


class ServiceError(Exception):
    """Base of every error the service reports to a client."""

    status_code: int = 400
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
    """The upload is damaged: truncated, undecodable."""

    status_code = 400
    code = "bad_input"


class UnauthorizedError(ServiceError):
    status_code = 401
    code = "unauthorized"


class NotFoundError(ServiceError):
    status_code = 404
    code = "not_found"


class PayloadTooLargeError(ServiceError):
    """Too many bytes or too many pixels (decompression bombs)."""

    status_code = 413
    code = "payload_too_large"


class UnsupportedMediaError(ServiceError):
    """Not an image of a supported format."""

    status_code = 415
    code = "unsupported_media_type"


class UnprocessableInputError(ServiceError):
    """A well-formed upload the service cannot use: bit depth, sizes, NaN depth, fields."""

    status_code = 422
    code = "unprocessable_input"


class OverloadedError(ServiceError):
    """The bounded queue is full: retry later."""

    status_code = 503
    code = "overloaded"


class NotReadyError(ServiceError):
    """The model is not loaded (missing or corrupt file) or not warmed yet."""

    status_code = 503
    code = "model_not_ready"


class RequestTimeoutError(ServiceError):
    """The request ran past the per-request time limit."""

    status_code = 504
    code = "timeout"


def error_body(code: str, message: str) -> dict[str, dict[str, str]]:
    return {"error": {"code": code, "message": message}}


def install_error_handlers(app: FastAPI) -> None:
    """Map every error class to its HTTP response, once for the whole app."""

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(
            error_body(exc.code, exc.message), status_code=exc.status_code, headers=exc.headers
        )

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

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # Last resort: a bug, not bad input. Logged with the traceback, never leaked.
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body("internal_error", "internal error; see the service log"), status_code=500
        )

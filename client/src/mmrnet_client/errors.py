"""Typed errors carrying the service's machine-readable error code.

The service answers every error as ``{"error": {"code", "message"}}`` (docs/api.md); the code
is what control software branches on (``no_usable_modality``: check the cameras;
``queue_full``: retried already, back off; ``invalid_intrinsics``: fix the configuration).
"""

from __future__ import annotations


class MMRNetError(Exception):
    """Any failure of a call: ``code`` (the service's, or the client's own for transport
    failures), ``message``, HTTP ``status`` (None without an answer), ``request_id``."""

    def __init__(
        self,
        code: str,
        message: str,
        status: int | None = None,
        request_id: str | None = None,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(f"{code}: {message}" + (f" (HTTP {status})" if status else ""))
        self.code = code
        self.message = message
        self.status = status
        self.request_id = request_id
        self.retry_after_s = retry_after_s


class InputRejected(MMRNetError):
    """400, 413, 415, 422: the request itself is wrong (an image, a field, the calibration);
    retrying the same request gives the same answer."""


class Unauthorized(MMRNetError):
    """401: the API key is missing or wrong."""


class NotFound(MMRNetError):
    """404: no such endpoint or request id."""


class Overloaded(MMRNetError):
    """503 after the bounded retries: the service is full, overloaded or not ready."""


class ServiceTimeout(MMRNetError):
    """504 (the service's time limit), 408, or no answer within the client's timeout."""


class ServiceUnavailable(MMRNetError):
    """No connection (after the bounded retries), or an answer that is not the service's."""


def error_for_status(status: int) -> type[MMRNetError]:
    """The error class of an HTTP status."""
    if status == 401:
        return Unauthorized
    if status == 404:
        return NotFound
    if status in (408, 504):
        return ServiceTimeout
    if status == 503:
        return Overloaded
    if 400 <= status < 500:
        return InputRejected
    return ServiceUnavailable

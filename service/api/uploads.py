"""Reading a request body under hard limits, before the request takes an inference slot.

A body is read chunk by chunk straight into the multipart parser (file parts spool to memory
up to 1 MiB, then to a temporary file), so an upload costs about its own size once, not the
2.7x of reading it whole, copying it and parsing the copy. While it arrives it is held to:

- ``max_upload_bytes`` per request (413 ``upload_too_large``, from ``Content-Length`` first);
- ``upload_timeout_s`` for the whole body (408 ``upload_timeout``);
- ``upload_min_bytes_per_s`` on average after ``upload_rate_grace_s`` (408 ``upload_too_slow``):
  a client trickling 1 KB/s is cut off in seconds instead of holding its connection for the
  whole upload deadline;
- ``max_upload_bytes_in_flight`` over all requests together (503 ``uploads_busy``), counted
  on the bytes actually received, so a client that only *declares* a large body holds nothing.

A client that goes away mid-upload raises ``ClientGoneError`` (499 in the metrics, no 500).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

from starlette.requests import Request

from service.api.errors import (
    ClientGoneError,
    OverloadedError,
    PayloadTooLargeError,
    UploadTimeoutError,
)
from service.settings import Settings


class UploadBudget:
    """Bytes of request bodies held at once across requests (event-loop thread only)."""

    def __init__(self, limit: int, retry_after_s: int) -> None:
        self.limit = limit
        self.retry_after_s = retry_after_s
        self.in_use = 0

    def busy_error(self, wanted: int) -> OverloadedError:
        return OverloadedError(
            f"server busy: {self.in_use} upload bytes in flight, {wanted} more would exceed "
            f"the limit of {self.limit}; retry later",
            code="uploads_busy",
            headers={"Retry-After": str(self.retry_after_s)},
        )

    def take(self, n: int) -> None:
        if self.in_use + n > self.limit:
            raise self.busy_error(n)
        self.in_use += n

    def give_back(self, n: int) -> None:
        self.in_use = max(self.in_use - n, 0)


class BodyReader:
    """One request's body as a stream of chunks, with the limits of the module docstring.

    The bytes it received stay counted against the budget until ``release`` (the parts it
    produced live until the request ends)."""

    def __init__(self, request: Request, settings: Settings, budget: UploadBudget) -> None:
        self.request = request
        self.settings = settings
        self.budget = budget
        self.received = 0

    def check_declared(self) -> None:
        """Refuse at once what ``Content-Length`` says cannot fit, before reading a byte."""
        declared = self.request.headers.get("content-length", "")
        if not declared.isdigit():
            return
        n, limit = int(declared), self.settings.max_upload_bytes
        if n > limit:
            raise PayloadTooLargeError(
                f"upload of {n} bytes exceeds the limit of {limit} bytes", code="upload_too_large"
            )
        if self.budget.in_use + n > self.budget.limit:
            raise self.budget.busy_error(n)

    def _wait_s(self, start: float, now: float) -> tuple[float, str]:
        """How long the next chunk may take, and the error code when it does not come."""
        s = self.settings
        deadline = start + s.upload_timeout_s
        if s.upload_min_bytes_per_s > 0:
            # The average rate falls below the floor at this moment unless more bytes arrive.
            too_slow_at = start + s.upload_rate_grace_s + self.received / s.upload_min_bytes_per_s
            if too_slow_at < deadline:
                return too_slow_at - now, "upload_too_slow"
        return deadline - now, "upload_timeout"

    def _timeout_error(self, code: str, elapsed: float) -> UploadTimeoutError:
        s = self.settings
        if code == "upload_too_slow":
            rate = self.received / max(elapsed, 1e-9)
            return UploadTimeoutError(
                f"upload too slow: {self.received} bytes in {elapsed:.1f} s ({rate:.0f} B/s); "
                f"at least {s.upload_min_bytes_per_s} B/s is required",
                code=code,
            )
        return UploadTimeoutError(
            f"upload not received within {s.upload_timeout_s:g} s ({self.received} bytes came)",
            code=code,
        )

    async def chunks(self) -> AsyncIterator[bytes]:
        """The body's chunks as they arrive; raises the 408/413/503/499 errors above."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        limit = self.settings.max_upload_bytes
        receive = self.request.receive
        while True:
            wait_s, code = self._wait_s(start, loop.time())
            try:
                message = await asyncio.wait_for(receive(), max(wait_s, 0.0))
            except TimeoutError:
                raise self._timeout_error(code, loop.time() - start) from None
            if message["type"] == "http.disconnect":
                raise ClientGoneError("client disconnected during the upload")
            body: bytes = message.get("body", b"")
            if body:
                if self.received + len(body) > limit:
                    raise PayloadTooLargeError(
                        f"upload exceeds the limit of {limit} bytes", code="upload_too_large"
                    )
                self.budget.take(len(body))
                self.received += len(body)
                yield body
            if not message.get("more_body", False):
                return

    def release(self) -> None:
        """Give the received bytes back to the budget (the request is over)."""
        self.budget.give_back(self.received)
        self.received = 0

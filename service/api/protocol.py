"""uvicorn's h11 protocol with the connection-level guards uvicorn lacks.

- **Header timeout.** uvicorn times out idle keep-alive connections but not a connection that
  never finishes its request headers (slowloris): its keep-alive timer is cancelled by the
  first byte. Here every connection must complete a request's headers within
  ``header_timeout_s`` of connecting (or of the end of its previous response); otherwise it
  gets a 408 ``header_timeout`` and is closed.
- **JSON protocol errors.** A request h11 cannot parse gets the service's error JSON (400
  ``malformed_http``) instead of uvicorn's plain-text body.
- **Connection limit.** Past ``max_connections`` open connections, a new connection's request
  is answered 503 ``too_many_connections`` (JSON, ``Connection: close``) by
  ``ConnectionLimitMiddleware``; uvicorn's own ``limit_concurrency`` answers in plain text.
- **Header size.** A request line + headers past ``MAX_HEAD_BYTES`` get a 400
  ``malformed_http``: h11's bound (``h11_max_incomplete_event_size``) applies only while a head
  is incomplete, so a larger head that arrives in one read would pass; ``HeadSizeMiddleware``
  refuses it whole.

``mmrnet serve`` passes the class to uvicorn (``http=``); the limits come from the settings.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import h11
from starlette.types import ASGIApp, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings, get_settings

OVER_LIMIT = "mmrnet.over_connection_limit"  # key in the ASGI scope's "state"
MAX_HEAD_BYTES = 16 * 1024  # request line + headers


@dataclass(frozen=True)
class ConnectionLimits:
    header_timeout_s: float
    max_connections: int

    @classmethod
    def of(cls, settings: Settings) -> Self:
        return cls(settings.header_timeout_s, settings.max_connections)


def error_json(code: str, message: str) -> bytes:
    return json.dumps({"error": {"code": code, "message": message}}).encode()


def raw_response(status: int, reason: str, code: str, message: str) -> bytes:
    """A complete HTTP/1.1 error response that closes the connection, as bytes."""
    body = error_json(code, message)
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("ascii") + body


def closing_json_headers(body: bytes) -> list[tuple[bytes, bytes]]:
    """The headers of a JSON error ``body`` after which the connection closes."""
    return [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]


async def send_closing_error(
    send: Send,
    status: int,
    code: str,
    message: str,
    extra_headers: list[tuple[bytes, bytes]] | None = None,
) -> None:
    """The service's error JSON as an ASGI response that closes the connection (the request's
    body is left unread)."""
    body = error_json(code, message)
    headers = [*closing_json_headers(body), *(extra_headers or [])]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class GuardedH11Protocol(H11Protocol):
    """``H11Protocol`` plus a header timeout, JSON 400s and the connection-limit mark."""

    limits: ClassVar[ConnectionLimits | None] = None  # None: from ``get_settings()``

    @classmethod
    def configured(cls, limits: ConnectionLimits) -> type[GuardedH11Protocol]:
        """A subclass with fixed limits (in-process servers: tests, benchmarks)."""
        return type(cls.__name__, (cls,), {"limits": limits})

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._limits = type(self).limits or ConnectionLimits.of(get_settings())
        self._header_timer: asyncio.TimerHandle | None = None
        self._armed_for: object = None  # the request cycle in place when the timer was armed

    # --- header timeout ---------------------------------------------------------------------
    def _arm_header_timer(self) -> None:
        self._cancel_header_timer()
        self._armed_for = self.cycle
        self._header_timer = self.loop.call_later(
            self._limits.header_timeout_s, self._header_timeout
        )

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        if self.conn.their_state is h11.IDLE:  # still reading the request line or headers
            message = f"request headers not received within {self._limits.header_timeout_s:g} s"
            self.transport.write(raw_response(408, "Request Timeout", "header_timeout", message))
        self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self._limits.max_connections:
            # Marked for the app (the scope's state is copied from this per request).
            self.app_state = {**self.app_state, OVER_LIMIT: True}
        self._arm_header_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.cycle is not self._armed_for:  # h11 parsed a new request's headers
            self._cancel_header_timer()

    def on_response_complete(self) -> None:
        finished = self.cycle
        super().on_response_complete()  # may start a pipelined request's cycle
        # Whatever comes next (another request, or the rest of a body answered early) must
        # complete a request's headers in time too: keep-alive alone is reset by every byte.
        if not self.transport.is_closing() and self.cycle is finished:
            self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    # --- protocol errors --------------------------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        body = error_json("malformed_http", f"invalid HTTP request: {msg}")
        headers = closing_json_headers(body)
        self._cancel_header_timer()
        response = h11.Response(status_code=400, headers=headers, reason=b"Bad Request")
        try:
            for event in (response, h11.Data(data=body), h11.EndOfMessage()):
                self.transport.write(self.conn.send(event) or b"")
        except h11.LocalProtocolError:  # a response of ours was already under way: just close
            pass
        self.transport.close()


class ConnectionLimitMiddleware:
    """Answers requests on connections past the limit with a JSON 503, then closes them."""

    def __init__(self, app: ASGIApp, retry_after_s: int = 1) -> None:
        self.app = app
        self.retry_after = str(retry_after_s).encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope.get("state", {}).get(OVER_LIMIT):
            await self.app(scope, receive, send)
            return
        await send_closing_error(
            send,
            503,
            "too_many_connections",
            "server busy: too many open connections; retry later",
            [(b"retry-after", self.retry_after)],
        )


def head_bytes(scope: Scope) -> int:
    """The size of a request's line and headers as sent (``name: value\r\n`` each)."""
    line = len(scope["method"]) + len(scope.get("raw_path") or b"") + len(scope["query_string"])
    return line + sum(len(k) + len(v) + 4 for k, v in scope["headers"])


class HeadSizeMiddleware:
    """Answers a request whose line and headers exceed ``max_bytes`` with a JSON 400, unread."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_HEAD_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or (size := head_bytes(scope)) <= self.max_bytes:
            await self.app(scope, receive, send)
            return
        await send_closing_error(
            send,
            400,
            "malformed_http",
            f"invalid HTTP request: request line and headers take {size} bytes, more than the "
            f"limit of {self.max_bytes}",
        )

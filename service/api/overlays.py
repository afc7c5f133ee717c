"""Rendered overlay PNGs of the request window: each rendered once, kept up to a byte budget.

The dashboard asks for the same few overlays over and over (gallery thumbnails, the selected
request); rendering each on every GET cost tens of ms to seconds and, before the renders went
through the limiter, ran outside the concurrency and time limits. Concurrent GETs of one
overlay share a single render.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict
from collections.abc import Awaitable, Callable

from service.dataplane.window import WindowEntry

Key = tuple[str, float]  # (request id, timestamp): an id may come back after leaving the window


def key_of(entry: WindowEntry) -> Key:
    return entry.result.request_id, entry.timestamp


class OverlayCache:
    """LRU of PNG bytes, at most ``max_bytes`` in all (event-loop thread only)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self._pngs: OrderedDict[Key, bytes] = OrderedDict()
        self._pending: dict[Key, asyncio.Future[bytes]] = {}

    def get(self, key: Key) -> bytes | None:
        png = self._pngs.get(key)
        if png is not None:
            self._pngs.move_to_end(key)
        return png

    def put(self, key: Key, png: bytes) -> None:
        if len(png) > self.max_bytes or key in self._pngs:
            return
        self._pngs[key] = png
        self.bytes += len(png)
        while self.bytes > self.max_bytes:
            _, old = self._pngs.popitem(last=False)
            self.bytes -= len(old)

    async def get_or_render(self, key: Key, render: Callable[[], Awaitable[bytes]]) -> bytes:
        """The cached PNG, or ``render()``'s, shared by every caller asking meanwhile."""
        png = self.get(key)
        if png is not None:
            return png
        pending = self._pending.get(key)
        if pending is not None:
            return await asyncio.shield(pending)
        fut: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
        self._pending[key] = fut
        try:
            png = await render()
        except BaseException as exc:
            fut.set_exception(exc)
            fut.exception()  # retrieved: no "never retrieved" warning when nobody waits
            raise
        finally:
            self._pending.pop(key, None)
        fut.set_result(png)
        self.put(key, png)
        return png

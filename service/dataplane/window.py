"""In-memory window of the last N requests, for the dashboard (``/v1/requests``).

Holds the results themselves (a few hundred kB each: RLEs, the model-size background for the
overlay, gate weights); their JSON views (``service/api/schemas.py``) are built only when
someone asks.
"""

from __future__ import annotations

import uuid
from collections import OrderedDict
from dataclasses import dataclass

from service.dataplane.result import SegmentResult


@dataclass(frozen=True)
class WindowEntry:
    result: SegmentResult
    endpoint: str  # "segment" or "overlay"
    timestamp: float  # seconds since the epoch
    latency_s: float


class RequestWindow:
    """The last ``size`` entries by request id. Ids are unique: a request gets its id from
    ``reserve``, so a client that reuses an ``X-Request-Id`` never replaces another request's
    entry (robot cells restart their counters; two cells may share a naming scheme)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._entries: OrderedDict[str, WindowEntry] = OrderedDict()
        self._reserved: set[str] = set()  # ids of requests in flight

    def reserve(self, wanted: str) -> str:
        """The id for a request that asks for ``wanted``: ``wanted`` itself when no request in
        the window or in flight has it, else ``wanted`` with a unique suffix (``.`` + 8 hex,
        still within the 64 characters of ``A-Za-z0-9._-`` a client id may use)."""
        key = wanted
        while key in self._entries or key in self._reserved:
            key = f"{wanted[:55]}.{uuid.uuid4().hex[:8]}"
        self._reserved.add(key)
        return key

    def release(self, request_id: str) -> None:
        """Forget a reservation whose request ends without an entry (an error, a 499)."""
        self._reserved.discard(request_id)

    def add(self, entry: WindowEntry) -> None:
        key = entry.result.request_id
        self._reserved.discard(key)
        if self.size <= 0 or key in self._entries:  # never replace another request's entry
            return
        self._entries[key] = entry
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)

    def get(self, request_id: str) -> WindowEntry | None:
        return self._entries.get(request_id)

    def latest(self, limit: int | None = None) -> list[WindowEntry]:
        entries = list(reversed(self._entries.values()))
        return entries[:limit] if limit is not None else entries

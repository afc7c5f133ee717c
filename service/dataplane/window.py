"""In-memory window of the last N requests, for the dashboard (``/v1/requests``).

Holds the results themselves (a few hundred kB each: RLEs, the model-size background for the
overlay, gate weights); their JSON views (``service/api/schemas.py``) are built only when
someone asks.
"""

from __future__ import annotations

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
    """The last ``size`` entries by request id (a repeated id replaces the older entry)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._entries: OrderedDict[str, WindowEntry] = OrderedDict()

    def add(self, entry: WindowEntry) -> None:
        if self.size <= 0:
            return
        self._entries.pop(entry.result.request_id, None)
        self._entries[entry.result.request_id] = entry
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)

    def get(self, request_id: str) -> WindowEntry | None:
        return self._entries.get(request_id)

    def latest(self, limit: int | None = None) -> list[WindowEntry]:
        entries = list(reversed(self._entries.values()))
        return entries[:limit] if limit is not None else entries

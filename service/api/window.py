"""In-memory window of the last N requests, for the dashboard (``/v1/requests``).

Holds the pipeline results themselves (a few hundred kB each: RLEs, the model-size background
for the overlay, gate weights); the JSON views are built only when someone asks.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from datetime import UTC, datetime

from service.api.pipeline import SegmentResult


@dataclass(frozen=True)
class WindowEntry:
    result: SegmentResult
    endpoint: str
    timestamp: float
    latency_s: float


def health_view(result: SegmentResult, detail: bool) -> dict:
    out = {}
    for m, h in result.health.items():
        out[m] = {"status": h.status, "reason": h.reason}
        if detail:
            out[m]["detail"] = h.detail
    return out


def summary(e: WindowEntry) -> dict:
    r = e.result
    return {
        "id": r.request_id,
        "time": datetime.fromtimestamp(e.timestamp, UTC)
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z"),
        "timestamp": round(e.timestamp, 3),
        "endpoint": e.endpoint,
        "mode": r.mode,
        "image": {"width": r.width, "height": r.height},
        "image_mc": r.image_mc(),
        "n_objects": len(r.objects),
        "n_unsafe": r.n_unsafe,
        "health": health_view(r, detail=False),
        "latency_ms": round(e.latency_s * 1000, 1),
    }


def thresholds_view(r: SegmentResult) -> dict:
    return {
        "score": r.params.score_threshold,
        "mc_mask": r.params.mc_mask_threshold,
        "mc_box": r.params.mc_box_threshold,
        "degraded_policy": r.degraded_policy,
    }


def timings_view(r: SegmentResult, total_s: float) -> dict[str, float]:
    out = {k: round(v * 1000, 2) for k, v in r.timings.items()}
    out["total"] = round(total_s * 1000, 2)
    return out


def detail(e: WindowEntry) -> dict:
    r = e.result
    out = summary(e)
    out["image_mc"] = r.image_mc(detail=True)
    out["health"] = health_view(r, detail=True)
    out["model"] = {"name": r.model.name, "version": r.model.version, "variant": r.model.variant}
    out["thresholds"] = thresholds_view(r)
    out["timings_ms"] = timings_view(r, e.latency_s)
    out["objects"] = [
        {
            "id": o.id,
            "score": round(o.score, 4),
            "box": o.box,
            "area": o.area,
            "mc": o.mc,
            "pick_safe": o.pick_safe,
            "reasons": o.reasons,
        }
        for o in r.objects
    ]
    out["gate_weights"] = r.gate_weights.round(3).tolist() if r.gate_weights is not None else None
    return out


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

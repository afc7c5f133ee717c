"""What the app holds for its lifetime: settings, the served model, metrics, limiter, request
window."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Any

from service.api.limiter import Limiter
from service.api.metrics import Metrics
from service.api.overlays import OverlayCache
from service.api.tracing import Tracing
from service.api.uploads import UploadBudget
from service.dataplane.capture import Capture
from service.dataplane.model import SegmentationModel
from service.dataplane.window import RequestWindow
from service.inference.session import ModelInfo
from service.perception.risk import RiskModel
from service.settings import Settings


@dataclass(frozen=True)
class ServedModel:
    """One loaded model and what was checked against it, swapped as a whole (service/api/
    reload.py): a request reads ``AppState.served`` once and uses this object to its end, so
    it finishes on the model it started with."""

    model: SegmentationModel  # loaded and warmed
    sha256: str  # of the file the model was loaded from
    card: dict[str, Any] | None  # the model card beside it (None: there is none)
    risk: RiskModel | None  # the pick-risk model fitted on it
    load_s: float  # measured load + checks + warm-up

    @property
    def info(self) -> ModelInfo:
        return self.model.info


class LoadClock:
    """The load in progress, for ``Retry-After`` while no model serves.

    Until its first warm-up run is timed, the load is expected to take as long again as it
    has so far; then the runs left at the measured time per run."""

    def __init__(self) -> None:
        self.started = time.monotonic()
        self.expected_end: float | None = None  # set by the loader thread

    def warming(self, runs_left: int, seconds_per_run: float) -> None:
        self.expected_end = time.monotonic() + runs_left * seconds_per_run

    def retry_after_s(self) -> int:
        now = time.monotonic()
        end = self.expected_end
        remaining = end - now if end is not None and end > now else now - self.started
        return max(1, math.ceil(remaining))


@dataclass
class AppState:
    settings: Settings
    metrics: Metrics
    limiter: Limiter
    window: RequestWindow
    uploads: UploadBudget  # upload bytes in flight, all requests together
    overlays: OverlayCache  # rendered overlay PNGs of the window
    served: ServedModel | None = None  # replaced by one assignment, never set back to None
    load_error: str | None = None  # why the last load failed (None after a success)
    loading: LoadClock | None = None  # a load in progress (start-up or reload)
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one load at a time
    stopping: bool = False  # the lifespan is shutting down
    capture: Capture | None = None  # MMRNET_CAPTURE_DIR: started by the lifespan when set
    tracing: Tracing | None = None  # MMRNET_TRACING_ENABLED: spans of requests and stages

    @property
    def ready(self) -> bool:
        """A model is loaded and warmed, and the app is not shutting down."""
        return self.served is not None and not self.stopping
